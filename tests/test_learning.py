"""A short training run learns depth and motion on frames it did not train on, and only with correct geometry.

One generated room is walked twice: the first walk is ingested (`folder` adapter, a user's images with their
intrinsics, principal point at 0.3 W), mixed and streamed with augmentation (flips included) into the trainer
(benchmarks/learn.py's resnet18 recipe at 64x20, 100 steps); the second walk, through the same room, is only
scored: depth after median scaling, and the direction of the predicted translations.
A pose used with the wrong sign or the sources swapped train a network whose motion points backwards: the
parametrised test below runs each and requires the check to fail. A K whose cx the flip mirrors wrongly is not
caught by 100 steps (the pose branch absorbs the offset as a rotation; benchmarks/RESULTS.md, Learning): the exact
check of that is tests/test_stream.py::test_flip_keeps_geometry.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from simvodis_data.model import losses
from simvodis_data.pipeline.stream import augment
from simvodis_data.pipeline.fixtures.render import cluttered_room, handheld_path, render
from simvodis_data.pipeline.fixtures.video import Clip, write_folder

SIZE = (64, 20)  # W, H: native and stored, so the stored frames are the rendered ones
FPS = 10.0
ROOM = 3
K = np.array([[35.0, 0.0, 0.3 * SIZE[0]], [0.0, 35.0, 10.0], [0.0, 0.0, 1.0]])
STEP = 3  # frames between a triplet's centre and its sources at 10 Hz: the indoor 1/3 s
TRAIN = dict(steps=100, lr=1e-4, batch=4, seed=0)


def walk(path_seed: int, frames: int) -> Clip:
    t = np.arange(frames) / FPS
    n = len(t)
    return Clip(cluttered_room(ROOM), K, SIZE, None, FPS, t, handheld_path(t, path_seed),
                np.array(["move"] * n, dtype=object), np.arange(n), "indoor")


def _mix(tmp: Path) -> Path:
    from simvodis_data.pipeline.ingest.run import IngestOptions, ingest
    from simvodis_data.pipeline.mix import mix
    from simvodis_data.pipeline.mix.recipes import load_recipe

    folder = write_folder(tmp / "walk", walk(path_seed=11, frames=90))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    ingest("folder", [folder], tmp / "data", IngestOptions(size=SIZE, split="train", extra={
        "intrinsics": f"{fx},{fy},{cx},{cy}", "environment": "indoor"}), progress=False)
    recipe = tmp / "walk.toml"
    recipe.write_text('name = "walk"\n[[source]]\ndataset = "folder"\n')
    mix(load_recipe(recipe), tmp / "data", tmp / "mix", seed=0, scheduler="threads", progress=False)
    return tmp / "mix"


@pytest.fixture(scope="module")
def learning_mix(tmp_path_factory) -> Path:
    return _mix(tmp_path_factory.mktemp("learning"))


def held_out() -> dict:
    clip = walk(path_seed=29, frames=40)
    rendered = [render(clip.scene, K, SIZE, c2w) for c2w in clip.poses]
    return {"rgb": np.stack([r[0] for r in rendered]), "depth": np.stack([r[1] for r in rendered]), "poses": clip.poses}


@torch.no_grad()
def score(model, truth: dict) -> dict:
    """Median-scaled abs_rel of the held-out depth, and the mean cosine between predicted and true translation of
    the held-out triplets' T_prev_centre and T_next_centre (centre-camera points into the source camera)."""
    model.eval()
    frames = torch.from_numpy(truth["rgb"]).permute(0, 3, 1, 2).contiguous()
    feats, _ = model.encode_frames(frames)
    depth = model.depth_of_frames(feats, frames.shape[-2:])["depth"][:, 0].numpy()
    abs_rel = []
    for pred, gt in zip(depth, truth["depth"]):
        valid = gt > 0
        pred = pred[valid] * np.median(gt[valid]) / np.median(pred[valid])
        abs_rel.append(np.mean(np.abs(pred - gt[valid]) / gt[valid]))
    level = "0" if model.cfg.pose_level == "p2" else "1"
    centres = range(STEP, len(frames) - STEP)
    stacked = torch.stack([feats[level][[c - STEP, c, c + STEP]] for c in centres])
    T = model.predict_pose({level: stacked})["T"].double().numpy()
    P = truth["poses"]
    cosines = []
    for i, c in enumerate(centres):
        for j, src in enumerate((c - STEP, c + STEP)):
            t_true = (np.linalg.inv(P[src]) @ P[c])[:3, 3]
            t_pred = T[i, j, :3, 3]
            cosines.append(t_pred @ t_true / (np.linalg.norm(t_pred) * np.linalg.norm(t_true) + 1e-12))
    model.train()
    return {"abs_rel": float(np.mean(abs_rel)), "cosine": float(np.mean(cosines))}


def train_and_score(mix_dir: Path, run_dir: Path, steps: int = TRAIN["steps"], **recipe) -> tuple[dict, dict]:
    """(held-out scores of the initialised network, of the trained one): the resnet18 recipe of benchmarks/learn.py."""
    from simvodis_data.model.config import TrainConfig
    from simvodis_data.model.train import train
    from simvodis_data.pipeline.stream.loader import TripletStream

    stream = TripletStream(mix_dir, shuffle=True, seed=TRAIN["seed"], augment=True, batch_size=TRAIN["batch"])

    def batches(epoch: int, resume: dict | None):
        stream.set_epoch(epoch)
        return stream.loader(num_workers=0)

    recipe = {"lr": TRAIN["lr"], "finetune_encoder": True, **recipe}
    config = TrainConfig(run_dir=str(run_dir), epochs=1000, batch_size=TRAIN["batch"], max_steps=0, seed=TRAIN["seed"],
                         backbone="resnet18", pretrained=False, pose_level="p2", pose_kernels=(3, 3, 3, 3),
                         progress=False, keep_epoch_checkpoints=False, log_every=1000, **recipe)
    truth = held_out()
    before = score(train(config, batches)["model"], truth)
    config.max_steps = steps
    after = score(train(config, batches)["model"], truth)  # resumes from the step-0 checkpoint
    return before, after


def learned(before: dict, after: dict) -> bool:
    """Depth 8 % better than the initialised network's (100 steps give 13 %), translations within ~45 degrees
    of the true ones on average (0.54 -> 0.82 here; backwards motion gives 0.03 or less)."""
    return after["abs_rel"] <= 0.92 * before["abs_rel"] and after["cosine"] >= 0.7


def pose_sign_flipped(monkeypatch) -> None:
    """The loss warps with the inverse of the predicted T: T_centre_src where T_src_centre is meant."""
    warp = losses.warp
    monkeypatch.setattr(losses, "warp", lambda s, d, T, K, inv_K: warp(s, d, torch.linalg.inv(T), K, inv_K))


def cx_not_mirrored(monkeypatch) -> None:
    """A flip that mirrors the image but keeps K's cx."""
    monkeypatch.setattr(augment, "flip_K", lambda K, width: np.array(K, copy=True))


def sources_swapped(monkeypatch) -> None:
    """The loss takes frame t+k for t-k and t-k for t+k."""
    from simvodis_data.model import train

    compute = losses.compute_losses
    monkeypatch.setattr(train, "compute_losses", lambda images, *a, **k: compute(images.flip(1), *a, **k))


MUTATIONS = {"pose sign flipped": pose_sign_flipped, "cx not mirrored under the flip": cx_not_mirrored,
             "sources swapped": sources_swapped}
CAUGHT = ("pose sign flipped", "sources swapped")  # RESULTS.md has all three runs


@pytest.mark.slow
def test_a_short_run_learns_depth_and_motion_on_frames_it_never_saw(learning_mix, tmp_path):
    before, after = train_and_score(learning_mix, tmp_path / "run")
    assert after["abs_rel"] <= 0.92 * before["abs_rel"], (before, after)  # depth: better than the initial network
    assert after["cosine"] >= 0.7, (before, after)  # motion: the translations point the way the camera went


@pytest.mark.slow
@pytest.mark.parametrize("mutation", CAUGHT)
def test_the_learning_check_fails_when_the_geometry_is_wrong(mutation, learning_mix, tmp_path, monkeypatch):
    MUTATIONS[mutation](monkeypatch)
    before, after = train_and_score(learning_mix, tmp_path / "run")
    assert not learned(before, after), (mutation, before, after)
