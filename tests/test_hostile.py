"""Hostile files (issue 16): small files whose headers ask for gigabytes are refused with one line naming the
file, exit code 2, quickly and in bounded memory. Each case runs the real CLI in a fresh process whose address
space is capped at 4 GiB (so a regression fails instead of swapping the machine) and reads that process's own
peak RSS."""
from __future__ import annotations

import zlib

import cv2
import pytest

from simvodis_data.pipeline.fixtures.hostile import craft_all, measure_ingest, write_png_bomb, zlib_zeros

MAX_RSS = 1 << 30
MAX_SECONDS = 20  # the interpreter's start included; refusals take ~1-2 s here, the files themselves minutes


@pytest.fixture(scope="session")
def hostile(tmp_path_factory):
    return craft_all(tmp_path_factory.mktemp("hostile"))


CASES = ["png-8gib", "png-256mb", "jpeg-claims", "text-1gib", "nyu-labeled-size", "nyu-labeled-chunks",
         "sens-sizes", "sens-empty", "make3d-mat"]


@pytest.mark.slow
@pytest.mark.parametrize("name", CASES)
def test_hostile_file_is_refused_fast_in_bounded_memory(hostile, name, tmp_path):
    case = hostile[name]
    run = measure_ingest(case.args, tmp_path / "out")
    lines = run.stderr.strip().splitlines()
    assert run.peak_rss < MAX_RSS, f"{case.what}: peak RSS {run.peak_rss / 2**20:.0f} MiB; {run.stderr[-300:]}"
    assert run.seconds < MAX_SECONDS, f"{case.what}: {run.seconds:.1f} s"
    assert run.code == 2, run.stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), run.stderr
    assert case.names in lines[0] and case.says in lines[0], lines[0]
    assert not list((tmp_path / "out").rglob("ingest.json"))


def test_every_crafted_case_is_tried(hostile):
    assert sorted(hostile) == sorted(CASES)


def test_the_crafted_files_are_what_they_claim(tmp_path):
    """The generator's zlib streams inflate to exactly what they say, so the files are real bombs."""
    data = zlib.decompress(b"".join(zlib_zeros(b"head", 3 * (1 << 24) + 5)))
    assert data[:4] == b"head" and len(data) == 4 + 3 * (1 << 24) + 5 and data.count(0) == len(data) - 4
    png = write_png_bomb(tmp_path / "g.png", (1000, 600))
    img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    assert img.shape == (600, 1000) and not img.any()
