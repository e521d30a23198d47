"""`inspect --html`: the QA page of a store and of a mix is one self-contained file that says what the issue asks
for, and headless Chromium (Debian's package; .ci/run installs it) loads every image of it and shows more than a
blank page."""
from __future__ import annotations

import re
import shutil
import subprocess

import cv2
import fsspec
import numpy as np
import pytest

from conftest import cli
from simvodis_data.pipeline.mix import mix
from simvodis_data.pipeline.cli.qa_page import warp_error, write_page
from simvodis_data.pipeline.mix.recipes import variant

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# Appended to a copy of the page (the page itself has no script): once everything has loaded, the body says how
# many of its images decoded.
PROBE = ("<script>window.addEventListener('load', () => { const all = [...document.images];"
         "document.body.setAttribute('data-loaded', all.filter(i => i.complete && i.naturalWidth > 0).length"
         " + '/' + all.length); });</script>")


@pytest.fixture(scope="module")
def mix_dir(tum_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("mixes") / "r"
    mix(variant("r"), tum_store.parent, out, seed=0, scheduler="threads", progress=False)
    return out


def _self_contained(text: str) -> None:
    refs = re.findall(r'(?:src|href)="([^"]*)"', text)
    assert refs and all(r.startswith("data:image/png;base64,") for r in refs), [r[:40] for r in refs]
    assert "http://" not in text and "https://" not in text


def test_store_page_holds_the_card_and_every_sequence_check(tum_store, tmp_path):
    res = cli("inspect", tum_store, "--html", "--page", tmp_path / "qa.html", "--quiet")
    assert res.exit_code == 0, res.output
    text = (tmp_path / "qa.html").read_text()
    _self_contained(text)
    for part in ("Dataset card", "licence", "citation", "listing fingerprint", "test scene (the guard&#x27;s fact)",
                 "Splits", "K (fx fy cx cy)", "triplet step", "frame rate", "Frames and depth", "valid fraction",
                 "Timestamps", "Pose jumps", "Triplet motion", "Geometric self-check", "Frames skipped"):
        assert part in text, part
    assert "CC BY 4.0" in text  # the TUM adapter's licence
    assert "are not" not in text  # the generated scene's depth and poses agree with its frames


def test_mix_page_holds_shares_guard_shards_and_streamed_samples(mix_dir, tmp_path):
    page = write_page(mix_dir, str(tmp_path / "mix.html"), progress=False)
    text = open(page).read()
    _self_contained(text)
    for part in ("Share of each source", "planned", "realised", "Leakage guard", "passed", "Shard sizes",
                 "as the stream yields them", "as streamed: augmented", "K fx"):
        assert part in text, part
    assert text.count("<figure>") == 4


@pytest.mark.slow
def test_the_page_goes_to_an_fsspec_url(tum_store):
    url = write_page(tum_store, "memory://qa/tum.html", progress=False)
    with fsspec.open(url, "rb") as f:
        assert b"Dataset card" in f.read()


def test_the_self_check_tells_true_motion_from_none():
    """warp_error with the true pose is far below the error of assuming none, and of the wrong motion."""
    rng = np.random.default_rng(0)
    H, W = 48, 64
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    depth = np.full((H, W), 4.0)
    texture = cv2.GaussianBlur(rng.integers(0, 255, (H, W + 40, 3)).astype(np.uint8), (5, 5), 1.5)
    centre, other = texture[:, 20:20 + W], texture[:, 25:25 + W]  # the other camera sits 5 px = 0.4 m to the right
    T = np.eye(4)
    T[0, 3] = -0.4  # a point at x in the centre camera is at x - 0.4 in the other
    moved, still = warp_error(centre, other, depth, K, T), warp_error(centre, other, depth, K, np.eye(4))
    assert moved < 0.2 * still
    T[0, 3] = 0.4  # the motion the wrong way round
    assert warp_error(centre, other, depth, K, T) > 3 * moved


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (.ci/run installs it)")
def test_chromium_loads_every_image_and_the_page_is_not_blank(tum_store, mix_dir, tmp_path):
    for name, source in (("store", tum_store), ("mix", mix_dir)):
        page = tmp_path / f"{name}.html"
        write_page(source, str(page), progress=False)
        probe = tmp_path / f"{name}-probe.html"
        probe.write_text(page.read_text().replace("</body>", PROBE + "</body>"))
        flags = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--hide-scrollbars", "--virtual-time-budget=10000", "--window-size=1280,2000"]
        dom = subprocess.run([*flags, "--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=180)
        loaded = re.search(r'data-loaded="(\d+)/(\d+)"', dom.stdout)
        assert loaded, dom.stderr[-2000:]
        assert loaded.group(1) == loaded.group(2) and int(loaded.group(2)) >= 4, loaded.group(0)
        shot = tmp_path / f"{name}.png"
        subprocess.run([*flags, f"--screenshot={shot}", page.as_uri()], capture_output=True, timeout=180)
        img = cv2.imread(str(shot))
        assert img is not None and img.shape[:2] == (2000, 1280)
        inked = (img < 200).any(axis=2).mean()  # text, tables, thumbnails: not an empty white page
        assert inked > 0.05 and img.std() > 20, (inked, img.std())


def test_the_page_never_lands_on_a_file_it_did_not_write(tmp_path):
    """Checked before the page is made, so a store's bare ingest.json is store enough here."""
    store, run = tmp_path / "data" / "tum", tmp_path / "run"
    (store / "store.zarr").mkdir(parents=True)
    (store / "ingest.json").write_text("{}")
    (run / "checkpoints").mkdir(parents=True)
    (run / "run.json").write_text("{}")
    (tmp_path / "notes.html").write_text("mine")
    cases = {store / "ingest.json": "not a QA page", store / "store.zarr" / "x.html": "lies among the files",
             run / "checkpoints" / "x.html": "lies among the files", run / "metrics.jsonl": "lies among the files",
             tmp_path / "notes.html": "not a QA page", tmp_path: "is a folder", "/proc/self/x.html": "",
             "http://127.0.0.1:9/qa.html": "", "nosuch://b/qa.html": "unknown storage protocol"}
    for page, why in cases.items():
        res = cli("inspect", store, "--html", "--page", page, "--quiet")
        assert res.exit_code == 2 and res.exception is None or isinstance(res.exception, SystemExit), res.output
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and why in lines[0], (page, res.output)
    assert (store / "ingest.json").read_text() == "{}" and (tmp_path / "notes.html").read_text() == "mine"
    assert not (store / "store.zarr" / "x.html").exists() and not (run / "metrics.jsonl").exists()


def test_inspect_of_a_store_whose_ingest_json_is_not_json_is_one_line(tmp_path):
    (tmp_path / "tum").mkdir()
    (tmp_path / "tum" / "ingest.json").write_text("<!DOCTYPE html>")
    res = cli("inspect", tmp_path / "tum")
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and "ingest.json: not valid JSON" in lines[0], res.output
