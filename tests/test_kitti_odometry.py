"""KITTI odometry ingest: camera-2 poses (the warp test with rendered depth), splits, real poses, bad input."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr
from typer.testing import CliRunner

from simvodis_data.adapters import kitti_odometry as odo
from simvodis_data.adapters.base import InputError
from simvodis_data.pipeline.cli.main import app
from simvodis_data.pipeline.ingest.normalize import make_plan, transform_K
from simvodis_data.pipeline.fixtures import kitti as gen
from simvodis_data.pipeline.fixtures.render import outdoor_path, render
from warping import warp_into
from conftest import shifted

SIZE, FRAMES = (640, 194), 8  # about half of odometry 00's 1241x376
STORED = (640, 192)  # a 1-row crop, no resampling


def run_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "simvodis_data.pipeline.cli", *map(str, args)], capture_output=True, text=True)


def invoke(*args):
    """The CLI in this process (no interpreter start): for the many short failing runs."""
    return CliRunner().invoke(app, [str(a) for a in args])


def median_error(centre: np.ndarray, warped: np.ndarray, valid: np.ndarray) -> float:
    """Median absolute grey-level difference over the pixels with a valid projection."""
    assert valid.mean() > 0.6
    return float(np.median(np.abs(centre.astype(np.float32) - warped).mean(axis=-1)[valid]))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kitti_odometry")
    gen.write_kitti_odometry(root, sequences=("00",), frames=FRAMES, size=SIZE)
    return gen.write_kitti_odometry(root, sequences=("09",), frames=3, size=SIZE)


@pytest.fixture(scope="module")
def store(dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("data")
    res = run_cli("ingest", "kitti-odometry", dataset, "--out", out, "--size", f"{STORED[0]}x{STORED[1]}", "--quiet")
    assert res.returncode == 0, res.stderr
    assert "2 sequences, 11 frames" in res.stdout
    return out / "kitti-odometry"


def group(store: Path, name: str) -> zarr.Group:
    return zarr.open_group(str(store / "store.zarr"), mode="r")[name]


def true_cam2(dataset: Path, seq: str) -> tuple[np.ndarray, np.ndarray]:
    """The generator's camera-0 pose at frame 0 and camera 2's true poses, in the scene's world."""
    t = odo.read_times(dataset / "sequences" / seq / "times.txt")
    cam0 = outdoor_path(t)
    rig = gen.odometry_rig(SIZE)
    return cam0[0], np.stack([rig.camera_pose(c, 2) for c in cam0])


# --- geometry ----------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_stored_poses_are_camera_2(store, dataset):
    """Stored poses are camera 2's, relative to camera 0 at frame 0 (not camera 0's, as poses/00.txt has them)."""
    origin, cam2 = true_cam2(dataset, "00")
    stored = group(store, "00_image_2")["pose"][:]
    np.testing.assert_allclose(stored, np.linalg.inv(origin) @ cam2, atol=2e-4)
    assert abs(stored[0, 0, 3] + 0.0599) < 1e-3  # camera 2 sits ~6 cm left of camera 0


@pytest.mark.slow
def test_warp_with_rendered_depth(store, dataset):
    """Depth rendered at the stored K and size for the stored centre pose warps the neighbours onto the centre
    frame; a 5 cm error in the centre pose shows.

    Judged by the median over pixels: the edges a 0.8 m step uncovers, and far ground seen at grazing angles
    (sub-pixel texture), differ under any pose and say nothing about it."""
    g = group(store, "00_image_2")
    K = np.array(g.attrs["K"])
    origin, _ = true_cam2(dataset, "00")
    trips = pq.read_table(store / "triplets.parquet").to_pandas()
    trips = trips[trips.sequence == "00_image_2"]
    assert len(trips) >= FRAMES - 4
    scene = gen.street_for(FRAMES, 0)
    for row in trips.iloc[[0, -1]].itertuples():
        poses = g["pose"][[row.prev, row.center, row.next]]
        errors = {}
        for label, offset in (("good", np.eye(4)), ("bad", shifted(0.05))):
            centre = poses[1] @ offset
            _, depth = render(scene, K, STORED, origin @ centre)
            errors[label] = np.mean([median_error(g["rgb"][row.center], *warp_into(g["rgb"][i], depth, K, centre, p))
                                     for i, p in ((row.prev, poses[0]), (row.next, poses[2]))])
        assert errors["good"] < 2.0, errors
        assert errors["bad"] > 5 * errors["good"] and errors["bad"] > 10.0, errors


@pytest.mark.slow
def test_K_and_attributes(store):
    g = group(store, "00_image_2")
    K = gen.odometry_rig(SIZE).K
    np.testing.assert_allclose(g.attrs["native_K"], K, atol=1e-6)
    np.testing.assert_allclose(g.attrs["K"], transform_K(K, make_plan(SIZE, STORED, "crop")), atol=1e-6)
    assert g.attrs["native_size"] == list(SIZE) and g.attrs["environment"] == "outdoor"
    assert g.attrs["kitti_raw_drive"] == "2011_10_03_drive_0027_sync"
    assert g["rgb"].shape == (FRAMES, STORED[1], STORED[0], 3)


@pytest.mark.slow
def test_splits(store):
    frames = pq.read_table(store / "frames.parquet").to_pandas()
    assert set(frames[frames.sequence == "09_image_2"].split) == {"test"}
    assert set(frames[frames.sequence == "00_image_2"].split) == {"train"}
    info = json.loads((store / "ingest.json").read_text())
    assert info["counts"]["sequences"] == 2
    # The scene facts a mix's leakage guard reads: 09 is an odometry test sequence, 00 was cut from an Eigen test
    # drive (2011_10_03_drive_0027), so both stay out of training mixes; 08 comes from a training drive.
    seqs = info["sequences"]
    assert seqs["09_image_2"]["test_scene"] and "odometry test sequence 09" in seqs["09_image_2"]["test_scene_reason"]
    assert seqs["00_image_2"]["test_scene"] and seqs["00_image_2"]["derived_from"] == ["kitti/2011_10_03_drive_0027_sync"]
    assert "cut from Eigen test drive 2011_10_03_drive_0027" in seqs["00_image_2"]["test_scene_reason"]
    assert group(store, "00_image_2").attrs["test_scene"] is True
    assert odo.held_out("08") is None and odo.held_out("10")


# --- real files --------------------------------------------------------------------------------------------


def test_real_poses_and_times(real_samples):
    poses = odo.read_poses(real_samples / "kitti_odometry" / "00.txt")
    t = odo.read_times(real_samples / "kitti_odometry" / "00_times.txt")
    assert poses.shape == (4541, 4, 4) and len(t) == 4541
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)
    np.testing.assert_allclose(poses[2, :3, 3], [-9.374345e-02, -5.676064e-02, 1.716275])
    np.testing.assert_allclose(poses[-1, :3, 3], [-5.583931, -3.562758, 96.96153])
    np.testing.assert_allclose(poses[-1, 0, :3], [9.989093e-01, -9.331753e-03, -4.575093e-02])
    assert t[1] == 0.1037359 and t[-1] == 470.5816


def test_real_poses_move_to_camera_2(real_samples):
    """Odometry 00's P2 (devkit calib.txt): t = K^-1 P2[:, 3] = (0.059938, -0.001131, 0.003780) by hand, so
    camera 2 at frame 2 sits at pose_0 translation - R · t."""
    P2 = np.array([[718.856, 0, 607.1928, 45.38225], [0, 718.856, 185.2157, -0.1130887], [0, 0, 1, 0.003779761]])
    offset = odo.camera_offset(P2)
    np.testing.assert_allclose(offset[:3, 3], [-0.059938, 0.001131, -0.003780], atol=1e-6)
    pose = odo.read_poses(real_samples / "kitti_odometry" / "00.txt")[2] @ offset
    R = np.array([[9.999910e-01, 1.048972e-03, -4.131348e-03], [-1.058514e-03, 9.999968e-01, -2.308104e-03],
                  [4.128913e-03, 2.312456e-03, 9.999887e-01]])
    np.testing.assert_allclose(pose[:3, 3], [-9.374345e-02, -5.676064e-02, 1.716275] - R @ [0.059938, -0.001131, 0.003780],
                               atol=1e-6)


@pytest.mark.slow
def test_real_poses_with_generated_frames(real_samples, tmp_path):
    """The real 00.txt and times.txt read as one sequence: counts agree, so the pairing is row by row."""
    seq = tmp_path / "dataset" / "sequences" / "00"
    seq.mkdir(parents=True)
    (tmp_path / "dataset" / "poses").mkdir()
    shutil.copy(real_samples / "kitti_odometry" / "00.txt", tmp_path / "dataset" / "poses" / "00.txt")
    shutil.copy(real_samples / "kitti_odometry" / "00_times.txt", seq / "times.txt")
    rig = gen.odometry_rig((64, 20))
    (seq / "calib.txt").write_text("".join(f"P{c}: " + " ".join(f"{v:.12e}" for v in rig.P(c).ravel()) + "\n" for c in range(4)))
    (seq / "image_2").mkdir()
    cv2.imwrite(str(seq / "image_2" / "000000.png"), np.zeros((20, 64, 3), np.uint8))
    for i in range(1, 4541):  # times.txt lists 4541 frames: the image folder holds as many
        os.link(seq / "image_2" / "000000.png", seq / "image_2" / f"{i:06d}.png")
    src, = odo.discover([tmp_path / "dataset"], {})
    assert len(src.frames) == 4541 and src.has_pose and src.frames[4540].timestamp == 470.5816
    assert src.default_split is None and src.camera.size == (64, 20)


# --- bad input ---------------------------------------------------------------------------------------------


@pytest.fixture
def broken(dataset, tmp_path) -> Path:
    dst = tmp_path / "dataset"
    shutil.copytree(dataset, dst)
    return dst


def _pose_11(root: Path) -> tuple[str, str]:
    path = root / "poses" / "00.txt"
    lines = path.read_text().splitlines()
    lines[3] = " ".join(lines[3].split()[:11])
    path.write_text("\n".join(lines) + "\n")
    return "00.txt:4", "expected 12 fields, found 11"


def _missing_calib(root: Path) -> tuple[str, str]:
    (root / "sequences" / "09" / "calib.txt").unlink()
    return "09/calib.txt", "missing"


def _truncated_png(root: Path) -> tuple[str, str]:
    png = root / "sequences" / "00" / "image_2" / "000005.png"
    png.write_bytes(png.read_bytes()[:3000])
    return "image_2/000005.png", "truncated"


def _pose_count(root: Path) -> tuple[str, str]:
    path = root / "poses" / "00.txt"
    path.write_text("\n".join(path.read_text().splitlines()[:-1]) + "\n")
    return "00.txt", f"{FRAMES - 1} poses for the {FRAMES} frames"


def _not_rotation(root: Path) -> tuple[str, str]:
    path = root / "poses" / "00.txt"
    lines = path.read_text().splitlines()
    fields = lines[2].split()
    fields[0] = "2.0"
    lines[2] = " ".join(fields)
    path.write_text("\n".join(lines) + "\n")
    return "00.txt:3", "not a rotation"


def _times_short(root: Path) -> tuple[str, str]:
    path = root / "sequences" / "00" / "times.txt"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-2]) + "\n")
    return "00/times.txt", f"lists {len(lines) - 2} frames, but"


def _times_repeat(root: Path) -> tuple[str, str]:
    path = root / "sequences" / "00" / "times.txt"
    lines = path.read_text().splitlines()
    lines[4] = lines[3]
    path.write_text("\n".join(lines) + "\n")
    return "00/times.txt:5", "repeats the previous timestamp"  # not "out of order": it is not


def _singular_projection(root: Path) -> tuple[str, str]:
    path = root / "sequences" / "00" / "calib.txt"
    path.write_text("".join(("P2: " + " ".join(["0"] * 12) + "\n") if l.startswith("P2:") else l + "\n"
                            for l in path.read_text().splitlines()))
    return "00/calib.txt", "P2 is not a rectified projection"


@pytest.mark.slow
@pytest.mark.parametrize("damage", [_pose_11, _missing_calib, _truncated_png, _pose_count, _not_rotation, _times_short,
                                    _times_repeat, _singular_projection])
def test_bad_input_one_line_error(broken, tmp_path, damage):
    where, what = damage(broken)
    res = invoke("ingest", "kitti-odometry", broken, "--out", tmp_path / "out", "--size", "160x48",
                  "--scheduler", "threads", "--quiet")
    assert res.exit_code == 2
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and where in err[0] and what in err[0], res.stderr
    assert not (tmp_path / "out" / "kitti-odometry" / "ingest.json").exists()


def test_no_sequences_is_an_error(tmp_path):
    with pytest.raises(InputError, match="no KITTI odometry sequence"):
        odo.discover([tmp_path], {})


def test_shipped_split_lists_are_read_inside_a_confined_ingest(tmp_path):
    """Confinement is for dataset files: the project's own split lists (manifests/) lie outside any dataset
    folder and are read while it holds (a fresh process's first look at the Eigen list was refused)."""
    from simvodis_data.adapters import files, kitti_odometry

    kitti_odometry.eigen_test_drives.cache_clear()
    with files.confined([tmp_path]):
        assert kitti_odometry.held_out("01") is None and kitti_odometry.held_out("00")
        with pytest.raises(InputError, match="outside the dataset folders"):
            files.read_bytes(__file__, 1 << 20)
