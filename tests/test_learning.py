"""A short training run learns depth on a corridor it never saw, and only with correct geometry.

Corridors (`corridor_scene`: walls, floor and ceiling under a high-contrast checker, pillars) walked in TUM RGB-D's
layout: two walks ingested at 128x40 for training, mixed (variant r) and streamed with augmentation (flips
included) into the trainer (benchmarks/learn.py's recipe, `RECIPE` steps); a third walk, through a corridor of
another seed, ingested with `--split test` and scored by `eval depth --split tum`, as is the best constant depth
after median scaling (`eval depth --predictions` of ones). The check: the held-out abs_rel at most 0.6x the
constant's; the fixed trainer gives far less (benchmarks/RESULTS.md, Learning), so another CPU's kernels cannot
decide the outcome. A pose used with the wrong sign, or the sources swapped, trains a network that does not
pass it: the parametrised test runs each.
"""
from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import cli
from simvodis_data.model import losses

SIZE = "128x40"
RECIPE = dict(steps=150, lr=3e-4, batch_size=4, seed=0)  # the rest: benchmarks/learn.py's CPU network
CHECK = 0.6  # held-out abs_rel / the best constant's


def _walk(root: Path, seed: int, name: str) -> Path:
    from simvodis_data.pipeline.fixtures.tum import write_tum

    return write_tum(root, frames=60, freiburg=3, name=name, seed=seed, layout="corridor", fps=20.0)


def _cli(*args) -> None:
    res = cli(*args)
    assert res.exit_code == 0, (res.output, res.stderr, res.exception)


@pytest.fixture(scope="module")
def corridors(tmp_path_factory) -> dict:
    """The training mix, the held-out store and the constant's abs_rel."""
    tmp = tmp_path_factory.mktemp("corridors")
    with ProcessPoolExecutor(2) as pool:  # rendering is the slow part of the set-up
        walks = [pool.submit(_walk, tmp / "raw", seed, f"walk{seed}") for seed in (1, 2)]
        held = pool.submit(_walk, tmp / "held", 41, "heldout").result()
        train = [w.result() for w in walks]
    _cli("ingest", "tum", *train, "--out", tmp / "data", "--size", SIZE, "--split", "train", "--scheduler", "threads",
         "--quiet")
    _cli("ingest", "tum", held, "--out", tmp / "test", "--size", SIZE, "--split", "test", "--quiet")
    _cli("mix", "--variant", "r", "--data", tmp / "data", "--out", tmp / "mix", "--scheduler", "threads", "--quiet")
    w, h = (int(v) for v in SIZE.split("x"))
    frames = json.loads((tmp / "test" / "tum" / "ingest.json").read_text())["counts"]["frames"]
    np.save(tmp / "constant.npy", np.ones((frames, h, w), np.float32))
    _cli("eval", "depth", "--split", "tum", "--data", tmp / "test", "--predictions", tmp / "constant.npy", "--out",
         tmp / "constant", "--quiet")
    return {"mix": tmp / "mix", "test": tmp / "test", "constant": _abs_rel(tmp / "constant")}


def _abs_rel(folder: Path) -> float:
    return json.loads((folder / "metrics.json").read_text())["metrics"]["abs_rel"]


def train_and_score(corridors: dict, run: Path) -> float:
    """Held-out abs_rel of the network the recipe trains, over the best constant's."""
    _cli("train", "--mix", corridors["mix"], "--out", run, "--backbone", "resnet18", "--no-pretrained",
         "--finetune-encoder", "--pose-level", "p3", "--pose-kernels", "3,3,3,3", "--batch-size",
         RECIPE["batch_size"], "--lr", RECIPE["lr"], "--max-steps", RECIPE["steps"], "--seed", RECIPE["seed"],
         "--workers", 0, "--device", "cpu", "--quiet")
    _cli("eval", "depth", "--run", run, "--data", corridors["test"], "--split", "tum", "--out", run / "eval",
         "--quiet")
    return _abs_rel(run / "eval") / corridors["constant"]


def pose_sign_flipped(monkeypatch) -> None:
    """The loss warps with the inverse of the predicted T: T_centre_src where T_src_centre is meant."""
    warp = losses.warp
    monkeypatch.setattr(losses, "warp", lambda s, d, T, K, inv_K: warp(s, d, torch.linalg.inv(T), K, inv_K))


def sources_swapped(monkeypatch) -> None:
    """The loss takes frame t+k for t-k and t-k for t+k."""
    from simvodis_data.model import train

    compute = losses.compute_losses
    monkeypatch.setattr(train, "compute_losses", lambda images, *a, **k: compute(images.flip(1), *a, **k))


MUTATIONS = {"pose sign flipped": pose_sign_flipped, "sources swapped": sources_swapped}


@pytest.mark.slow
def test_a_short_run_learns_depth_on_a_corridor_it_never_saw(corridors, tmp_path):
    ratio = train_and_score(corridors, tmp_path / "run")
    assert ratio <= CHECK, ratio


@pytest.mark.slow
@pytest.mark.parametrize("mutation", MUTATIONS)
def test_the_learning_check_fails_when_the_geometry_is_wrong(mutation, corridors, tmp_path, monkeypatch):
    MUTATIONS[mutation](monkeypatch)
    ratio = train_and_score(corridors, tmp_path / "run")
    assert ratio > CHECK, (mutation, ratio)
