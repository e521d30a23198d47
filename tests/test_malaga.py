"""Málaga ingest: the CLI end to end, intrinsics from the params file, times from names, splits, bad input."""
from __future__ import annotations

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

from simvodis_data.adapters import malaga
from simvodis_data.adapters.base import InputError
from simvodis_data.pipeline.cli.main import app
from simvodis_data.pipeline.ingest.normalize import make_plan, transform_K
from simvodis_data.pipeline.fixtures import malaga as gen

SIZE, FRAMES = (256, 192), 8  # a quarter of the 1024x768 rectified images
EXTRACT = "malaga-urban-dataset-extract-02"  # SimVODIS lists its frame 1 as val, 2-11 as train, 0 nowhere
OTHER = "malaga-urban-dataset-extract-08"  # in neither SimVODIS list


def run_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "simvodis_data.pipeline.cli", *map(str, args)], capture_output=True, text=True)


def invoke(*args):
    """The CLI in this process (no interpreter start): for the many short failing runs."""
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return gen.write_malaga(tmp_path_factory.mktemp("malaga"), extracts=("02", "08"), frames=FRAMES, size=SIZE)


@pytest.fixture(scope="module")
def store(root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("data")
    res = run_cli("ingest", "malaga", root, "--out", out, "--size", "256x96", "--split", "val", "--quiet")
    assert res.returncode == 0, res.stderr
    assert "2 sequences, 16 frames" in res.stdout
    return out / "malaga"


@pytest.mark.slow
def test_cli_ingest_left_camera(store, root):
    g = zarr.open_group(str(store / "store.zarr"), mode="r")[EXTRACT]
    assert g["rgb"].shape == (FRAMES, 96, 256, 3) and "pose" not in g and "depth" not in g
    K = gen.intrinsics(SIZE)
    np.testing.assert_allclose(g.attrs["native_K"], K, atol=1e-5)
    np.testing.assert_allclose(g.attrs["K"], transform_K(K, make_plan(SIZE, (256, 96), "crop")), atol=1e-5)
    assert g.attrs["environment"] == "outdoor" and g.attrs["fps"] == 20.0 and g.attrs["distortion"] is None
    frames = pq.read_table(store / "frames.parquet").to_pandas()
    mine = frames[frames.sequence == EXTRACT]
    assert all(p.endswith("_left.jpg") for p in mine.source_rgb)  # never the right camera
    names = sorted(p.name for p in (root / EXTRACT / f"{EXTRACT}_rectified_256x192_Images").glob("*_left.jpg"))
    np.testing.assert_allclose(mine.timestamp, [float(n.split("_")[2]) for n in names])
    np.testing.assert_allclose(g["timestamp"][:], mine.timestamp)
    info = json.loads((store / "ingest.json").read_text())
    assert info["counts"]["sequences"] == 2


@pytest.mark.slow
def test_splits_from_simvodis_lists(store):
    frames = pq.read_table(store / "frames.parquet").to_pandas()
    split = frames[frames.sequence == EXTRACT].set_index("frame").split
    assert split[1] == "val" and (split.loc[2:] == "train").all()
    assert split[0] == "val"  # named by no list: the user's --split
    assert set(frames[frames.sequence == OTHER].split) == {"val"}
    trips = pq.read_table(store / "triplets.parquet").to_pandas()
    assert len(trips) > 0 and np.all(np.abs(trips.dt_prev - 0.1) < 0.01)  # two frames at 20 Hz
    assert set(trips[trips.sequence == EXTRACT].split) == {"train"}  # none straddles frame 1


def test_params_file_as_published(tmp_path):
    """The published 1024x768 values, in the MRPT INI layout (comments, `//` after values)."""
    path = tmp_path / "camera_params_rectified_a=0_1024x768.txt"
    path.write_text(gen.params_text(gen.intrinsics((1024, 768)), (1024, 768)))
    np.testing.assert_allclose(malaga.read_params(path, (1024, 768)),
                               [[795.11588, 0, 517.12973], [0, 795.11588, 395.59665], [0, 0, 1]])
    path.write_text("[CAMERA_LEFT]\nresolution=[800 600]\ncx=404.0076\ncy=309.05989\nfx=621.18428 // px\nfy=621.18428\n")
    np.testing.assert_allclose(malaga.read_params(path, (800, 600)),
                               [[621.18428, 0, 404.0076], [0, 621.18428, 309.05989], [0, 0, 1]])
    with pytest.raises(InputError, match="resolution"):
        malaga.read_params(path, (1024, 768))


def test_split_lists_index_by_time_order():
    lists = malaga.simvodis_splits()
    assert sum(len(v) for v in lists.values()) == 16178 + 1886
    assert lists["malaga-urban-dataset-extract-06"][402] == "train" and lists["malaga-urban-dataset-extract-06"][4273] == "val"


# --- bad input ---------------------------------------------------------------------------------------------


@pytest.fixture
def broken(root, tmp_path) -> Path:
    dst = tmp_path / "raw"
    shutil.copytree(root, dst)
    return dst


def _images(root: Path) -> Path:
    return root / EXTRACT / f"{EXTRACT}_rectified_256x192_Images"


def _missing_params(root: Path) -> tuple[str, str]:
    (root / EXTRACT / "camera_params_rectified_a=0_256x192.txt").unlink()
    return "camera_params_rectified_a=0_256x192.txt", "missing"


def _no_fx(root: Path) -> tuple[str, str]:
    path = root / EXTRACT / "camera_params_rectified_a=0_256x192.txt"
    path.write_text(path.read_text().replace("fx=", "f_x=", 1))
    return "camera_params_rectified_a=0_256x192.txt", "no fx="


def _truncated_jpeg(root: Path) -> tuple[str, str]:
    jpg = sorted(_images(root).glob("*_left.jpg"))[3]
    jpg.write_bytes(jpg.read_bytes()[:1500])
    return jpg.name, "decode"


def _wrong_size(root: Path) -> tuple[str, str]:
    import cv2

    jpg = sorted(_images(root).glob("*_left.jpg"))[5]
    cv2.imwrite(str(jpg), np.zeros((100, 128, 3), np.uint8))
    return jpg.name, "128x100"


@pytest.mark.slow
@pytest.mark.parametrize("damage", [_missing_params, _no_fx, _truncated_jpeg, _wrong_size])
def test_bad_input_one_line_error(broken, tmp_path, damage):
    where, what = damage(broken)
    res = invoke("ingest", "malaga", broken, "--out", tmp_path / "out", "--size", "128x48", "--scheduler", "threads",
                  "--quiet")
    assert res.exit_code == 2
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and where in err[0] and what in err[0], res.stderr
    assert not (tmp_path / "out" / "malaga" / "ingest.json").exists()
