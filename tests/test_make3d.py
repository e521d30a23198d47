"""Make3D: stills with their native laser grid (depth_full), no triplets, unknown intrinsics, bad input, the CLI."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
import scipy.io
import zarr
from conftest import cli, ingest_fails

from simvodis_data.adapters import make3d
from simvodis_data.pipeline.fixtures.make3d import write_make3d

IMAGE = (96, 128)  # W, H: a small portrait still (the real ones are 1704x2272)




@pytest.fixture(scope="session")
def make3d_root(tmp_path_factory):
    return write_make3d(tmp_path_factory.mktemp("make3d"), test=3, train=2, image_size=IMAGE)


@pytest.fixture(scope="session")
def make3d_store(make3d_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("make3d_data")
    # A triplet step that would pair neighbours if the stills were a video: stills must still give none.
    res = cli("ingest", "make3d", make3d_root, "--out", out, "--size", "64x32", "--triplet-dt", "1",
              "--scheduler", "threads", "--quiet")
    assert res.exit_code == 0, res.stderr
    return out / "make3d"


@pytest.mark.slow
def test_cli_stills_without_triplets(make3d_store):
    summary = json.loads((make3d_store / "ingest.json").read_text())
    assert summary["counts"] == {**summary["counts"], "sequences": 2, "frames": 5, "triplets": 0}
    trips = pq.read_table(make3d_store / "triplets.parquet")
    assert trips.num_rows == 0 and trips.schema.field("split").type == "string"
    frames = pq.read_table(make3d_store / "frames.parquet").to_pandas()
    assert frames.groupby("sequence").split.agg(set).to_dict() == {"test134": {"test"}, "train400": {"train"}}
    assert frames.source_rgb.str.contains(r"/Test134/img-|/Train400Img/img-").all()


def test_depth_full_is_the_native_grid(make3d_root, make3d_store):
    group = zarr.open_group(str(make3d_store / "store.zarr"), mode="r")["test134"]
    assert group.attrs["intrinsics_known"] is False and group.attrs["environment"] == "outdoor"
    assert "depth" not in group and group["depth_full"].shape == (3, 55, 305)
    assert group["depth_full"].attrs["size"] == [305, 55]
    first = sorted((make3d_root / "Gridlaserdata").glob("*.mat"))[0]
    truth = scipy.io.loadmat(str(first))["Position3DGrid"][:, :, 3]
    stored = group["depth_full"][0] * group["depth_full"].attrs["scale"]
    np.testing.assert_allclose(stored, np.where(truth > 0, truth, 0), atol=1 / 256)
    assert group["rgb"].shape == (3, 32, 64, 3)


def test_grid_orientation(make3d_root):
    """55 rows along the image height, 305 columns along its width: the ground (bottom rows) is nearest."""
    grid = make3d.read_grid(sorted((make3d_root / "Gridlaserdata").glob("*.mat"))[0])
    assert grid.shape == (55, 305)
    bottom, middle = grid[-3:, 140:165], grid[25:30, 140:165]  # looking down at the road vs along it
    assert (bottom > 0).all() and (middle > 0).any()
    assert np.median(bottom) < 0.5 * np.median(middle[middle > 0])


@pytest.mark.slow
@pytest.mark.parametrize("damage,what", [("garbage", "not a readable MATLAB"), ("empty", "not a readable MATLAB"),
                                         ("wrong_grid", "55x305x4"), ("missing", "missing")])
def test_bad_depth_mat(make3d_root, tmp_path, damage, what):
    root = tmp_path / "make3d"
    shutil.copytree(make3d_root, root)
    mat = sorted((root / "Gridlaserdata").glob("*.mat"))[1]
    if damage == "garbage":
        mat.write_bytes(b"MATLAB 5.0 MAT-file" + bytes(range(256)) * 4)
    elif damage == "empty":
        mat.write_bytes(b"")
    elif damage == "wrong_grid":
        scipy.io.savemat(str(mat), {"Position3DGrid": np.zeros((55, 305, 3))})
    else:
        mat.unlink()
    ingest_fails(["ingest", "make3d", root, "--out", tmp_path / "out", "--scheduler", "threads", "--quiet"], str(mat), what,
           tmp_path / "out")
