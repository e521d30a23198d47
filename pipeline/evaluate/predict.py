"""A trained SimVODIS on stored frames: disparities of single frames and the two poses of each triplet.

Frames are fed as the trainer saw them: the store's uint8 RGB at the size of the run's training mix (resized the
way `mix --size` resizes, when the store's size differs), normalized inside the network. Batched, CPU or CUDA.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from ...model.checkpoint import Trained, find_checkpoint, load_trained
from ...model.device import pick_device
from ...core.errors import UsageError
from ...core.resize import resize_rgb
from ...core.run_folder import run_file, run_of


class Predictor:
    def __init__(self, trained: Trained, device: torch.device, batch_size: int = 8,
                 size: tuple[int, int] | None = None):
        if batch_size < 1:
            raise UsageError("--batch-size must be at least 1")
        self.trained, self.model, self.device = trained, trained.model, device
        self.batch_size, self.size = batch_size, size

    @classmethod
    def load(cls, run: str | Path | None = None, checkpoint: str | Path | None = None, device: str = "auto",
             batch_size: int = 8) -> "Predictor":
        """The network of a run folder (its last checkpoint) or of a checkpoint file."""
        try:
            where = pick_device(device)
        except RuntimeError:
            raise UsageError(f"--device {device!r} is not a device (auto, cpu, cuda or cuda:N)") from None
        if where.type == "cuda" and not torch.cuda.is_available():
            raise UsageError(f"--device {device}: no CUDA device on this machine")
        trained = load_trained(find_checkpoint(run, checkpoint), where)
        return cls(trained, where, batch_size, training_size(trained.path) or trained.size)  # size: imports

    def describe(self) -> dict:
        c = self.trained.config
        return {"checkpoint": str(self.trained.path), "step": self.trained.step, "epoch": self.trained.epoch,
                "backbone": c.backbone, "pose_level": c.pose_level, "device": str(self.device),
                "input_size": list(self.size) if self.size else "the store's"}

    def _tensor(self, frames: list[np.ndarray]) -> torch.Tensor:
        if self.size is not None:
            frames = [resize_rgb(f, self.size) for f in frames]
        return torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).contiguous().to(self.device)

    @torch.inference_mode()
    def disparities(self, frames: list[np.ndarray]) -> list[np.ndarray]:
        """Disparity 1/depth (h, w) float32 of each frame (uint8 RGB (H, W, 3)), in batches."""
        out = []
        for start in range(0, len(frames), self.batch_size):
            x = self._tensor(frames[start:start + self.batch_size])
            feats, _ = self.model.encode_frames(x)
            depth = self.model.depth_of_frames(feats, tuple(x.shape[-2:]))["depth"][:, 0]
            out.extend((1.0 / depth).float().cpu().numpy())
        return out

    @torch.inference_mode()
    def triplet_poses(self, read: Callable[[int], np.ndarray], count: int,
                      progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """T_prev_centre and T_next_centre (each (count - 2, 4, 4)) of the triplets (k-1, k, k+1) centred at
        frames 1 .. count-2 of a sequence whose frame k is read(k). Each frame is encoded once."""
        if count < 3:
            raise UsageError(f"{count} frames: pose evaluation needs at least 3 consecutive frames")
        level = "0" if self.model.cfg.pose_level == "p2" else "1"
        feats: dict[int, torch.Tensor] = {}
        prev, nxt = [], []
        bar = tqdm(total=count - 2, desc="poses", disable=not progress, dynamic_ncols=True)
        for start in range(1, count - 1, self.batch_size):
            centres = list(range(start, min(start + self.batch_size, count - 1)))
            need = [k for k in range(centres[0] - 1, centres[-1] + 2) if k not in feats]
            encoded, _ = self.model.encode_frames(self._tensor([read(k) for k in need]))
            feats.update(zip(need, encoded[level]))
            stacked = torch.stack([torch.stack([feats[c - 1], feats[c], feats[c + 1]]) for c in centres])
            T = self.model.predict_pose({level: stacked})["T"].double().cpu().numpy()
            prev.append(T[:, 0])
            nxt.append(T[:, 1])
            for k in [k for k in feats if k < centres[-1]]:  # keep the two frames the next chunk starts with
                del feats[k]
            bar.update(len(centres))
        bar.close()
        return np.concatenate(prev), np.concatenate(nxt)


def training_size(checkpoint: Path) -> tuple[int, int] | None:
    """The (W, H) of the mix a run trained on, from its run.json and mix.json; None when unknown."""
    run = run_file(run_of(checkpoint))
    try:
        mix = Path(json.loads(run.read_text())["mix"])
        return tuple(json.loads((mix / "mix.json").read_text())["size"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


