"""Bring your own video: `ingest video` and `ingest folder` on generated clips whose truth is known.

One room clip (10 fps, 256x192): the camera moves, stops for 2 s, moves, the recording freezes for 1.5 s,
moves. It is rendered once per session and written as an MP4 and as folders of PNGs.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr
from typer.testing import CliRunner

from simvodis_data.adapters import folder as folder_adapter
from simvodis_data.adapters import video as video_adapter
from simvodis_data.adapters.base import InputError
from simvodis_data.adapters.recording import read_calibration, user_camera
from simvodis_data.pipeline.ingest import motion
from simvodis_data.pipeline.cli.main import app
from simvodis_data.pipeline.ingest.run import IngestOptions, ingest
from simvodis_data.pipeline.fixtures.render import render
from simvodis_data.pipeline.fixtures.video import T0, make_clip, write_folder, write_video
from simvodis_data.pipeline.ingest.triplets import select_triplets

SEGMENTS = [("move", 1.2), ("stop", 2.0), ("move", 1.2), ("freeze", 1.5), ("move", 1.2)]
SIZE = (192, 96)  # stored: the 256x192 frames are centre-cropped to 256x128, then resized by 0.75
DIST = np.array([-0.28, 0.09, 0.0015, -0.001, 0.0])


def intrinsics_arg(K: np.ndarray) -> str:
    return ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))


@pytest.fixture(scope="session")
def clip():
    return make_clip(SEGMENTS, fps=10.0, size=(256, 192), environment="indoor")


@pytest.fixture(scope="session")
def clip_files(clip, tmp_path_factory):
    """The clip as robot_run.mp4, as PNGs named by unix milliseconds, and as frame_<k>.png."""
    root = tmp_path_factory.mktemp("clips")
    frames = list(clip.frames())
    return {"video": write_video(root / "robot_run.mp4", clip, frames=frames),
            "ms": write_folder(root / "drone_ms", clip, names="ms", frames=frames),
            "index": write_folder(root / "drone_index", clip, names="index", frames=frames)}


@pytest.fixture(scope="session")
def video_store(clip, clip_files, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("data")
    ingest("video", [clip_files["video"]], out, IngestOptions(size=SIZE, extra={
        "intrinsics": intrinsics_arg(clip.K), "environment": "indoor"}), progress=False)
    return out / "video"


@pytest.fixture(scope="session")
def folder_store(clip, clip_files, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("data")
    ingest("folder", [clip_files["ms"]], out, IngestOptions(size=SIZE, extra={
        "intrinsics": intrinsics_arg(clip.K), "environment": "indoor"}), progress=False)
    return out / "folder"


def quadrant_shifts(stored: np.ndarray, truth: np.ndarray, margin: int = 0) -> np.ndarray:
    """(4, 2) sub-pixel shifts between the two images in each quadrant (phase correlation on grey)."""
    a, b = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float64) for x in (stored, truth))
    if margin:
        a, b = a[margin:-margin, margin:-margin], b[margin:-margin, margin:-margin]
    # OpenCV pads other sizes to a fast DFT size, which biases the peak by half a pixel: take fast sizes only.
    H, W = (max(n for n in range(1, side // 2 + 1) if cv2.getOptimalDFTSize(n) == n) for side in a.shape)
    window = cv2.createHanningWindow((W, H), cv2.CV_64F)
    ys, xs = (0, a.shape[0] - H), (0, a.shape[1] - W)
    return np.array([cv2.phaseCorrelate(a[y:y + H, x:x + W], b[y:y + H, x:x + W], window)[0] for y in ys for x in xs])


def truly_moving(clip, trip: np.ndarray) -> np.ndarray:
    """Triplets of fresh frames (none repeats an earlier one) whose camera moved between centre and each side."""
    fresh = clip.source[trip] == trip
    moved = [np.abs(clip.poses[trip[:, 1]] - clip.poses[trip[:, s]]).max(axis=(1, 2)) > 1e-9 for s in (0, 2)]
    return fresh.all(axis=1) & moved[0] & moved[1]


# --- listing and decoding --------------------------------------------------------------------------------


def test_probe_lists_every_frame_with_container_times(clip, clip_files):
    stamps, size, fps = video_adapter.probe(clip_files["video"])
    assert size == (256, 192) and fps == pytest.approx(10.0)
    np.testing.assert_allclose(stamps, clip.timestamps, atol=1e-6)


@pytest.mark.slow
def test_shards_decode_exactly_the_frames_of_a_plain_pass(clip_files):
    """Seeking, parked captures and decoding from the start all give the very frames of one sequential pass."""
    path = clip_files["video"]
    cap, plain = cv2.VideoCapture(str(path)), []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        plain.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    src = video_adapter.discover([path], {"intrinsics": "200,200,127.5,95.5"})[0]
    assert len(src.frames) == len(plain) and src.sequential
    for a, b in ((0, 32), (32, 64), (64, 71), (40, 45), (5, 9), (70, 71)):  # (32, 64) continues a parked capture
        got = list(src.read_iter(src.frames[a:b]))
        assert len(got) == b - a
        for k, item in enumerate(got):
            assert np.array_equal(item.rgb_order(item.image), plain[a + k]), (a, b, k)
    frame = src.read(src.frames[17])
    assert np.array_equal(frame.rgb_order(frame.image), plain[17])
    # A seek that lands past its frame (as with a misleading index: here, a wrong frame number) is caught by
    # the times and redone from the start.
    misled = [replace(f, key=f.key + 10) for f in src.frames[40:43]]
    assert all(np.array_equal(item.rgb_order(item.image), plain[40 + k]) for k, item in enumerate(src.read_iter(misled)))


@pytest.mark.slow
def test_a_listed_frame_the_decoder_never_gives_is_an_input_error(clip_files):
    src = video_adapter.discover([clip_files["video"]], {"fov": 70.0})[0]
    late = src.frames[-1]
    ghost = type(late)(late.timestamp + 0.1, f"{clip_files['video']}#{len(src.frames)}", key=len(src.frames))
    items = list(src.read_iter([late, ghost]))
    assert not isinstance(items[0], InputError)
    assert isinstance(items[1], InputError) and f"#{len(src.frames)}" in str(items[1])


# --- the motion filter --------------------------------------------------------------------------------------


def test_flow_is_measured_in_stored_pixels():
    """A noisy texture panned by known amounts: median flows come back in pixels of the (640-wide) frames; a
    camera at rest is static, a repeated frame is a duplicate."""
    rng = np.random.default_rng(1)
    big = cv2.resize(rng.integers(0, 256, (60, 240, 3), dtype=np.uint8), (1000, 250), interpolation=cv2.INTER_CUBIC)
    noisy = lambda img: np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    frames = [noisy(big[20:212, x:x + 640]) for x in (0, 3, 6, 6, 6, 14, 22)]
    rgb = np.stack(frames + [frames[-1]])  # the last frame repeats its predecessor
    trip = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [5, 6, 7]])
    flow_prev, flow_next, duplicate = motion.measure(rgb, trip)
    np.testing.assert_allclose(flow_prev[:3], [3, 0, 8], atol=0.3)
    np.testing.assert_allclose(flow_next[:3], [3, 0, 8], atol=0.3)
    assert duplicate.tolist() == [False] * 7 + [True]
    kept, columns, dropped, attrs = motion.filter_triplets(rgb, trip, 1.0)
    assert kept.tolist() == [[0, 1, 2], [4, 5, 6]] and dropped == {"duplicate": 1, "static": 1}
    np.testing.assert_allclose(columns["flow_next"], [3, 8], atol=0.3)
    assert sum(attrs["flow_histogram"]["counts"]) == 3


def test_saved_thumbnails_see_a_frozen_frame_at_a_shard_boundary(tmp_path):
    """Shard tasks see only their own frames: the difference across a shard's first frame comes from the store,
    so a frame repeating the last one of the previous shard is still a duplicate, as when reading back."""
    rng = np.random.default_rng(2)
    big = cv2.resize(rng.integers(0, 256, (60, 240, 3), dtype=np.uint8), (1400, 250), interpolation=cv2.INTER_CUBIC)
    rgb = np.stack([np.clip(big[20:212, 4 * k:4 * k + 640] + rng.normal(0, 2.0, (192, 640, 3)), 0, 255).astype(np.uint8)
                    for k in range(70)])
    rgb[motion.SHARD] = rgb[motion.SHARD - 1]  # frozen across the boundary
    mad = {}
    for start in range(0, len(rgb), motion.SHARD):
        thumbs, mad[start] = motion.thumbnails(rgb[start:start + motion.SHARD])
        np.save(motion.SavedShards.path(tmp_path, start), thumbs)
    trip = np.array([[k - 10, k, k + 10] for k in range(10, 60)])
    saved = motion.measure(rgb, trip, shards=motion.SavedShards(rgb, tmp_path, mad))
    back = motion.measure(rgb, trip)
    assert saved[2][motion.SHARD] and saved[2].sum() == 1
    for a, b in zip(saved, back):
        np.testing.assert_array_equal(a, b)


def check_motion_filter(clip, store: Path, expect_static: bool) -> None:
    info = json.loads((store / "ingest.json").read_text())
    trips = pq.read_table(store / "triplets.parquet").to_pandas()
    kept = trips[["prev", "center", "next"]].to_numpy()
    candidates = select_triplets(clip.timestamps, 1 / 3)
    # Every kept triplet is three fresh frames of a moving camera, and every triplet inside a moving stretch
    # is kept. (Triplets reaching into the stop may go either way: a frame there repeats its predecessor.)
    assert truly_moving(clip, kept).all()
    inside = candidates[(clip.state[candidates] == "move").all(axis=1) & (clip.source[candidates] == candidates).all(axis=1)]
    assert len(inside) >= 15 and {tuple(t) for t in inside} <= {tuple(t) for t in kept}
    c = info["counts"]
    assert len(kept) + c["dropped_static"] + c["dropped_duplicate"] == len(candidates)
    assert c["dropped_duplicate"] >= 10  # the 1.5 s freeze
    if expect_static:  # uncompressed frames keep their sensor noise while the camera stands still
        assert c["dropped_static"] >= 10
    assert (trips[["flow_prev", "flow_next"]].to_numpy() >= video_adapter.DEFAULT_MIN_FLOW).all()
    g = zarr.open_group(str(store / "store.zarr"), mode="r")[trips.sequence[0]]
    assert g.attrs["min_flow"] == video_adapter.DEFAULT_MIN_FLOW
    assert sum(g.attrs["flow_histogram"]["counts"]) == len(candidates) - c["dropped_duplicate"]


def test_video_keeps_moving_triplets_and_drops_the_stop_and_the_freeze(clip, video_store):
    check_motion_filter(clip, video_store, expect_static=False)


@pytest.mark.slow
def test_thumbnails_saved_during_ingest_measure_what_the_stored_frames_do(clip, video_store):
    """Ingest measures motion on thumbnails its shard tasks kept; reading the stored frames back gives the
    same flows and the same frozen frames (the store is lossless)."""
    trips = pq.read_table(video_store / "triplets.parquet").to_pandas()
    g = zarr.open_group(str(video_store / "store.zarr"), mode="r")[trips.sequence[0]]
    candidates = select_triplets(g["timestamp"][:], 1 / 3)
    flow_prev, flow_next, duplicate = motion.measure(g["rgb"], candidates)
    kept = {tuple(t): i for i, t in enumerate(candidates.tolist())}
    rows = [kept[tuple(t)] for t in trips[["prev", "center", "next"]].to_numpy().tolist()]
    np.testing.assert_array_equal(trips.flow_prev.to_numpy(), flow_prev[rows])
    np.testing.assert_array_equal(trips.flow_next.to_numpy(), flow_next[rows])
    assert int(duplicate.sum()) == g.attrs["duplicate_frames"]


def test_folder_keeps_moving_triplets_and_tells_static_from_frozen(clip, folder_store):
    check_motion_filter(clip, folder_store, expect_static=True)


@pytest.mark.slow
def test_min_flow_option_moves_the_threshold(clip, clip_files, tmp_path):
    options = dict(size=SIZE, extra={"intrinsics": intrinsics_arg(clip.K), "environment": "indoor", "min_flow": 1e6})
    with pytest.raises(InputError, match=r"gives no triplets: \d+ frames, .* dropped [1-9]\d* as static"):
        ingest("video", [clip_files["video"]], tmp_path, IngestOptions(**options), progress=False)
    ingest("video", [clip_files["video"]], tmp_path, IngestOptions(**options, allow_no_triplets=True), progress=False)
    info = json.loads((tmp_path / "video" / "ingest.json").read_text())
    assert info["counts"]["triplets"] == 0 and info["counts"]["dropped_static"] > 0


# --- geometry ----------------------------------------------------------------------------------------------


def misalignment(group, clip, K: np.ndarray, frames: tuple[int, ...], margin: int = 0) -> float:
    """Largest quadrant shift (px), averaged over `frames`, between stored frames and renders with K at the
    true poses. A wrong K shifts a quadrant the same way in every frame; noise and codec do not."""
    shifts = [quadrant_shifts(group["rgb"][k], render(clip.scene, K, SIZE, clip.poses[k])[0], margin) for k in frames]
    return float(np.abs(np.mean(shifts, axis=0)).max())


@pytest.mark.slow
@pytest.mark.parametrize("store_name", ["video_store", "folder_store"])
def test_stored_K_is_exact_for_the_stored_size(clip, store_name, request):
    """Stored frames line up with renders at the stored K and size from the true pose (< 0.2 px in every
    quadrant), while half a pixel of principal point or 1 % of focal length shows (> 0.4 px)."""
    store = request.getfixturevalue(store_name)
    g = zarr.open_group(str(store / "store.zarr"), mode="r")[("robot_run" if store_name == "video_store" else "drone_ms")]
    K = np.array(g.attrs["K"])
    assert g.attrs["size"] == list(SIZE) and g.attrs["crop"] == [0, 32, 256, 128]
    np.testing.assert_allclose(K[:2, 2], (np.array([clip.K[0, 2], clip.K[1, 2] - 32]) + 0.5) * 0.75 - 0.5)
    frames = (4, 36, 65)
    assert misalignment(g, clip, K, frames) < 0.2
    off, zoom = K.copy(), K.copy()
    off[0, 2] += 0.5
    zoom[:2, :2] *= 1.01
    assert misalignment(g, clip, off, frames) > 0.4
    assert misalignment(g, clip, zoom, frames) > 0.4


@pytest.fixture(scope="session")
def distorted(tmp_path_factory):
    """A short clip through a barrel-distorting lens, and its OpenCV YAML calibration."""
    root = tmp_path_factory.mktemp("lens")
    clip = make_clip([("move", 0.6)], fps=10.0, size=(256, 192), environment="indoor", dist=DIST)
    path = write_video(root / "lens.mp4", clip)
    fs = cv2.FileStorage(str(root / "camera.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 256)
    fs.write("image_height", 192)
    fs.write("camera_matrix", clip.K)
    fs.write("distortion_coefficients", DIST.reshape(1, 5))
    fs.release()
    return clip, path, root / "camera.yaml"


@pytest.mark.slow
def test_calib_yaml_undistorts_onto_the_pinhole_truth(distorted, tmp_path):
    clip, path, calib = distorted
    ingest("video", [path], tmp_path / "a", IngestOptions(size=SIZE, extra={"calib": calib}), progress=False)
    # The same lens ingested as if it had no distortion: the check below must see that.
    ingest("video", [path], tmp_path / "b", IngestOptions(size=SIZE, extra={"intrinsics": intrinsics_arg(clip.K)}),
           progress=False)
    ga = zarr.open_group(str(tmp_path / "a/video/store.zarr"), mode="r")["lens"]
    gb = zarr.open_group(str(tmp_path / "b/video/store.zarr"), mode="r")["lens"]
    assert ga.attrs["distortion"] == pytest.approx(DIST.tolist()) and gb.attrs["distortion"] is None
    K = np.array(ga.attrs["K"])  # the truth is a pinhole render: what an undistorted lens sees
    assert misalignment(ga, clip, K, (1, 3, 5), margin=4) < 0.2
    assert misalignment(gb, clip, K, (1, 3, 5), margin=4) > 1.0


# --- folders -----------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_folder_times_come_from_millisecond_names(clip, folder_store):
    frames = pq.read_table(folder_store / "frames.parquet").to_pandas()
    np.testing.assert_allclose(frames.timestamp, T0 + clip.timestamps, atol=1e-3)


@pytest.mark.slow
def test_folder_of_index_names_needs_fps_and_keeps_natural_order(clip, clip_files, tmp_path):
    with pytest.raises(InputError, match="pass --fps"):
        folder_adapter.discover([clip_files["index"]], {"fov": 70})
    src = folder_adapter.discover([clip_files["index"]], {"fov": 70, "fps": 10})[0]
    assert [Path(f.source_rgb).name for f in src.frames[:12:5]] == ["frame_0.png", "frame_5.png", "frame_10.png"]
    np.testing.assert_allclose([f.timestamp for f in src.frames], clip.timestamps)
    assert src.camera.approximate


@pytest.mark.parametrize("stems, expected", [
    (["1305031102.175304", "1305031102.211214"], [1305031102.175304, 1305031102.211214]),  # seconds (TUM)
    (["1700000000123", "1700000000156"], [1700000000.123, 1700000000.156]),  # milliseconds
    (["1700000000123456", "1700000000156789"], [1700000000.123456, 1700000000.156789]),  # microseconds
    (["1617181920123456789", "1617181920156789012"], [1617181920.1234567, 1617181920.156789]),  # nanoseconds
    (["0000000000", "0000000001"], None),  # KITTI-style frame numbers
    (["1700000000123", "1700000000"], None),  # two units in one folder
    (["img_1700000000", "img_1700000001"], None),  # not plain numbers
])
def test_name_time_rule(stems, expected):
    times = folder_adapter.name_times(stems)
    if expected is None:
        assert times is None
    else:
        np.testing.assert_allclose(times, expected, rtol=0, atol=1e-6)


def test_folder_with_mixed_sizes_names_the_odd_file(tmp_path):
    for k, size in enumerate([(64, 48), (64, 48), (80, 48), (64, 48)]):
        cv2.imwrite(str(tmp_path / f"{1700000000000 + 100 * k}.png"), np.full((size[1], size[0], 3), 9 * k, np.uint8))
    with pytest.raises(InputError, match=r"1700000000200\.png.*80x48"):
        folder_adapter.discover([tmp_path], {"fov": 60})


def test_same_time_twice_is_an_error(tmp_path):
    for name in ("1700000000000.png", "1700000000000.jpg", "1700000000100.png"):
        cv2.imwrite(str(tmp_path / name), np.zeros((16, 16, 3), np.uint8))
    with pytest.raises(InputError, match="same time"):
        folder_adapter.discover([tmp_path], {"fov": 60})


# --- cameras -------------------------------------------------------------------------------------------------


K_REAL = np.array([[912.3, 0, 640.2], [0, 911.8, 360.5], [0, 0, 1]])


@pytest.mark.parametrize("kind", ["opencv_yaml", "opencv_xml", "ros_yaml", "json_3x3", "json_flat"])
def test_calibration_files(kind, tmp_path):
    dist = [0.1, -0.2, 0.001, 0.002, 0.05]
    if kind.startswith("opencv"):
        path = tmp_path / ("c.yaml" if kind == "opencv_yaml" else "c.xml")
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", 1280)
        fs.write("image_height", 720)
        fs.write("camera_matrix", K_REAL)
        fs.write("distortion_coefficients", np.array(dist).reshape(5, 1))
        fs.release()
    elif kind == "ros_yaml":  # as ROS camera_calibration writes it: no %YAML header, no !!opencv-matrix
        path = tmp_path / "ost.yaml"
        path.write_text("image_width: 1280\nimage_height: 720\ncamera_name: narrow_stereo\ncamera_matrix:\n"
                        f"  rows: 3\n  cols: 3\n  data: [{', '.join(map(str, K_REAL.ravel()))}]\n"
                        "distortion_model: plumb_bob\ndistortion_coefficients:\n"
                        f"  rows: 1\n  cols: 5\n  data: [{', '.join(map(str, dist))}]\n")
    else:
        path = tmp_path / "c.json"
        K = K_REAL.tolist() if kind == "json_3x3" else K_REAL.ravel().tolist()
        path.write_text(json.dumps({"K": K, "dist": dist, "width": 1280, "height": 720}))
    K, d, size = read_calibration(path)
    np.testing.assert_allclose(K, K_REAL)
    np.testing.assert_allclose(d, dist)
    assert size == (1280, 720)
    cam = user_camera((1280, 720), {"calib": path}, "clip.mp4")
    assert cam.dist is not None and not cam.approximate
    with pytest.raises(InputError, match="calibrated for 1280x720"):
        user_camera((640, 480), {"calib": path}, "clip.mp4")


@pytest.mark.parametrize("text, suffix, match", [
    ("%YAML:1.0\nimage_width: 640\n", ".yaml", "no camera matrix"),
    ('{"dist": [0, 0, 0, 0]}', ".json", "no camera matrix"),
    ("camera_matrix: [1, 2\n  ::: {", ".yaml", r"c\.yaml:2: not OpenCV YAML"),
    ('{"K": [1, 0, 2,\n 0, 1]', ".json", r"c\.json:2: not valid JSON"),
    ('{"K": [1, 0, 2, 0, 1, 3, 0, 0]}', ".json", "8 numbers"),
    ('{"K": [1, 0, 2, 0, 1, 3, 0, 0, "one"]}', ".json", "numbers only"),
    ('{"K": [0, 0, 2, 0, 1, 3, 0, 0, 1]}', ".json", "not a camera matrix"),
    ('{"K": [1, 0, 2, 0, 1, 3, 0, 0, 1], "dist": [0.1, 0.2, 0.3]}', ".json", "3 distortion coefficients"),
])
def test_bad_calibration_files(text, suffix, match, tmp_path):
    path = tmp_path / f"c{suffix}"
    path.write_text(text)
    with pytest.raises(InputError, match=match):
        read_calibration(path)


def test_camera_options(capsys):
    with pytest.raises(InputError, match="--intrinsics.*--calib.*--fov"):
        user_camera((640, 480), {}, "clip.mp4")
    with pytest.raises(ValueError, match="give one of"):
        user_camera((640, 480), {"fov": 60, "intrinsics": "1,1,1,1"}, "clip.mp4")
    cam = user_camera((640, 480), {"fov": 90.0}, "clip.mp4")
    np.testing.assert_allclose(cam.K, [[320, 0, 319.5], [0, 320, 239.5], [0, 0, 1]])
    assert cam.approximate and "approximate" in capsys.readouterr().err


@pytest.mark.slow
def test_environment_sets_the_default_triplet_step(clip, clip_files, video_store, tmp_path):
    outdoor = ingest("video", [clip_files["video"]], tmp_path, IngestOptions(size=SIZE, extra={"fov": 70.0}),
                     progress=False)
    assert outdoor["options"]["triplet_dt"] == 0.1
    g = zarr.open_group(str(tmp_path / "video/store.zarr"), mode="r")["robot_run"]
    assert g.attrs["environment"] == "outdoor" and g.attrs["intrinsics_approximate"]
    indoor = json.loads((video_store / "ingest.json").read_text())
    assert indoor["options"]["triplet_dt"] == pytest.approx(1 / 3)
    with pytest.raises(ValueError, match="indoor or outdoor"):
        ingest("video", [clip_files["video"]], tmp_path / "x", IngestOptions(extra={"fov": 70, "environment": "space"}),
               progress=False)


# --- command line and bad input ------------------------------------------------------------------------------


@pytest.mark.slow
def test_cli_ingest_and_inspect_with_histogram(clip, clip_files, tmp_path):
    runner = CliRunner()
    out = tmp_path / "DATA"
    res = runner.invoke(app, ["ingest", "video", str(clip_files["video"]), "--intrinsics", intrinsics_arg(clip.K),
                              "--environment", "indoor", "--size", "192x96", "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    assert "1 sequence, 71 frames" in res.output
    res = runner.invoke(app, ["inspect", str(out / "video")])
    assert res.exit_code == 0, res.output
    assert "motion histogram:" in res.output
    hist = cv2.imread(str(out / "video" / "motion.png"))
    assert hist is not None and hist.shape == (300, 720, 3)
    red = (hist[:, :, 2] > 200) & (hist[:, :, 1] < 60) & (hist[:, :, 0] < 60)
    assert red.any()  # the threshold line


@pytest.fixture
def bad_inputs(tmp_path):
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    empty = tmp_path / "empty.mp4"
    writer = cv2.VideoWriter(str(empty), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (64, 48))
    writer.release()
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for k, w in enumerate((64, 64, 72)):
        cv2.imwrite(str(mixed / f"{1700000000000 + 100 * k}.png"), np.zeros((48, w, 3), np.uint8))
    calib = tmp_path / "camera.yaml"
    calib.write_text("%YAML:1.0\nimage_width: 64\nimage_height: 48\n")
    return {"junk": junk, "empty": empty, "mixed": mixed, "calib": calib}


@pytest.mark.slow
@pytest.mark.parametrize("case", ["junk", "empty", "mixed", "calib"])
def test_cli_bad_input_is_one_line_and_no_store(case, bad_inputs, clip_files, tmp_path):
    args = {"junk": ["video", str(bad_inputs["junk"]), "--fov", "60"],
            "empty": ["video", str(bad_inputs["empty"]), "--fov", "60"],
            "mixed": ["folder", str(bad_inputs["mixed"]), "--fov", "60"],
            "calib": ["video", str(clip_files["video"]), "--calib", str(bad_inputs["calib"])]}[case]
    named = {"junk": "junk.mp4", "empty": "empty.mp4", "mixed": "1700000000200.png", "calib": "camera.yaml"}[case]
    res = CliRunner().invoke(app, ["ingest", *args, "--out", str(tmp_path / "DATA"), "--quiet"])
    assert res.exit_code == 2
    lines = [line for line in res.output.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and named in lines[0], res.output
    assert not list((tmp_path / "DATA").rglob("ingest.json"))


@pytest.mark.slow
def test_several_videos_are_several_sequences(clip_files, tmp_path):
    copy = tmp_path / "robot_run.mov"
    copy.write_bytes(clip_files["video"].read_bytes())
    sources = video_adapter.discover([clip_files["video"], copy], {"fov": 70})
    assert [s.name for s in sources] == ["robot_run_mp4", "robot_run_mov"]
    empty = tmp_path / "no_clips"
    empty.mkdir()
    with pytest.raises(InputError, match="no video files"):
        video_adapter.discover([empty], {"fov": 70})


@pytest.mark.slow
@pytest.mark.parametrize("cut", ["empty", "no_moov", "moov_cut"])
def test_unfinished_video_is_our_one_line_not_ffmpegs(clip_files, tmp_path, cut):
    """In a real process (FFmpeg writes to the C-level stderr): exactly our line, saying why."""
    from simvodis_data.pipeline.fixtures.hostile import measure_ingest

    data = clip_files["video"].read_bytes()
    boxes, _ = video_adapter.top_level_boxes(clip_files["video"])
    moov = data.rindex(b"moov") - 4
    assert boxes[-1] == "moov"  # OpenCV's writer puts the index last, as phones do
    cut_at = {"empty": 0, "no_moov": moov, "moov_cut": moov + 100}[cut]
    bad = tmp_path / "phone.mp4"
    bad.write_bytes(data[:cut_at])
    run = measure_ingest(("video", str(bad), "--fov", "60"), tmp_path / "out")
    assert run.code == 2
    lines = run.stderr.strip().splitlines()
    says = {"empty": "file is empty", "no_moov": "no moov atom", "moov_cut": "moov box runs past the end"}[cut]
    assert len(lines) == 1 and lines[0].startswith(f"error: {bad}: ") and says in lines[0], run.stderr


@pytest.mark.slow
def test_too_few_frames_for_a_triplet(clip_files, tmp_path):
    one = tmp_path / "one"
    one.mkdir()
    first = sorted(clip_files["ms"].iterdir())[0]
    (one / first.name).write_bytes(first.read_bytes())
    res = CliRunner().invoke(app, ["ingest", "folder", str(one), "--fov", "60", "--out", str(tmp_path / "D"), "--quiet"])
    assert res.exit_code == 2 and "holds 1 image: too few frames for a triplet" in res.output, res.output
    two = tmp_path / "two.mp4"
    writer = cv2.VideoWriter(str(two), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (64, 48))
    for k in range(2):
        writer.write(np.full((48, 64, 3), 40 * k, np.uint8))
    writer.release()
    with pytest.raises(InputError, match="2 video frames in it: too few for a triplet"):
        video_adapter.discover([two], {"fov": 60})


def test_a_calibration_that_hangs_opencvs_yaml_parser_is_refused(tmp_path):
    """`   cols: 3` then `--1--` never returns from cv2.FileStorage (found by tests/test_fuzz.py): the file is
    read with PyYAML instead. Run in a subprocess so a regression fails by timeout rather than hanging."""
    import subprocess
    import sys

    path = tmp_path / "camera.yaml"
    path.write_text("   cols: 3\n--1--\n")
    code = ("import sys; from simvodis_data.adapters.recording import read_calibration; from simvodis_data.core.errors import InputError\n"
            "try: read_calibration(sys.argv[1])\nexcept InputError as exc: print(exc)")
    res = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=60)
    assert res.stdout.startswith(f"{path}:") and "not OpenCV YAML" in res.stdout, res.stdout + res.stderr


def test_xml_entity_expansion_is_refused(tmp_path):
    levels = "".join(f'<!ENTITY e{i} "{f"&e{i - 1};" * 10}">' for i in range(1, 12))
    path = tmp_path / "camera.xml"
    path.write_text(f'<?xml version="1.0"?><!DOCTYPE d [<!ENTITY e0 "1 ">{levels}]>'
                    "<opencv_storage><camera_matrix>&e11;</camera_matrix></opencv_storage>")
    with pytest.raises(InputError, match="not OpenCV XML"):
        read_calibration(path)
