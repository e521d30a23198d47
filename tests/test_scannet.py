"""ScanNet: .sens streaming, depth registration, the warp test, the exporter's folders, bad input, the CLI."""
from __future__ import annotations

import json
import struct
import zlib

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr
from conftest import cli, ingest_fails, shifted

from simvodis_data.adapters import scannet
from simvodis_data.adapters.base import InputError
from simvodis_data.adapters.depth import register_depth, resampling
from simvodis_data.adapters.images import decode_color, reduced_camera
from simvodis_data.pipeline.storage import store
from simvodis_data.pipeline.ingest.run import IngestOptions, ingest
from simvodis_data.pipeline.ingest.normalize import Normalizer, Plan, transform_K
from simvodis_data.pipeline.fixtures.render import indoor_path, render, room_scene
from simvodis_data.pipeline.fixtures.scannet import COLOR_SIZE, DEPTH_SIZE, K_COLOR, K_DEPTH, T0_US, scaled_K, write_scannet
from warping import triplet_error

COLOR, DEPTH = (324, 242), (160, 120)  # a quarter of ScanNet's sizes: the format takes any
SCENE = "scene0000_00"
LOST = 10




@pytest.fixture(scope="session")
def scannet_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("scannet")
    write_scannet(root, frames=12, name=SCENE, color_size=COLOR, depth_size=DEPTH, lost=[LOST])
    return root


@pytest.fixture(scope="session")
def scannet_store(scannet_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("scannet_data")
    res = cli("ingest", "scannet", scannet_root / "scans", "--out", out, "--size", "256x96", "--triplet-dt", "0.1", "--quiet")
    assert res.exit_code == 0, res.stderr
    assert "12 frames" in res.stdout
    return out / "scannet"


def test_cli_store_layout(scannet_store):
    summary = json.loads((scannet_store / "ingest.json").read_text())
    assert summary["adapter"] == "scannet" and summary["counts"]["frames"] == 12
    group = zarr.open_group(str(scannet_store / "store.zarr"), mode="r")[SCENE]
    assert group["rgb"].shape == (12, 96, 256, 3) and group["depth"].shape == (12, 96, 256)
    assert group.attrs["native_size"] == list(COLOR) and group.attrs["environment"] == "indoor"
    np.testing.assert_allclose(group.attrs["native_K"], scaled_K(K_COLOR, COLOR_SIZE, COLOR), atol=1e-4)
    frames = pq.read_table(scannet_store / "frames.parquet").to_pandas()
    assert frames.source_rgb[3].endswith(f"{SCENE}.sens#3")


@pytest.mark.slow
def test_timestamps_and_lost_pose(scannet_store):
    group = zarr.open_group(str(scannet_store / "store.zarr"), mode="r")[SCENE]
    t = group["timestamp"][:]
    assert t[0] == pytest.approx(T0_US * 1e-6)  # the colour timestamps, microseconds -> seconds
    np.testing.assert_allclose(np.diff(t), 1 / 30, atol=2e-6)
    poses = group["pose"][:]
    assert np.isnan(poses[LOST]).all()  # -inf in the file: tracking lost
    np.testing.assert_allclose(poses[LOST - 1], indoor_path([(LOST - 1) / 30])[0], atol=1e-5)


@pytest.mark.slow
def test_warp_with_registered_depth(scannet_store):
    group = zarr.open_group(str(scannet_store / "store.zarr"), mode="r")[SCENE]
    trips = pq.read_table(scannet_store / "triplets.parquet").to_pandas()
    trips = trips[(trips.prev > LOST) | (trips.next < LOST)]  # triplets away from the frame without pose
    assert len(trips) >= 3
    for row in trips.itertuples():
        good = triplet_error(group, row.prev, row.center, row.next)
        bad = triplet_error(group, row.prev, row.center, row.next, pose_offset=shifted(0.05))
        assert good < 4.0, f"warp error {good:.2f} grey levels with the true pose"
        assert bad > 3 * good and bad > 8.0, f"a 5 cm pose error gives only {bad:.2f} (true pose {good:.2f})"


def test_depth_is_registered_to_colour(scannet_root):
    src = scannet.discover([scannet_root / "scans" / SCENE], {})[0]
    frame = src.read(src.frames[7])
    assert frame.depth.shape == DEPTH[::-1] and frame.depth_affine is not None  # registered once, by ingest
    depth = frame.registered_depth()
    K = scaled_K(K_COLOR, COLOR_SIZE, COLOR)
    _, truth = render(room_scene(0), K, COLOR, indoor_path([7 / 30])[0])
    both = (depth > 0) & (truth > 0)
    assert both.mean() > 0.9  # the depth camera covers nearly all of the colour view
    rel = np.abs(depth[both] - truth[both]) / truth[both]
    assert np.median(rel) < 0.002 and np.mean(rel < 0.02) > 0.95
    assert frame.image.shape == (COLOR[1], COLOR[0], 3)


def test_register_depth_moves_between_cameras():
    """A depth camera 8 cm right of the colour camera, with another K: registration lands on the colour view."""
    c2w = indoor_path([0.5])[0]
    Kc, Kd = scaled_K(K_COLOR, COLOR_SIZE, COLOR), scaled_K(K_DEPTH, DEPTH_SIZE, DEPTH)
    depth_to_color = np.eye(4)
    depth_to_color[0, 3] = 0.08  # the depth camera's centre sits at x = +8 cm in the colour camera's frame
    _, raw = render(room_scene(0), Kd, DEPTH, c2w @ depth_to_color)
    _, truth = render(room_scene(0), Kc, COLOR, c2w)
    registered = register_depth(raw, Kd, Kc, COLOR, depth_to_color)
    both = (registered > 0) & (truth > 0)
    rel = np.abs(registered[both] - truth[both]) / truth[both]
    assert both.mean() > 0.85 and np.median(rel) < 0.002 and np.mean(rel < 0.02) > 0.95
    naive = cv2.resize(raw, COLOR, interpolation=cv2.INTER_NEAREST)  # ignoring the offset is clearly worse
    assert np.mean(np.abs(naive - truth)[truth > 0] / truth[truth > 0] < 0.02) < 0.9 * np.mean(rel < 0.02)


def test_index_reads_headers_only(scannet_root):
    sens = scannet_root / "scans" / SCENE / f"{SCENE}.sens"
    header, index, offsets = scannet.index_sens(sens)
    assert header.frames == 12 and header.color_size == COLOR and header.depth_size == DEPTH
    assert header.depth_shift == 1000.0
    # Every frame's blobs lie back to back after its 96-byte header, up to the end of the file.
    ends = offsets + index["c_bytes"].astype(np.int64) + index["d_bytes"].astype(np.int64)
    assert ends[-1] == sens.stat().st_size
    assert (offsets[1:] == ends[:-1] + scannet.FRAME_HEADER.size).all()
    np.testing.assert_allclose(index["pose"][3].reshape(4, 4), indoor_path([3 / 30])[0], atol=1e-6)
    assert index["t_color"][0] == T0_US


@pytest.mark.slow
def test_exporter_folders(tmp_path):
    write_scannet(tmp_path, frames=4, name="scene0001_00", color_size=COLOR, depth_size=DEPTH, lost=[2], export=True)
    ingest("scannet", [tmp_path / "scans"], tmp_path / "out", IngestOptions(size=(256, 96), allow_no_triplets=True),
           progress=False)
    group = zarr.open_group(str(tmp_path / "out" / "scannet" / "store.zarr"), mode="r")["scene0001_00"]
    np.testing.assert_allclose(group["timestamp"][:], np.arange(4) / 30)
    poses = group["pose"][:]
    assert np.isnan(poses[2]).all() and np.allclose(poses[3], indoor_path([3 / 30])[0], atol=1e-5)
    assert (group["depth"][1] > 0).mean() > 0.9


@pytest.mark.slow
@pytest.mark.parametrize("cut", [40, 400, 5000])
def test_truncated_sens(scannet_root, tmp_path, cut):
    sens = scannet_root / "scans" / SCENE / f"{SCENE}.sens"
    broken = tmp_path / "scans" / SCENE / f"{SCENE}.sens"
    broken.parent.mkdir(parents=True)
    data = sens.read_bytes()
    broken.write_bytes(data[:cut] if cut < 1000 else data[:-cut])
    ingest_fails(["ingest", "scannet", tmp_path / "scans", "--out", tmp_path / "out", "--quiet"], str(broken), "truncated",
           tmp_path / "out")


@pytest.mark.slow
def test_bad_sens_header_and_corrupt_depth(scannet_root, tmp_path):
    data = bytearray((scannet_root / "scans" / SCENE / f"{SCENE}.sens").read_bytes())
    wrong = tmp_path / "v3.sens"
    wrong.write_bytes(struct.pack("<I", 3) + data[4:])
    with pytest.raises(InputError, match="version"):
        scannet.discover([wrong], {})
    # Damage the first frame's zlib depth: reading that frame names the file and frame.
    src = scannet.discover([scannet_root / "scans" / SCENE], {})[0]
    _, _, d_off, d_bytes = src.frames[0].key
    data[d_off:d_off + 16] = b"\x00" * 16
    bad = tmp_path / "bad.sens"
    bad.write_bytes(bytes(data))
    src = scannet.discover([bad], {})[0]
    with pytest.raises(InputError, match=r"bad\.sens#0: depth"):
        src.read(src.frames[0])


@pytest.mark.slow
def test_pose_with_15_numbers(tmp_path):
    root = tmp_path / "raw"
    write_scannet(root, frames=2, name="scene0002_00", color_size=(64, 48), depth_size=(32, 24), export=True)
    pose = root / "scans" / "scene0002_00" / "pose" / "1.txt"
    rows = pose.read_text().splitlines()
    rows[3] = " ".join(rows[3].split()[:3])  # 15 numbers: the last row lost one
    pose.write_text("\n".join(rows) + "\n")
    ingest_fails(["ingest", "scannet", root / "scans", "--out", tmp_path / "out", "--quiet"], f"{pose}:4", "fields",
           tmp_path / "out")


def _with_empty_colour(scannet_root, tmp_path, frame: int):
    """A copy of the scene whose frame `frame` holds a colour blob of 0 bytes (the rest of the file intact)."""
    sens = scannet_root / "scans" / SCENE / f"{SCENE}.sens"
    data = sens.read_bytes()
    _, index, offsets = scannet.index_sens(sens)
    c_off, c_bytes = int(offsets[frame]), int(index["c_bytes"][frame])
    header = bytearray(data[c_off - scannet.FRAME_HEADER.size:c_off])
    header[80:88] = struct.pack("<Q", 0)
    out = tmp_path / "scans" / SCENE / f"{SCENE}.sens"
    out.parent.mkdir(parents=True)
    out.write_bytes(data[:c_off - scannet.FRAME_HEADER.size] + bytes(header) + data[c_off + c_bytes:])
    return out


@pytest.mark.slow
def test_empty_colour_blob_is_one_line_or_skipped(scannet_root, tmp_path):
    sens = _with_empty_colour(scannet_root, tmp_path, 4)
    ingest_fails(["ingest", "scannet", sens, "--out", tmp_path / "out", "--scheduler", "threads", "--quiet"],
           f"{sens}#4", "colour image is empty", tmp_path / "out")
    res = cli("ingest", "scannet", sens, "--out", tmp_path / "out2", "--size", "128x48", "--on-error", "skip",
              "--scheduler", "threads", "--quiet", "--allow-no-triplets")
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "out2" / "scannet" / "ingest.json").read_text())
    assert summary["counts"]["frames"] == 11 and summary["counts"]["skipped_frames"] == 1


@pytest.mark.slow
def test_depth_none_keeps_colour_and_drops_depth(scannet_root, scannet_store, tmp_path):
    res = cli("ingest", "scannet", scannet_root / "scans", "--out", tmp_path, "--size", "256x96", "--triplet-dt", "0.1",
              "--depth", "none", "--quiet")
    assert res.exit_code == 0, res.stderr
    plain = zarr.open_group(str(tmp_path / "scannet" / "store.zarr"), mode="r")[SCENE]
    full = zarr.open_group(str(scannet_store / "store.zarr"), mode="r")[SCENE]
    assert "depth" not in plain and plain.attrs["depth"] == "none"
    np.testing.assert_array_equal(plain["rgb"][:], full["rgb"][:])
    np.testing.assert_array_equal(plain["pose"][:], full["pose"][:])
    bad = cli("ingest", "scannet", scannet_root / "scans", "--out", tmp_path / "x", "--depth", "raw", "--quiet")
    assert bad.exit_code == 2 and "--depth must be one of registered, none" in bad.stderr
    other = cli("ingest", "tum", scannet_root, "--out", tmp_path / "y", "--depth", "none", "--quiet")
    assert other.exit_code == 2 and "takes no --depth" in other.stderr


def test_resampled_depth_takes_the_sample_nearest_each_colour_ray():
    """Cameras sharing a centre: colour pixel p takes depth pixel rint(K_depth K_color^-1 p), exactly."""
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 5.0, DEPTH[::-1]).astype(np.float32)
    Kc, Kd = scaled_K(K_COLOR, COLOR_SIZE, COLOR), scaled_K(K_DEPTH, DEPTH_SIZE, DEPTH)
    out = register_depth(depth, Kd, Kc, COLOR, np.eye(4))
    v, u = np.mgrid[0:COLOR[1], 0:COLOR[0]]
    M = Kd @ np.linalg.inv(Kc)
    ud, vd = np.rint(M[0, 0] * u + M[0, 2]).astype(int), np.rint(M[1, 1] * v + M[1, 2]).astype(int)
    inside = (ud >= 0) & (ud < DEPTH[0]) & (vd >= 0) & (vd < DEPTH[1])
    want = np.zeros(COLOR[::-1], np.float32)
    want[inside] = depth[vd[inside], ud[inside]]
    np.testing.assert_array_equal(out, want)


def test_stored_depth_samples_the_depth_camera_once():
    """Depth left on the depth camera's pixels (FrameData.depth_affine): each stored pixel takes the depth pixel
    nearest the point its crop, resize and the registration map it to, exactly; and agrees with registering
    first, then cropping and resizing, except where the two roundings part (edges of pixels)."""
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 5.0, DEPTH[::-1]).astype(np.float32)
    Kc, Kd = scaled_K(K_COLOR, COLOR_SIZE, COLOR), scaled_K(K_DEPTH, DEPTH_SIZE, DEPTH)
    norm = Normalizer(Kc, COLOR, None, (256, 96), "crop")
    affine = resampling(Kd, Kc)
    out = norm.depth(depth, affine)
    (x0, y0, cw, ch), (w, h) = norm.plan.crop, norm.plan.size
    v, u = np.mgrid[0:h, 0:w]
    uc, vc = x0 + (u + 0.5) * cw / w - 0.5, y0 + (v + 0.5) * ch / h - 0.5
    ud, vd = np.rint(affine[0, 0] * uc + affine[0, 2]).astype(int), np.rint(affine[1, 1] * vc + affine[1, 2]).astype(int)
    inside = (ud >= 0) & (ud < DEPTH[0]) & (vd >= 0) & (vd < DEPTH[1])
    want = np.zeros((h, w), np.float32)
    want[inside] = depth[vd[inside], ud[inside]]
    np.testing.assert_array_equal(out, want)
    twice = norm.depth(register_depth(depth, Kd, Kc, COLOR))
    assert np.mean(twice == out) > 0.5  # random depth: every rounding difference shows


def test_sens_index_is_arrays_not_objects(tmp_path):
    """The frame index costs its 96-byte headers and an offset a frame, whatever the frame count."""
    from simvodis_data.pipeline.fixtures.scannet import sens_frame, sens_header

    jpeg = cv2.imencode(".jpg", np.zeros((24, 32, 3), np.uint8))[1].tobytes()
    depth = zlib.compress(bytes(16 * 12 * 2))
    frames = 20_000
    path = tmp_path / "many.sens"
    with open(path, "wb") as f:
        f.write(sens_header(K_COLOR, K_DEPTH, (32, 24), (16, 12), frames))
        f.write(b"".join(sens_frame(np.eye(4), 1 + i, 1 + i, jpeg, depth) for i in range(frames)))
    header, index, offsets = scannet.index_sens(path)
    assert isinstance(index, np.ndarray) and len(index) == len(offsets) == frames
    assert index.nbytes + offsets.nbytes == frames * (96 + 8)
    assert offsets[-1] + len(jpeg) + len(depth) == path.stat().st_size


HALF = (648, 484)  # half of ScanNet's colour size: stored at 256x96 it is decoded at 1/2 (a 648x243 crop)


@pytest.fixture(scope="module")
def reduced(tmp_path_factory):
    """A scene whose colour is at least twice the stored size, ingested (colour decoded at 1/2)."""
    root = tmp_path_factory.mktemp("scannet_half")
    write_scannet(root, frames=12, name=SCENE, color_size=HALF, depth_size=DEPTH)
    out = tmp_path_factory.mktemp("scannet_half_data")
    ingest("scannet", [root / "scans"], out, IngestOptions(size=(256, 96), triplet_dt=0.1, scheduler="threads"),
           progress=False)
    return root / "scans" / SCENE, out / "scannet"


@pytest.mark.slow
def test_colour_decoded_at_half_scale_keeps_K_exact(reduced):
    """Decoding at 1/2 is a resize by 1/2 (pixel u covers native 2u, 2u + 1): the stored K, crop, depth and
    colour agree with what the scene renders to at that K, and with the full-size decode's picture."""
    scene, store_dir = reduced
    group = zarr.open_group(str(store_dir / "store.zarr"), mode="r")[SCENE]
    K = np.array(group.attrs["K"])
    assert group.attrs["decode_scale"] == 2 and group.attrs["crop"] == [0, 120, 648, 244]
    for i in (2, 9):
        _, truth = render(room_scene(0), K, (256, 96), indoor_path([i / 30])[0])
        depth = group["depth"][i].astype(np.float32) * store.depth_scale("indoor")
        both = (depth > 0) & (truth > 0)
        rel = np.abs(depth[both] - truth[both]) / truth[both]
        assert both.mean() > 0.9 and np.median(rel) < 0.003 and np.mean(rel < 0.02) > 0.95
    src = scannet.discover([scene], {})[0]
    full = Normalizer(src.camera.K, src.camera.size, None, (256, 96), "crop")  # decoded whole, resized by area
    np.testing.assert_allclose(K, full.K, rtol=0.005, atol=0.3)  # the crops differ by a native pixel (244, 243 rows)
    # The same native crop, decoded whole: its K is the stored K exactly, and its pixels are the stored ones.
    x0, y0, cw, ch = group.attrs["crop"]
    same_crop = Plan(HALF, (x0, y0, cw, ch), (256, 96), "crop")
    np.testing.assert_allclose(K, transform_K(src.camera.K, same_crop), rtol=0, atol=1e-9)
    whole = src.read(src.frames[5]).image[y0:y0 + ch, x0:x0 + cw]
    reference = cv2.cvtColor(cv2.resize(whole, (256, 96), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
    reference = reference.astype(np.float32)
    stored = group["rgb"][5].astype(np.float32)
    same = np.abs(stored - reference).mean()
    shifted_one = np.abs(stored[:, 1:] - reference[:, :-1]).mean()  # a pixel off: clearly worse
    assert same < 4.0 and shifted_one > 3 * same, (same, shifted_one)


@pytest.mark.slow
def test_warp_with_colour_decoded_at_half_scale(reduced):
    _, store_dir = reduced
    group = zarr.open_group(str(store_dir / "store.zarr"), mode="r")[SCENE]
    trips = pq.read_table(store_dir / "triplets.parquet").to_pandas()
    assert len(trips) >= 3
    for row in trips.itertuples():
        good = triplet_error(group, row.prev, row.center, row.next)
        bad = triplet_error(group, row.prev, row.center, row.next, pose_offset=shifted(0.05))
        assert good < 4.0 and bad > 3 * good, (good, bad)


def test_reduced_camera_is_a_resize_by_the_factor():
    """images.reduced_camera against OpenCV's own JPEG decode at 1/2 and 1/4 of a rendered frame: the decode lines
    up with an area resize by the same factor, and K follows the resize formula."""
    K = scaled_K(K_COLOR, COLOR_SIZE, HALF)
    rgb, _ = render(room_scene(0), K, HALF, indoor_path([0.2])[0])
    data = cv2.imencode(".jpg", rgb, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    for s in (2, 4):
        Ks, size = reduced_camera(K, HALF, s)
        assert size == (HALF[0] // s, HALF[1] // s)
        np.testing.assert_allclose(Ks[:2, :2], K[:2, :2] / s)
        np.testing.assert_allclose(Ks[:2, 2], (K[:2, 2] + 0.5) / s - 0.5)
        decoded = decode_color("frame.jpg", data, HALF, s).astype(np.float32)
        area = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA).astype(np.float32)
        assert np.abs(decoded - area).mean() < 2.5
        assert np.abs(decoded[:, 1:] - area[:, :-1]).mean() > 1.5 * np.abs(decoded - area).mean()
    with pytest.raises(InputError, match="frame.jpg: colour is a 648x484 image, expected 640x480"):
        decode_color("frame.jpg", data, (640, 480), 2)


def test_mild_shrinks_are_bilinear_strong_ones_averaged():
    """Normalizer.rgb averages (INTER_AREA) below a shrink to AREA_BELOW and is bilinear above it, as after a
    decode at 1/2 (648 columns to 640)."""
    img = np.random.default_rng(3).integers(0, 256, (195, 648, 3), dtype=np.uint8)
    K = np.array([[500.0, 0, 324], [0, 500, 97], [0, 0, 1]])
    for size, interp in (((640, 192), cv2.INTER_LINEAR), ((256, 76), cv2.INTER_AREA)):
        norm = Normalizer(K, (648, 195), None, size, "crop")
        x0, y0, cw, ch = norm.plan.crop
        want = cv2.resize(img[y0:y0 + ch, x0:x0 + cw], size, interpolation=interp)
        np.testing.assert_array_equal(norm.rgb(img), want)
