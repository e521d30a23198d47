"""A short training run learns depth on a corridor it never saw, and only with correct geometry.

Corridors (`corridor_scene`: walls, floor and ceiling under a high-contrast checker, pillars) walked in TUM RGB-D's
layout: two walks ingested at 128x40 for training, mixed (variant r) and streamed with augmentation (flips
included) into the trainer (issue 33's resnet18 recipe, `RECIPE` steps); a third walk, through a corridor of
another seed, ingested with `--split test` and scored by `eval depth --split tum`, as is the best constant depth
after median scaling (`eval depth --predictions` of ones). The check: the held-out abs_rel at most 0.6x the
constant's, and the predicted translations of the held-out triplets pointing the way the camera went (mean cosine
with the true ones at least 0.2). benchmarks/RESULTS.md, Learning, round 4, has the figures: 0.41x and 0.38 here (0.51x and 0.46 with one torch thread);
0.90x and -0.86 with the pose's sign flipped (its depth fails, and its motion points backwards), 10.6x and -0.26 with
the sources swapped: the parametrised test runs each mutation and requires the check to fail. The recipe at
seeds 1 and 2 gives 0.42x and 4.61x (round 6: seed 2 learns the motion, not the depth), so a failure of this test on
another CPU may be that run's trajectory rather than a broken trainer: rerun with `train --seed 1` to tell.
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
RECIPE = dict(steps=200, lr=1e-4, batch_size=4, seed=0)  # the rest: issue 33's resnet18 network
CHECK = 0.6  # held-out abs_rel / the best constant's
COSINE = 0.2  # mean cosine of the held-out triplets' predicted and true translations
STEP = 7  # frames between a held-out triplet's centre and its sources at 20 Hz: ~ the indoor 1/3 s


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


@torch.no_grad()
def translation_cosine(checkpoint: Path, test: Path) -> float:
    """Mean cosine between the predicted and the true translation (T_prev_centre, T_next_centre: centre-camera
    points into the source camera) of every held-out triplet: a pose with the wrong sign points backwards."""
    from simvodis_data.model.checkpoint import load_trained
    from simvodis_data.pipeline.storage import checked
    from simvodis_data.pipeline.storage.store import open_store

    model = load_trained(checkpoint).model
    (group,) = [g for _, g in open_store(test / "tum").groups()]
    n = group["rgb"].shape[0]
    frames = torch.from_numpy(np.stack([np.asarray(checked.read(group, "rgb", i)) for i in range(n)]))
    poses = np.asarray(group["pose"][:])
    feats, _ = model.encode_frames(frames.permute(0, 3, 1, 2).contiguous())
    level = "0" if model.cfg.pose_level == "p2" else "1"
    centres = range(STEP, n - STEP)
    T = model.predict_pose({level: torch.stack([feats[level][[c - STEP, c, c + STEP]] for c in centres])})["T"]
    cosines = []
    for i, c in enumerate(centres):
        for j, src in enumerate((c - STEP, c + STEP)):
            t_true, t_pred = (np.linalg.inv(poses[src]) @ poses[c])[:3, 3], T[i, j, :3, 3].double().numpy()
            cosines.append(t_pred @ t_true / (np.linalg.norm(t_pred) * np.linalg.norm(t_true) + 1e-12))
    return float(np.mean(cosines))


def train_and_score(corridors: dict, run: Path) -> tuple[float, float]:
    """(held-out abs_rel over the best constant's, translation cosine) of the network the recipe trains."""
    _cli("train", "--mix", corridors["mix"], "--out", run, "--backbone", "resnet18", "--no-pretrained",
         "--finetune-encoder", "--pose-level", "p3", "--pose-kernels", "3,3,3,3", "--batch-size",
         RECIPE["batch_size"], "--lr", RECIPE["lr"], "--max-steps", RECIPE["steps"], "--seed", RECIPE["seed"],
         "--workers", 0, "--device", "cpu", "--quiet")
    _cli("eval", "depth", "--run", run, "--data", corridors["test"], "--split", "tum", "--out", run / "eval",
         "--quiet")
    from simvodis_data.core.run_folder import last_checkpoint

    return _abs_rel(run / "eval") / corridors["constant"], translation_cosine(last_checkpoint(run), corridors["test"])


def learned(ratio: float, cosine: float) -> bool:
    return ratio <= CHECK and cosine >= COSINE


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
def test_a_short_run_learns_depth_and_motion_on_a_corridor_it_never_saw(corridors, tmp_path):
    ratio, cosine = train_and_score(corridors, tmp_path / "run")
    assert ratio <= CHECK, (ratio, cosine)  # depth: far better than the best constant
    assert cosine >= COSINE, (ratio, cosine)  # motion: the translations point the way the camera went


@pytest.mark.slow
@pytest.mark.parametrize("mutation", MUTATIONS)
def test_the_learning_check_fails_when_the_geometry_is_wrong(mutation, corridors, tmp_path, monkeypatch):
    MUTATIONS[mutation](monkeypatch)
    ratio, cosine = train_and_score(corridors, tmp_path / "run")
    assert not learned(ratio, cosine), (mutation, ratio, cosine)
