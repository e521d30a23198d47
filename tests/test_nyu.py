"""NYU Depth v2: raw PPM/PGM decoding and registration, the labeled .mat test set, real files, bad input, the CLI."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
import scipy.io
import zarr
from conftest import cli, ingest_fails

from simvodis_data.adapters import nyu
from simvodis_data.adapters.base import InputError
from simvodis_data.adapters.images import read_rgb
from simvodis_data.manifests import split_file
from simvodis_data.pipeline.fixtures.nyu import labeled_frames, write_nyu_labeled, write_nyu_raw, write_pgm16_le
from simvodis_data.pipeline.fixtures.render import indoor_path, render, room_scene

SCENE = "bedroom_0001"
LABELED_SIZE = (64, 48)  # the .mat format takes any size; the real file is 640x480
DISTINCT = 7




@pytest.fixture(scope="session")
def nyu_raw(tmp_path_factory):
    return write_nyu_raw(tmp_path_factory.mktemp("nyu_raw"), frames=4, name=SCENE).parent


@pytest.fixture(scope="session")
def nyu_labeled(tmp_path_factory):
    rgb, depth = labeled_frames(DISTINCT, LABELED_SIZE)
    path = write_nyu_labeled(tmp_path_factory.mktemp("nyu_labeled") / "nyu_depth_v2_labeled.mat", rgb, depth)
    return path, rgb, depth


@pytest.fixture(scope="session")
def nyu_store(nyu_raw, nyu_labeled, tmp_path_factory):
    out = tmp_path_factory.mktemp("nyu_data")
    res = cli("ingest", "nyu", nyu_raw, "--labeled", nyu_labeled[0], "--out", out, "--size", "64x48",
              "--scheduler", "threads", "--quiet")
    assert res.exit_code == 0, res.stderr
    return out / "nyu"


@pytest.mark.slow
def test_cli_raw_and_labeled(nyu_store, nyu_labeled):
    summary = json.loads((nyu_store / "ingest.json").read_text())
    assert summary["counts"]["frames"] == 4 + 654 and summary["counts"]["triplets"] == 0
    assert summary["options"]["extra"]["labeled"] == str(nyu_labeled[0])
    frames = pq.read_table(nyu_store / "frames.parquet").to_pandas()
    assert set(frames[frames.sequence == "labeled_test"].split) == {"test"}
    assert set(frames[frames.sequence == SCENE].split) == {"train"}
    assert frames[frames.sequence == SCENE].source_rgb.str.contains(r"/r-\d+\.\d+-\d+\.ppm$").all()
    group = zarr.open_group(str(nyu_store / "store.zarr"), mode="r")
    assert group[SCENE].attrs["distortion"] == pytest.approx(nyu.DIST_RGB.tolist())
    assert "pose" not in group[SCENE]


@pytest.mark.slow
def test_labeled_frames_are_the_official_test_frames(nyu_store, nyu_labeled):
    _, rgb, depth = nyu_labeled
    test = [int(v) for v in split_file("nyu", "test_indices.txt").read_text().split()]
    group = zarr.open_group(str(nyu_store / "store.zarr"), mode="r")["labeled_test"]
    assert group.attrs["frames"] == 654 and group.attrs["intrinsics_known"]
    for j in (0, 1, 2, 100, 653):
        k = (test[j] - 1) % DISTINCT  # the generated file cycles through DISTINCT frames
        np.testing.assert_array_equal(group["rgb"][j], rgb[k])
        stored = group["depth"][j].astype(np.float64) * group["depth"].attrs["scale"]
        np.testing.assert_allclose(stored, depth[k], atol=1e-4)


def test_raw_depth_registered_to_rgb(nyu_raw):
    src = nyu.discover([nyu_raw / SCENE], {})[0]
    assert len(src.frames) == 4  # one frame per depth frame; the extra rgb frame pairs with none
    ref = src.frames[2]
    frame = src.read(ref)
    t = ref.timestamp - 1294439283.0
    # The truth: what the (distorted) rgb camera sees at the depth frame's time.
    _, truth = render(room_scene(0), nyu.K_RGB, nyu.NATIVE_SIZE, indoor_path([t])[0], nyu.DIST_RGB)
    both = (frame.depth > 0) & (truth > 0)
    assert both.mean() > 0.8
    rel = np.abs(frame.depth[both] - truth[both]) / truth[both]
    # Kinect disparity steps are ~z/351 of z: about 1 % at 3.5 m.
    assert np.median(rel) < 0.01 and np.mean(rel < 0.03) > 0.9


def test_depth_to_rgb_is_the_toolbox_extrinsic():
    T = nyu.DEPTH_TO_RGB
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-6)
    centre = -T[:3, :3].T @ T[:3, 3]  # the rgb camera's centre in the depth camera's frame
    np.testing.assert_allclose(centre, [0.02503, 0.0, 0.0], atol=1.5e-3)


def test_real_depth_pgm_is_little_endian(real_samples):
    path = real_samples / "nyu" / "NYU_depth.pgm"
    data = path.read_bytes()
    assert data.startswith(b"P5\n640 480\n65535\n") or data.split()[3] == b"65535"
    raw = nyu.read_pgm16_le(path)
    assert raw.shape == (480, 640) and raw[0, 0] == 2047  # bytes ff 07: no return, little-endian
    # By hand at pixel (u, v) = (320, 240): the two sample bytes after the header, low byte first.
    header = len(data) - 640 * 480 * 2
    lo, hi = data[header + 2 * (240 * 640 + 320)], data[header + 2 * (240 * 640 + 320) + 1]
    value = lo + 256 * hi
    assert value == raw[240, 320] and 300 < value < 1084
    metres = nyu.raw_to_metres(raw)
    assert metres[240, 320] == pytest.approx(351.3 / (1092.5 - value), rel=1e-6)
    assert metres[0, 0] == 0.0
    valid = metres[metres > 0]
    assert valid.size > 0.5 * metres.size and 0.4 < np.median(valid) < 10.0


@pytest.mark.slow
def test_real_pair_ingests(real_samples, tmp_path):
    scene = tmp_path / "raw" / "living_room_0001"
    scene.mkdir(parents=True)
    shutil.copy(real_samples / "nyu" / "NYU_color.ppm", scene / "r-1300917867.250227-2209795024.ppm")
    shutil.copy(real_samples / "nyu" / "NYU_depth.pgm", scene / "d-1300917867.243587-2209236012.pgm")
    assert read_rgb(scene / "r-1300917867.250227-2209795024.ppm").shape == (480, 640, 3)
    res = cli("ingest", "nyu", tmp_path / "raw", "--out", tmp_path / "out", "--size", "160x120", "--quiet")
    assert res.exit_code == 2 and "gives no triplets: 1 frames" in res.stderr  # one frame: no training data
    res = cli("ingest", "nyu", tmp_path / "raw", "--out", tmp_path / "out", "--size", "160x120", "--quiet",
              "--allow-no-triplets")
    assert res.exit_code == 0, res.stderr
    group = zarr.open_group(str(tmp_path / "out" / "nyu" / "store.zarr"), mode="r")["living_room_0001"]
    depth = group["depth"][0] * group["depth"].attrs["scale"]
    assert (depth > 0).mean() > 0.4 and 0.4 < np.median(depth[depth > 0]) < 10.0


def test_real_splits_mat_matches_shipped_list(real_samples):
    mat = scipy.io.loadmat(str(real_samples / "nyu" / "splits.mat"))
    test = mat["testNdxs"].ravel().astype(int)
    train = mat["trainNdxs"].ravel().astype(int)
    assert len(test) == 654 and len(train) == 795
    shipped = nyu.read_index_list(split_file("nyu", "test_indices.txt"))
    assert shipped == test.tolist()
    assert nyu.read_index_list(split_file("nyu", "train_indices.txt")) == train.tolist()
    assert sorted(set(test) | set(train)) == list(range(1, 1450)) and not set(test) & set(train)


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["size", "truncated", "ascii"])
def test_bad_depth_pgm(nyu_raw, tmp_path, damage):
    scene = tmp_path / "raw" / SCENE
    shutil.copytree(nyu_raw / SCENE, scene)
    pgm = sorted(scene.glob("d-*.pgm"))[1]
    if damage == "size":
        write_pgm16_le(pgm, np.full((240, 320), 800, np.uint16))
        what = "size 320x240"
    elif damage == "truncated":
        pgm.write_bytes(pgm.read_bytes()[:-1000])
        what = "truncated"
    else:
        pgm.write_bytes(b"P2\n640 480\n65535\n" + b"800 " * 10)
        what = "P5"
    ingest_fails(["ingest", "nyu", tmp_path / "raw", "--out", tmp_path / "out", "--quiet"], str(pgm), what, tmp_path / "out")


@pytest.mark.slow
@pytest.mark.parametrize("content", [b"", b"MATLAB 5.0 MAT-file garbage" * 10, "v5"])
def test_unreadable_labeled_mat(nyu_raw, tmp_path, content):
    bad = tmp_path / "nyu_depth_v2_labeled.mat"
    if content == "v5":
        scipy.io.savemat(str(bad), {"images": np.zeros((2, 2))})
    else:
        bad.write_bytes(content)
    ingest_fails(["ingest", "nyu", nyu_raw, "--labeled", bad, "--out", tmp_path / "out", "--quiet"], str(bad), "MATLAB",
           tmp_path / "out")


def test_labeled_with_wrong_arrays(tmp_path):
    rgb, depth = labeled_frames(2, (16, 12))
    path = write_nyu_labeled(tmp_path / "short.mat", rgb, depth, count=10)
    with pytest.raises(InputError, match="expected uint8 \\(1449"):
        nyu.discover([path], {})
