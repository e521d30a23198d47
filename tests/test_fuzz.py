"""Every text format the adapters and recipes read, fuzzed (issue 16): random and mutated inputs either parse
or raise the project's InputError naming the file (and a line inside it), never anything else, each example
within a second. The number of examples per parser is bounded for CI (FUZZ_EXAMPLES, default 60 per strategy);
`FUZZ_EXAMPLES=2000 python -m pytest tests/test_fuzz.py` digs deeper.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from simvodis_data.adapters import kitti, kitti_odometry, malaga, nyu, recording, scannet, sevenscenes, texts, tum
from simvodis_data.core.errors import InputError
from simvodis_data.pipeline.mix.recipes import RECIPES, load_recipe

pytestmark = pytest.mark.slow  # fuzzing (the two-minute tier is `-m "not slow"`)

REAL = Path(__file__).resolve().parent / "data" / "real"
EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "60"))
FUZZ = settings(max_examples=EXAMPLES, deadline=1000, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _head(path: Path, lines: int) -> str:
    return "\n".join(path.read_text().splitlines()[:lines]) + "\n"


def _cv_calib(suffix: str) -> str:
    path = Path(os.environ.get("TMPDIR", "/tmp")) / f"simvodis_fuzz_sample{os.getpid()}{suffix}"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1280)
    fs.write("image_height", 720)
    fs.write("camera_matrix", np.array([[912.3, 0, 640.2], [0, 911.8, 360.5], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([0.1, -0.2, 0.001, 0.002, 0.05]).reshape(5, 1))
    fs.release()
    text = path.read_text()
    path.unlink()
    return text


SEVEN = REAL / "7scenes" / "stairs"
# name -> (file name to write, valid sample text, parser of that path)
PARSERS: dict[str, tuple[str, str, Callable[[Path], object]]] = {
    "tum list": ("rgb.txt", "# color images\n# file: 'x.bag'\n# timestamp filename\n"
                 "1305031102.175304 rgb/1305031102.175304.png\n1305031102.211214 rgb/1305031102.211214.png\n",
                 tum.read_list),
    "tum groundtruth": ("groundtruth.txt", _head(REAL / "tum" / "freiburg1_xyz-groundtruth.txt", 12),
                        lambda p: tum.interpolate_poses(*tum.read_groundtruth(p), np.array([1305031098.68]))),
    "kitti calib": ("calib_cam_to_cam.txt", (REAL / "kitti_raw" / "2011_09_26" / "calib_cam_to_cam.txt").read_text(),
                    lambda p: kitti.camera_of(p.parent, 2)),
    "kitti velo calib": ("calib_velo_to_cam.txt",
                         (REAL / "kitti_raw" / "2011_09_26" / "calib_velo_to_cam.txt").read_text(), kitti.read_calib),
    "kitti timestamps": ("timestamps.txt", _head(REAL / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_0001_sync" /
                                                  "image_02" / "timestamps.txt", 6), kitti.read_timestamps),
    "odometry poses": ("00.txt", _head(REAL / "kitti_odometry" / "00.txt", 6), kitti_odometry.read_poses),
    "odometry times": ("times.txt", _head(REAL / "kitti_odometry" / "00_times.txt", 6), kitti_odometry.read_times),
    "odometry calib": ("calib.txt", "".join(f"P{c}: 7.188560e+02 0 6.071928e+02 {-386.1448 * (c % 2)} 0 7.188560e+02 "
                                            "1.852157e+02 0 0 0 1 0\n" for c in range(4)),
                       lambda p: kitti_odometry.camera_offset(kitti_odometry.projection(p, 2))),
    "malaga ini": ("camera_params_rectified_a=0_800x600.txt",
                   "// MRPT camera\n[CAMERA_PARAMS_LEFT]\nresolution=[800 600]\ncx=404.0076 // px\ncy=309.05989\n"
                   "fx=621.18428\nfy=621.18428\n", lambda p: malaga.read_params(p, (800, 600))),
    "opencv yaml": ("calib.yaml", _cv_calib(".yaml"), recording.read_calibration),
    "opencv xml": ("calib.xml", _cv_calib(".xml"), recording.read_calibration),
    "calib json": ("calib.json", json.dumps({"K": [[912.3, 0, 640.2], [0, 911.8, 360.5], [0, 0, 1]],
                                             "dist": [0.1, -0.2, 0.001, 0.002, 0.05], "width": 1280, "height": 720}),
                   recording.read_calibration),
    "7scenes pose": ("frame-000000.pose.txt", (SEVEN / "seq-01" / "frame-000000.pose.txt").read_text(),
                     sevenscenes.read_pose),
    "7scenes split": ("TrainSplit.txt", (SEVEN / "TrainSplit.txt").read_text(), sevenscenes.read_split_sequences),
    "scannet matrix": ("intrinsic_color.txt", "1169.62 0 646.3 0\n0 1167.11 489.93 0\n0 0 1 0\n0 0 0 1\n",
                       scannet.read_matrix),
    "split list": ("test_files.txt", "2011_09_26/2011_09_26_drive_0002_sync 0000000069 l\n"
                   "2011_09_26/2011_09_26_drive_0002_sync 0000000054 r\n", texts.read_split_list),
    "nyu indices": ("test_indices.txt", "1\n2\n9\n14\n", nyu.read_index_list),
    "recipe toml": ("r.toml", (RECIPES / "o.toml").read_text() + '\n[[source]]\ndataset = "tum"\n'
                    'sequences = ["rgbd_*"]\nproportion = 0.2\n', load_recipe),
}

# What mutations splice in: the characters and tokens that parsers of numbers, names and sections trip over.
TOKENS = ["0", "-1", "1e999", "-1e-999", "nan", "inf", "-inf", "1_0", "0x1f", "١٢", "..", "../", "/", "\\", "#", ":",
          "=", "[", "]", "{", "}", "[[source]]", "//", "%", '"', "'", ",", " ", "\t", "\n", "\r\n", "\r", "\x00", "\x0c",
          "\u2028", "\ufeff", "é", "9" * 400, "0.0000", "2011-13-45 25:61:61.1", "P2:", "sequence", "!!opencv-matrix",
          "<", ">", "&", "rows: 100000000", "dataset", "repeat = ", "l", "r", "x"]
RANDOM_TEXT = st.lists(st.sampled_from(list("0123456789.-+eE :\t\n#[]=lr_/a,") + TOKENS), max_size=120).map("".join)


@st.composite
def mutated(draw, sample: str) -> str:
    """The sample with a few random edits: delete, insert a token, replace, duplicate or swap lines, truncate."""
    text = sample
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["delete", "insert", "replace", "duplicate", "swap", "truncate"]))
        i = draw(st.integers(0, max(len(text) - 1, 0)))
        if op == "delete":
            text = text[:i] + text[i + draw(st.integers(1, 12)):]
        elif op == "insert":
            text = text[:i] + draw(st.sampled_from(TOKENS)) + text[i:]
        elif op == "replace":
            text = text[:i] + draw(st.sampled_from(TOKENS)) + text[i + 1:]
        elif op == "truncate":
            text = text[:i]
        else:
            lines = text.split("\n")
            a, b = draw(st.integers(0, len(lines) - 1)), draw(st.integers(0, len(lines) - 1))
            if op == "duplicate":
                lines.insert(a, lines[b])
            else:
                lines[a], lines[b] = lines[b], lines[a]
            text = "\n".join(lines)
    return text


def check(parse: Callable[[Path], object], path: Path, data: bytes, tried: list) -> None:
    tried.append(len(data))
    path.write_bytes(data)
    try:
        parse(path)
    except InputError as exc:
        assert exc.path == str(path) or exc.path.startswith(str(path.parent)), exc
        lines = data.count(b"\n") + 1
        assert exc.line is None or 1 <= exc.line <= lines, f"{exc} (the file has {lines} lines)"
        assert "\n" not in str(exc).strip(), repr(str(exc))


def report(name: str, kind: str, tried: list) -> None:
    """Every example hypothesis was asked for ran (seen with `pytest -s`: the counts RESULTS.md gives)."""
    assert len(tried) >= EXAMPLES, f"{name}: only {len(tried)} of {EXAMPLES} examples ran"
    print(f"\nfuzz {name} ({kind}): {len(tried)} examples, up to {max(tried)} bytes")


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


@pytest.mark.parametrize("name", sorted(PARSERS))
def test_the_valid_sample_parses(name, folder):
    file_name, sample, parse = PARSERS[name]
    path = folder / name.replace(" ", "_") / file_name
    path.parent.mkdir(exist_ok=True)
    path.write_text(sample)
    parse(path)  # the seed of the mutations is a real file of the format: it must parse cleanly


RANDOM = st.one_of(RANDOM_TEXT.map(lambda t: t.encode("utf-8", errors="surrogatepass")), st.binary(max_size=300))


@pytest.mark.parametrize("kind", ["mutated", "random"])
@pytest.mark.parametrize("name", sorted(PARSERS))
def test_fuzzed_input_raises_only_input_errors(name, kind, folder):
    file_name, sample, parse = PARSERS[name]
    path = folder / f"{kind}_{name.replace(' ', '_')}" / file_name
    path.parent.mkdir(exist_ok=True)
    inputs = mutated(sample).map(lambda t: t.encode("utf-8", errors="surrogatepass")) if kind == "mutated" else RANDOM
    tried = []

    @FUZZ
    @given(data=inputs)
    def run(data):
        check(parse, path, data, tried)

    run()
    report(name, kind, tried)
