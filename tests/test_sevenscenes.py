"""7-Scenes: the warp test, splits by sequence, real depth/pose/split files, bad input, the CLI."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr
from conftest import cli, ingest_fails, shifted

from simvodis_data.adapters import sevenscenes
from simvodis_data.pipeline.fixtures.sevenscenes import format_number, write_7scenes
from warping import triplet_error




@pytest.fixture(scope="session")
def sevenscenes_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("7scenes")
    write_7scenes(root, scene="office", sequences={1: "train", 2: "test"}, frames=7)
    return root


@pytest.fixture(scope="session")
def sevenscenes_store(sevenscenes_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("7scenes_data")
    res = cli("ingest", "7scenes", sevenscenes_root, "--out", out, "--triplet-dt", "0.0667", "--scheduler", "threads",
              "--quiet")
    assert res.exit_code == 0, res.stderr
    return out / "7scenes"


def test_cli_splits_by_sequence(sevenscenes_store):
    summary = json.loads((sevenscenes_store / "ingest.json").read_text())
    assert summary["counts"]["sequences"] == 2 and summary["counts"]["frames"] == 14
    frames = pq.read_table(sevenscenes_store / "frames.parquet").to_pandas()
    assert frames.groupby("sequence").split.agg(set).to_dict() == {"office_seq-01": {"train"}, "office_seq-02": {"test"}}
    trips = pq.read_table(sevenscenes_store / "triplets.parquet").to_pandas()
    assert len(trips) and (trips.split == trips.sequence.map({"office_seq-01": "train", "office_seq-02": "test"})).all()


@pytest.mark.slow
def test_warp(sevenscenes_store):
    group = zarr.open_group(str(sevenscenes_store / "store.zarr"), mode="r")["office_seq-01"]
    trips = pq.read_table(sevenscenes_store / "triplets.parquet").to_pandas()
    trips = trips[trips.sequence == "office_seq-01"]
    assert len(trips) >= 3
    for row in trips.itertuples():
        good = triplet_error(group, row.prev, row.center, row.next)
        bad = triplet_error(group, row.prev, row.center, row.next, pose_offset=shifted(0.05))
        assert good < 3.0, f"warp error {good:.2f} grey levels with the true pose"
        assert bad > 3 * good and bad > 8.0, f"a 5 cm pose error gives only {bad:.2f} (true pose {good:.2f})"


def test_invalid_depth_is_unknown(sevenscenes_root):
    depth = sevenscenes.read_depth(sevenscenes_root / "office" / "seq-01" / "frame-000000.depth.png")
    assert (depth[:24, :32] == 0).all()  # 65535 in the file
    assert (depth[24:, 32:] > 0).all() and depth.max() < 10


def test_real_pose_by_hand(real_samples):
    path = real_samples / "7scenes" / "stairs" / "seq-01" / "frame-000000.pose.txt"
    raw = path.read_bytes()
    assert b"\t" in raw and b"\r\n" in raw and b"e-001" in raw  # the real quirks are there
    pose = sevenscenes.read_pose(path)
    # First row of the file: 9.3817085e-001 -2.6860735e-001 2.1809216e-001 -1.4903377e+000
    assert pose[0, 0] == pytest.approx(0.93817085) and pose[0, 3] == pytest.approx(-1.4903377)
    assert pose[2, 2] == pytest.approx(0.89383817) and pose[1, 3] == pytest.approx(-0.49737796)
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=5e-4)  # KinectFusion: not quite orthonormal
    assert format_number(pose[0, 0]) == "9.3817085e-001"  # the generator writes the same format


def test_real_depth_and_splits(real_samples):
    scene = real_samples / "7scenes" / "stairs"
    assert sevenscenes.scene_splits(scene) == {1: "test", 4: "test", 2: "train", 3: "train"}
    path = scene / "seq-02" / "frame-000001.depth.png"
    mm = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    depth = sevenscenes.read_depth(path)
    v, u = 240, 320
    assert mm.dtype == np.uint16 and depth[v, u] == pytest.approx(mm[v, u] / 1000.0)
    valid = depth[depth > 0]
    assert valid.size > 0.5 * depth.size and 0.3 < np.median(valid) < 5.0


@pytest.mark.slow
def test_real_samples_ingest(real_samples, tmp_path):
    res = cli("ingest", "7scenes", real_samples / "7scenes", "--out", tmp_path, "--size", "320x96", "--quiet",
              "--allow-no-triplets")  # 3 frames a sequence: none 1/3 s apart
    assert res.exit_code == 0, res.stderr
    frames = pq.read_table(tmp_path / "7scenes" / "frames.parquet").to_pandas()
    assert len(frames) == 12 and frames.source_rgb.str.endswith(".color.jpg").all()
    assert frames.groupby("sequence").split.first().to_dict() == {
        "stairs_seq-01": "test", "stairs_seq-02": "train", "stairs_seq-03": "train", "stairs_seq-04": "test"}
    group = zarr.open_group(str(tmp_path / "7scenes" / "store.zarr"), mode="r")["stairs_seq-01"]
    np.testing.assert_allclose(group["pose"][0][0, 3], -1.4903377)


@pytest.mark.slow
def test_pose_with_15_numbers(real_samples, tmp_path):
    root = tmp_path / "7scenes"
    shutil.copytree(real_samples / "7scenes", root)
    pose = root / "stairs" / "seq-03" / "frame-000001.pose.txt"
    pose.chmod(0o644)
    lines = pose.read_bytes().split(b"\r\n")
    lines[2] = b"\t".join(lines[2].split(b"\t")[:3])  # third row loses its last number
    pose.write_bytes(b"\r\n".join(lines))
    ingest_fails(["ingest", "7scenes", root, "--out", tmp_path / "out", "--scheduler", "threads", "--quiet"],
           f"{pose}:3", "found 3", tmp_path / "out")


@pytest.mark.slow
def test_bad_split_list_and_depth(real_samples, tmp_path):
    root = tmp_path / "7scenes"
    shutil.copytree(real_samples / "7scenes", root)
    split = root / "stairs" / "TestSplit.txt"
    split.chmod(0o644)
    split.write_bytes(b"sequence1\r\nseq4\r\n")
    ingest_fails(["ingest", "7scenes", root, "--out", tmp_path / "out", "--scheduler", "threads", "--quiet"],
           f"{split}:2", "sequenceN", tmp_path / "out")
    split.write_bytes(b"sequence1\r\nsequence4\r\n")
    depth = root / "stairs" / "seq-04" / "frame-000002.depth.png"
    depth.chmod(0o644)
    cv2.imwrite(str(depth), np.zeros((240, 320), np.uint16))
    ingest_fails(["ingest", "7scenes", root, "--out", tmp_path / "out", "--scheduler", "threads", "--quiet"],
           str(depth), "320x240", tmp_path / "out")
