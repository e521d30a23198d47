"""KITTI raw ingest: the CLI end to end, the velodyne projection, standard splits, real files, bad input."""
from __future__ import annotations

import calendar
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr
from typer.testing import CliRunner

from simvodis_data.adapters import kitti
from simvodis_data.adapters.base import InputError
from simvodis_data.adapters.images import read_uint16
from simvodis_data.pipeline.cli.main import app
from simvodis_data.pipeline.ingest.normalize import make_plan, transform_K
from simvodis_data.pipeline.fixtures import kitti as gen
from simvodis_data.pipeline.fixtures.render import outdoor_path, render

ZHOU, TEST = "2011_09_26_drive_0001_sync", "2011_09_26_drive_0002_sync"  # an Eigen-Zhou drive, an Eigen test drive
SIZE, FRAMES = (248, 75), 12  # a fifth of KITTI's 1242x375
TEST_FRAMES = [0, 3, 6, 9]  # Eigen test frames of drive 0002 below 12


def run_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "simvodis_data.pipeline.cli", *map(str, args)], capture_output=True, text=True)


def invoke(*args):
    """The CLI in this process (no interpreter start): for the many short failing runs."""
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> Path:
    return gen.write_kitti_raw(tmp_path_factory.mktemp("kitti_raw"), drives=(ZHOU, TEST), frames=FRAMES, size=SIZE,
                               cameras=(2, 3), annotated=True)


@pytest.fixture(scope="module")
def store(tree, tmp_path_factory) -> Path:
    """The tree ingested through the CLI with both cameras, on a local Dask cluster (4 sequences); frames no
    split list names go to val."""
    out = tmp_path_factory.mktemp("data")
    res = run_cli("ingest", "kitti", tree, "--out", out, "--cameras", "2,3", "--size", "160x48", "--split", "val",
                  "--quiet")
    assert res.returncode == 0, res.stderr
    assert "4 sequences, 48 frames" in res.stdout
    return out / "kitti"


def group(store: Path, name: str) -> zarr.Group:
    return zarr.open_group(str(store / "store.zarr"), mode="r")[name]


# --- end to end ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_cli_ingest_writes_every_sequence(store, tree):
    info = json.loads((store / "ingest.json").read_text())
    names = sorted(f"{d}_image_0{c}" for d in (ZHOU, TEST) for c in (2, 3))
    assert sorted(info["sequences"]) == names and info["counts"]["frames"] == 48
    # The scene facts a mix's leakage guard reads: the Eigen test drive is a test scene (both cameras), the other not.
    assert {n: e["test_scene"] for n, e in info["sequences"].items()} == {n: TEST in n for n in names}
    assert info["sequences"][f"{TEST}_image_03"]["test_scene_reason"] == f"Eigen test drive {TEST.removesuffix('_sync')}"
    assert "odometry test sequence 09" in kitti.held_out("2011_09_30_drive_0033_sync")
    assert kitti.held_out("2011_09_30_drive_0028_sync") is None
    g = group(store, f"{ZHOU}_image_03")
    assert g["rgb"].shape == (FRAMES, 48, 160, 3) and "pose" not in g and "depth" not in g
    K = gen.raw_rig(SIZE).P(3)[:, :3]  # P_rect_03's K: the four rectified cameras share it
    np.testing.assert_allclose(g.attrs["native_K"], K, atol=1e-3)
    np.testing.assert_allclose(g.attrs["K"], transform_K(K, make_plan(SIZE, (160, 48), "crop")), atol=1e-3)
    assert g.attrs["native_size"] == list(SIZE) and g.attrs["environment"] == "outdoor" and g.attrs["fps"] == 10.0
    lines = (tree / "2011_09_26" / ZHOU / "image_03" / "timestamps.txt").read_text().splitlines()
    day, clock = lines[4].split()
    whole, frac = clock.split(".")
    hours, minutes, seconds = map(int, whole.split(":"))  # seconds since midnight of the drive's day
    assert g["timestamp"][4] == ((hours * 60 + minutes) * 60 + seconds) + int(frac.ljust(9, "0")) / 1e9
    trips = pq.read_table(store / "triplets.parquet").to_pandas()
    assert len(trips) > 0 and np.all(np.abs(trips.dt_prev - 0.1036) < 0.01) and set(trips.environment) == {"outdoor"}


@pytest.mark.slow
def test_splits_by_scene(store):
    frames = pq.read_table(store / "frames.parquet").to_pandas()
    test_drive = frames[frames.sequence.str.startswith(TEST)]
    assert set(test_drive.split) == {"test"} and len(test_drive) == 2 * FRAMES  # both cameras, every frame
    zhou = frames[frames.sequence == f"{ZHOU}_image_02"].set_index("frame").split
    assert (zhou.loc[1:] == "train").all()  # listed in eigen_zhou/train_files.txt
    assert zhou.loc[0] == "val"  # listed nowhere: the user's --split
    trips = pq.read_table(store / "triplets.parquet").to_pandas()
    assert set(trips[trips.sequence.str.startswith(TEST)].split) == {"test"}


@pytest.mark.slow
def test_depth_full_only_on_eigen_test_frames(store):
    g = group(store, f"{TEST}_image_02")
    full = g["depth_full"][:]
    assert full.shape == (FRAMES, SIZE[1], SIZE[0]) and g["depth_full"].attrs["size"] == list(SIZE)
    has_points = [i for i in range(FRAMES) if full[i].any()]
    assert has_points == TEST_FRAMES
    for name in (f"{TEST}_image_03", f"{ZHOU}_image_02", f"{ZHOU}_image_03"):
        assert "depth_full" not in group(store, name)  # no Eigen test frame in them


@pytest.mark.slow
def test_annotated_depth_kept_native(store, tree):
    g = group(store, f"{ZHOU}_image_02")
    ann = g["depth_annotated"]
    assert ann.shape == (FRAMES, SIZE[1], SIZE[0]) and ann.attrs["scale"] == 1 / 256
    png = read_uint16(tree / "2011_09_26" / ZHOU / "proj_depth" / "groundtruth" / "image_02" / "0000000005.png")
    np.testing.assert_array_equal(ann[5], png)  # KITTI's own steps of 1/256 m, unchanged
    assert not ann[4].any() and not ann[7].any()  # KITTI annotates neither the first nor the last 5 frames
    info = json.loads((store / "ingest.json").read_text())
    assert "depth_annotated" in info["sequences"][f"{ZHOU}_image_02"]["checksums"]


# --- the velodyne projection -------------------------------------------------------------------------------


@pytest.mark.slow
def test_velodyne_points_land_where_the_geometry_says(store, tree):
    """Each generated point, moved to camera 2 through the generator's own rig, lands on the pixel and
    depth that depth_full holds (the nearest on collisions); points behind the car are dropped."""
    frame = 3
    scan = np.fromfile(tree / "2011_09_26" / TEST / "velodyne_points" / "data" / f"{frame:010d}.bin", "<f4").reshape(-1, 4)
    assert (scan[:, 0] < 0).sum() > 100  # the scan reaches behind the car too
    rig = gen.raw_rig(SIZE)
    t = kitti.read_timestamps(tree / "2011_09_26" / TEST / "image_02" / "timestamps.txt")
    c2w0 = outdoor_path(np.array([t[frame] - t[0]]))[0]
    c2w2 = rig.camera_pose(c2w0, 2)
    world = c2w0 @ gen.velo_to_rect0() @ np.c_[scan[:, :3], np.ones(len(scan))].T
    cam = (np.linalg.inv(c2w2) @ world)[:3].T
    cam = cam[cam[:, 2] > 0]
    uv = np.round((cam @ rig.K.T)[:, :2] / cam[:, 2:]).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < SIZE[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < SIZE[1])
    expect = np.full(SIZE[::-1], np.inf)
    np.minimum.at(expect, (uv[inside, 1], uv[inside, 0]), cam[inside, 2])
    expect[np.isinf(expect)] = 0
    stored = group(store, f"{TEST}_image_02")["depth_full"][frame] / 256.0
    both = (stored > 0) & (expect > 0)
    # The calibration files carry 7 digits, so a point on a pixel border may round the other way.
    assert both.sum() > 0.995 * max((stored > 0).sum(), (expect > 0).sum()) and both.sum() > 2000
    assert np.percentile(np.abs(stored[both] - expect[both]), 99) < 0.01
    # and the points are on the surfaces camera 2 sees: the renderer's z-depth agrees
    _, true = render(gen.street_for(FRAMES, 0), rig.K, SIZE, c2w2)
    seen = both & (true > 0)
    assert seen.sum() > 0.99 * both.sum()
    rel = np.abs(stored[seen] / true[seen] - 1)
    assert np.median(rel) < 0.01 and np.percentile(rel, 90) < 0.03


def test_project_depth_keeps_the_nearest_and_drops_behind():
    P = np.c_[np.array([[100.0, 0, 10], [0, 100, 5], [0, 0, 1]]), np.zeros(3)]
    pts = np.array([[0, 0, 4.0], [0, 0, 2.0], [0, 0, -3.0], [0.03, 0.02, 1.0], [0.1, 0.0, 1.0], [0.0, 0.0675, 1.0],
                    [np.nan, 0, 1.0], [0, np.inf, 1.0], [0, 0, np.inf]])  # an untrusted scan may hold anything
    depth = kitti.project_depth(pts, P, (20, 12))
    assert depth[5, 10] == 2.0  # two points on (10, 5): the nearer; the one behind does not mirror onto it
    assert depth[7, 13] == 1.0  # u = 10 + 3, v = 5 + 2
    assert (depth > 0).sum() == 2  # u = 10 + 10 = 20 and v = round(5 + 6.75) = 12 fall outside the 20x12 image


# --- real files ------------------------------------------------------------------------------------------


def test_real_calibration(real_samples):
    date = real_samples / "kitti_raw" / "2011_09_26"
    calib = kitti.read_calib(date / "calib_cam_to_cam.txt")
    assert "calib_time" not in calib and calib["corner_dist"][0] == 9.95e-2
    P, size = kitti.camera_of(date, 2)
    assert size == (1242, 375)
    np.testing.assert_allclose(P, [[721.5377, 0, 609.5593, 44.85728], [0, 721.5377, 172.854, 0.2163791],
                                   [0, 0, 1, 0.002745884]])
    # A point 20 m straight ahead of the velodyne, by hand: [R|T] gives camera-0 (0.14660, 0.21973, 19.72546),
    # R_rect_00 then (0.00190, 0.13388, 19.72677); P_rect_02 adds t = (0.05985, -0.00036, 0.00275).
    p = kitti.velo_to_image(date, P) @ [20.0, 0, 0, 1]
    np.testing.assert_allclose([p[0] / p[2], p[1] / p[2], p[2]], [611.818, 177.737, 19.7295], atol=2e-3)


def test_real_timestamps(real_samples):
    """The real file's nanosecond strings, every digit kept: seconds since midnight of the drive's day."""
    path = real_samples / "kitti_raw" / "2011_09_26" / f"{ZHOU}" / "image_02" / "timestamps.txt"
    t = kitti.read_timestamps(path)
    assert len(t) == 108
    assert t[0] == 13 * 3600 + 2 * 60 + 25.961661696  # 2011-09-26 13:02:25.961661696
    assert t[1] - t[0] == pytest.approx(0.103123456, abs=1e-11)  # 26.064785152 - 25.961661696
    # each interval to the nanosecond, worked out from the strings in integers (since the epoch, float64 kept
    # only ~0.2 us of them)
    clocks = [line.split()[1] for line in path.read_text().splitlines() if line.strip()]
    nanos = [int(c[:2]) * 3600 * 10 ** 9 + int(c[3:5]) * 60 * 10 ** 9 + int(c[6:8]) * 10 ** 9 + int(c[9:18])
             for c in clocks]
    assert all(len(c) == 18 for c in clocks)  # HH:MM:SS.nnnnnnnnn
    np.testing.assert_allclose(np.diff(t), np.diff(nanos) / 1e9, rtol=0, atol=1e-11)


def test_real_drive_discovers_with_zhou_splits(real_samples):
    src, = kitti.discover([real_samples / "kitti_raw"], {})
    assert src.name == f"{ZHOU}_image_02" and len(src.frames) == 108 and src.default_split is None
    assert src.splits[1] == "train" and src.splits[16] == "val" and src.splits[18] == "val" and 0 not in src.splits
    assert src.depth_full_size is None and src.frames[5].source_rgb.endswith("image_02/data/0000000005.png")


@pytest.mark.slow
def test_real_calibration_on_an_eigen_test_drive(real_samples, tmp_path):
    date = tmp_path / "2011_09_26"
    shutil.copytree(real_samples / "kitti_raw" / "2011_09_26", date)
    (date / ZHOU).rename(date / TEST)
    src, = kitti.discover([tmp_path], {})
    assert src.default_split == "test" and src.splits == {} and src.depth_full_size == (1242, 375)
    (date / "calib_velo_to_cam.txt").unlink()
    with pytest.raises(InputError, match="calib_velo_to_cam.txt: file is missing"):
        kitti.discover([tmp_path], {})


# --- bad input -------------------------------------------------------------------------------------------


@pytest.fixture
def broken(tree, tmp_path) -> Path:
    dst = tmp_path / "raw"
    shutil.copytree(tree, dst)
    return dst


def _missing_calib(root: Path) -> tuple[str, str]:
    (root / "2011_09_26" / "calib_cam_to_cam.txt").unlink()
    return "calib_cam_to_cam.txt", "missing"


def _truncated_png(root: Path) -> tuple[str, str]:
    png = root / "2011_09_26" / ZHOU / "image_02" / "data" / "0000000004.png"
    png.write_bytes(png.read_bytes()[:2000])
    return "image_02/data/0000000004.png", "truncated"


def _velodyne_size(root: Path) -> tuple[str, str]:
    scan = root / "2011_09_26" / TEST / "velodyne_points" / "data" / "0000000006.bin"
    scan.write_bytes(scan.read_bytes()[:-6])
    return "velodyne_points/data/0000000006.bin", "16 bytes"


def _bad_timestamp(root: Path) -> tuple[str, str]:
    path = root / "2011_09_26" / TEST / "image_02" / "timestamps.txt"
    lines = path.read_text().splitlines()
    lines[7] = lines[7].replace(":", "-", 1)
    path.write_text("\n".join(lines) + "\n")
    return "timestamps.txt:8", "not a time"


def _p_rect_short(root: Path) -> tuple[str, str]:
    path = root / "2011_09_26" / "calib_cam_to_cam.txt"
    path.write_text("\n".join(" ".join(l.split()[:-1]) if l.startswith("P_rect_02") else l
                              for l in path.read_text().splitlines()) + "\n")
    return "calib_cam_to_cam.txt", "P_rect_02 has 11 numbers"


def _timestamps_short(root: Path) -> tuple[str, str]:
    path = root / "2011_09_26" / ZHOU / "image_02" / "timestamps.txt"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-3]) + "\n")
    return "image_02/timestamps.txt", f"lists {len(lines) - 3} frames, but"


@pytest.mark.slow
@pytest.mark.parametrize("damage", [_missing_calib, _truncated_png, _velodyne_size, _bad_timestamp, _p_rect_short,
                                    _timestamps_short])
def test_bad_input_one_line_error(broken, tmp_path, damage):
    where, what = damage(broken)
    res = invoke("ingest", "kitti", broken, "--out", tmp_path / "out", "--size", "160x48", "--scheduler", "threads",
                  "--quiet")
    assert res.exit_code == 2
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and where in err[0] and what in err[0], res.stderr
    assert not (tmp_path / "out" / "kitti" / "ingest.json").exists()


def test_bad_cameras_option(tree, tmp_path):
    res = invoke("ingest", "kitti", tree, "--out", tmp_path, "--cameras", "1,2", "--quiet")
    assert res.exit_code == 2 and "--cameras" in res.stderr
