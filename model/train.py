"""Self-supervised trainer for SimVODIS.

Entry point for the CLI::

    train(config: TrainConfig,
          train_batches_factory: Callable[[int, dict | None], Iterable[dict]],
          val_batches_factory: Callable[[], Iterable[dict]] | None = None,
          stream_state: Callable[[int], dict] | None = None) -> dict

* ``train_batches_factory(epoch, resume_state)`` returns the batches of one epoch for this
  process (a DataLoader over TripletStream, or any iterable of batch dicts with ``frames`` uint8
  (B, 3, 3, H, W), ``K``/``inv_K`` float (B, 3, 3), ``index`` int64 (B,)). ``resume_state`` is
  None except for the first epoch after a resume, when it is the dict ``stream_state`` returned
  at checkpoint time: hand it to ``TripletStream.load_state_dict`` after ``set_epoch(epoch)``.
* ``stream_state(consumed)`` is called when checkpointing with the number of samples this process
  consumed in the current epoch (e.g. ``lambda n: stream.state_dict(consumed=n)``). Without it
  the trainer resumes mid-epoch by skipping the batches already used, which is exact for any
  deterministic iterable.
* ``val_batches_factory()`` returns validation batches (same format); optional.

Checkpoints hold model (without the frozen Mask R-CNN unless finetune_encoder), optimizer,
scheduler, stream state, step/epoch/position in epoch, config and the loss RNG state.
Returns {"step", "epoch", "loss", "checkpoint", "run_dir", "model"} (model: the trained
SimVODIS, unwrapped from DDP). Writes to ``config.run_dir``:
checkpoints/last.pt (+ epoch_XXX.pt), metrics.jsonl (one object per logged step), val.jsonl,
epoch_XXX.png (loss curves + validation depth maps), TensorBoard events if installed.
Under torch.distributed (initialised by the caller) the model is wrapped in DDP, every rank
trains on its own batches and only rank 0 writes files.
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import os
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Optional

import cv2
import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from model.losses import LossConfig, compute_losses
from model.network import ModelConfig, SimVODIS

BatchesFactory = Callable[[int, Optional[dict]], Iterable[dict]]


@dataclass
class TrainConfig:
    run_dir: str
    epochs: int = 25
    batch_size: int = 4                 # per process; the caller's loader must use it
    lr: float = 2e-5
    lr_step: int = 15                   # StepLR step size (epochs)
    lr_gamma: float = 0.1
    max_steps: Optional[int] = None     # stop (and checkpoint) after this many optimiser steps
    seed: int = 0
    device: str = "auto"                # auto (cuda if available) | cpu | cuda | cuda:N
    amp: bool = True                    # bf16 autocast, CUDA only
    log_every: int = 10
    resume: bool = True                 # continue from run_dir/checkpoints/last.pt if present
    keep_epoch_checkpoints: bool = True
    val_batches: int = 8                # validation batches per epoch (at most)
    val_images: int = 4                 # depth maps in each epoch's PNG
    progress: bool = True
    # network
    backbone: str = "resnet50"
    pretrained: bool = True
    maskrcnn_weights: str = "coco"
    finetune_encoder: bool = False
    pose_kernels: tuple[int, int, int, int] = (7, 5, 5, 3)
    pose_level: str = "p2"
    scales: int = 1
    min_depth: float = 0.1
    max_depth: float = 100.0
    # loss switches (ablations)
    no_automask: bool = False
    no_min_reprojection: bool = False
    no_ssim: bool = False
    smoothness_weight: float = 1e-3

    def model_config(self) -> ModelConfig:
        return ModelConfig(backbone=self.backbone, pretrained=self.pretrained,
                           maskrcnn_weights=self.maskrcnn_weights,
                           finetune_encoder=self.finetune_encoder,
                           pose_kernels=tuple(self.pose_kernels), pose_level=self.pose_level,
                           scales=self.scales, min_depth=self.min_depth, max_depth=self.max_depth)

    def loss_config(self) -> LossConfig:
        return LossConfig(scales=self.scales, automask=not self.no_automask,
                          min_reprojection=not self.no_min_reprojection, ssim=not self.no_ssim,
                          smoothness_weight=self.smoothness_weight,
                          min_depth=self.min_depth, max_depth=self.max_depth)


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def loss_for_batch(model: torch.nn.Module, batch: dict, loss_cfg: LossConfig, amp: bool,
                   generator: Optional[torch.Generator] = None
                   ) -> tuple[dict[str, torch.Tensor], dict]:
    """Forward + losses -> (losses, outputs). The loss always runs in float32: warping and SSIM
    are precision-sensitive."""
    device = batch["frames"].device
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp and device.type == "cuda"):
        out = model(batch["frames"], detect=False)
    out = {"disp": [d.float() for d in out["disp"]], "T": out["T"].float()}
    images = batch["frames"].float() / 255.0
    losses = compute_losses(images, out, batch["K"].float(), batch["inv_K"].float(), loss_cfg,
                            generator=generator)
    return losses, out


class _Run:
    """State of one training run; methods are the steps of train()."""

    def __init__(self, cfg: TrainConfig, stream_state: Optional[Callable[[int], dict]]):
        self.cfg = cfg
        self.stream_state = stream_state
        self.distributed = dist.is_available() and dist.is_initialized()
        self.rank = dist.get_rank() if self.distributed else 0
        self.world = dist.get_world_size() if self.distributed else 1
        self.device = pick_device(cfg.device)
        if self.device.type == "cuda" and self.distributed and self.device.index is None:
            local = os.environ.get("LOCAL_RANK", self.rank % torch.cuda.device_count())
            self.device = torch.device("cuda", int(local))  # torchrun's per-node GPU index
        torch.manual_seed(cfg.seed)
        self.core = SimVODIS(cfg.model_config()).to(self.device)
        self.model = self.core
        if self.distributed:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = DistributedDataParallel(self.core, device_ids=ids)
        params = [p for p in self.core.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(params, lr=cfg.lr)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, cfg.lr_step, cfg.lr_gamma)
        # Own generator for the auto-mask tie-break so data loaders drawing from the global RNG
        # cannot change the result of a resumed run.
        self.generator = torch.Generator(self.device).manual_seed(cfg.seed + self.rank)
        self.loss_cfg = cfg.loss_config()
        self.step, self.epoch, self.batches_in_epoch, self.samples_in_epoch = 0, 0, 0, 0
        self.resume_stream: Optional[dict] = None
        self.history: list[dict] = []     # logged train losses, for the PNG curves
        self.val_history: list[dict] = []
        self.last_batch: Optional[dict] = None
        self.ckpt_dir = os.path.join(cfg.run_dir, "checkpoints")
        self.writer = None
        if self.rank == 0:
            os.makedirs(self.ckpt_dir, exist_ok=True)
            self.writer = _tensorboard(cfg.run_dir)

    # -- checkpoints -------------------------------------------------------------------------
    def save(self, name: str = "last.pt") -> str:
        path = os.path.join(self.ckpt_dir, name)
        if self.rank != 0:
            return path
        stream = self.stream_state(self.samples_in_epoch) if self.stream_state else None
        cfg = dataclasses.asdict(self.cfg)
        state = {"model": self.model_state(), "optimizer": self.optimizer.state_dict(),
                 "scheduler": self.scheduler.state_dict(), "step": self.step, "epoch": self.epoch,
                 "batches_in_epoch": self.batches_in_epoch,
                 "samples_in_epoch": self.samples_in_epoch, "stream": stream, "config": cfg,
                 "generator": self.generator.get_state(), "history": self.history,
                 "val_history": self.val_history}
        tmp = path + ".tmp"
        torch.save(state, tmp)
        os.replace(tmp, path)  # never leave a half-written last.pt behind
        return path

    def model_state(self) -> dict:
        # A frozen Mask R-CNN is rebuilt from its weights source (or the seed, for random
        # weights); leaving it out keeps checkpoints to the trained branches.
        state = self.core.state_dict()
        if self.cfg.finetune_encoder:
            return state
        return {k: v for k, v in state.items() if not k.startswith("maskrcnn.")}

    def load(self, path: str) -> None:
        state = torch.load(path, map_location=self.device, weights_only=False)
        missing, unexpected = self.core.load_state_dict(state["model"], strict=False)
        if unexpected or any(not k.startswith("maskrcnn.") for k in missing):
            raise RuntimeError(f"checkpoint {path} does not fit this model: missing {missing}, "
                               f"unexpected {unexpected}")
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.generator.set_state(state["generator"].cpu())
        self.step, self.epoch = state["step"], state["epoch"]
        self.batches_in_epoch = state["batches_in_epoch"]
        self.samples_in_epoch = state["samples_in_epoch"]
        self.resume_stream = state["stream"]
        self.history, self.val_history = state["history"], state["val_history"]

    # -- one epoch ---------------------------------------------------------------------------
    def epoch_batches(self, factory: BatchesFactory) -> Iterable[dict]:
        resume = self.resume_stream if self.batches_in_epoch else None
        batches = factory(self.epoch, resume)
        if self.batches_in_epoch and self.stream_state is None:
            # No stream state to restore: replay the epoch's order and skip what was used.
            return itertools.islice(batches, self.batches_in_epoch, None)
        return batches

    def train_step(self, batch: dict) -> dict[str, float]:
        losses, _ = loss_for_batch(self.model, batch, self.loss_cfg, self.cfg.amp, self.generator)
        self.optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        self.optimizer.step()
        return {k: v.detach() for k, v in losses.items()}

    def run_epoch(self, factory: BatchesFactory) -> bool:
        """Train until the epoch's batches run out (True) or max_steps is reached (False)."""
        batches = self.epoch_batches(factory)
        total = _len_or_none(batches)
        bar = tqdm(total=total, initial=0, desc=f"epoch {self.epoch}",
                   disable=not self.cfg.progress or self.rank != 0, dynamic_ncols=True)
        window = {"wait": 0.0, "time": 0.0, "examples": 0}
        tick = time.perf_counter()
        for batch in batches:
            got = time.perf_counter()
            batch = to_device(batch, self.device)
            losses = self.train_step(batch)
            self.step += 1
            self.batches_in_epoch += 1
            n = int(batch["frames"].shape[0])
            self.samples_in_epoch += n
            self.last_batch = batch
            done = time.perf_counter()
            window["wait"] += got - tick
            window["time"] += done - tick
            window["examples"] += n * self.world
            tick = done
            bar.update(1)
            if self.step % self.cfg.log_every == 0:
                self.log(losses, window, bar)
                window = {"wait": 0.0, "time": 0.0, "examples": 0}
            if self.reached_max_steps():
                # Stop before fetching another batch; if the epoch happens to be exhausted
                # too, the resumed run finds no batches left and closes the epoch.
                bar.close()
                return False
        bar.close()
        return True

    def reached_max_steps(self) -> bool:
        return self.cfg.max_steps is not None and self.step >= self.cfg.max_steps

    def log(self, losses: dict, window: dict, bar) -> None:
        values = torch.stack([losses["loss"], losses["photometric"], losses["smoothness"]]).float()
        if self.distributed:
            dist.all_reduce(values)
            values /= self.world
        loss, photo, smooth = values.tolist()
        record = {"step": self.step, "epoch": self.epoch, "loss": loss, "photometric": photo,
                  "smoothness": smooth, "lr": self.optimizer.param_groups[0]["lr"],
                  "examples_per_s": window["examples"] / max(window["time"], 1e-9),
                  "data_wait_frac": window["wait"] / max(window["time"], 1e-9)}
        self.history.append({"step": self.step, "loss": loss})
        if self.rank != 0:
            return
        bar.set_postfix(loss=f"{loss:.4f}", ex_s=f"{record['examples_per_s']:.1f}",
                        wait=f"{record['data_wait_frac']:.0%}")
        _append_jsonl(os.path.join(self.cfg.run_dir, "metrics.jsonl"), record)
        if self.writer is not None:
            for key in ("loss", "photometric", "smoothness", "lr", "examples_per_s", "data_wait_frac"):
                self.writer.add_scalar(f"train/{key}", record[key], self.step)

    # -- end of epoch ------------------------------------------------------------------------
    @torch.no_grad()
    def validate(self, val_factory: Optional[Callable[[], Iterable[dict]]]) -> list[np.ndarray]:
        """Mean validation loss (logged) and up to val_images (image, disparity) panels."""
        self.core.eval()
        panels: list[np.ndarray] = []
        sums, count = {"loss": 0.0, "photometric": 0.0}, 0
        source = val_factory() if val_factory is not None else ([self.last_batch] if self.last_batch else [])
        for batch in itertools.islice(source, self.cfg.val_batches):
            batch = to_device(batch, self.device)
            losses, out = loss_for_batch(self.core, batch, self.loss_cfg, self.cfg.amp,
                                         self.generator)
            for k in sums:
                sums[k] += float(losses[k])
            count += 1
            if len(panels) < self.cfg.val_images:
                disp = out["disp"][0]
                for i in range(min(disp.shape[0], self.cfg.val_images - len(panels))):
                    panels.append(_depth_panel(batch["frames"][i, 1], disp[i, 0]))
        self.core.train()
        if count and val_factory is not None:
            record = {"step": self.step, "epoch": self.epoch,
                      **{f"val_{k}": v / count for k, v in sums.items()}}
            self.val_history.append(record)
            if self.rank == 0:
                _append_jsonl(os.path.join(self.cfg.run_dir, "val.jsonl"), record)
                if self.writer is not None:
                    self.writer.add_scalar("val/loss", record["val_loss"], self.step)
        return panels

    def report(self, val_factory) -> None:
        if self.rank != 0:
            return
        panels = self.validate(val_factory)
        image = _report_image(self.history, self.val_history, panels)
        cv2.imwrite(os.path.join(self.cfg.run_dir, f"epoch_{self.epoch:03d}.png"), image)


def train(config: TrainConfig, train_batches_factory: BatchesFactory,
          val_batches_factory: Optional[Callable[[], Iterable[dict]]] = None,
          stream_state: Optional[Callable[[int], dict]] = None) -> dict:
    """Train SimVODIS (see the module docstring for the arguments)."""
    run = _Run(config, stream_state)
    last = os.path.join(run.ckpt_dir, "last.pt")
    if config.resume and os.path.isfile(last):
        run.load(last)
    try:
        while run.epoch < config.epochs and not run.reached_max_steps():
            if not run.run_epoch(train_batches_factory):
                run.save()
                run.report(val_batches_factory)
                break
            run.report(val_batches_factory)
            run.scheduler.step()
            run.epoch += 1
            run.batches_in_epoch = run.samples_in_epoch = 0
            run.save()
            if config.keep_epoch_checkpoints:
                run.save(f"epoch_{run.epoch - 1:03d}.pt")
    except KeyboardInterrupt:
        run.save()
        raise
    finally:
        if run.writer is not None:
            run.writer.close()
    loss = run.history[-1]["loss"] if run.history else float("nan")
    return {"step": run.step, "epoch": run.epoch, "loss": loss, "checkpoint": last,
            "run_dir": config.run_dir, "model": run.core}


# -- helpers --------------------------------------------------------------------------------
def _len_or_none(x) -> Optional[int]:
    try:
        return len(x)
    except TypeError:
        return None


def _append_jsonl(path: str, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def _tensorboard(run_dir: str):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(os.path.join(run_dir, "tb"))


def _depth_panel(frame: torch.Tensor, disp: torch.Tensor) -> np.ndarray:
    """RGB frame above its colour-mapped disparity (BGR uint8 for OpenCV)."""
    rgb = frame.permute(1, 2, 0).cpu().numpy()[..., ::-1]
    d = disp.cpu().numpy()
    lo, hi = np.percentile(d, 1), np.percentile(d, 99)
    norm = np.clip((d - lo) / max(hi - lo, 1e-8), 0, 1)
    colour = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    return np.concatenate([np.ascontiguousarray(rgb), colour], 0)


def _plot(canvas: np.ndarray, xs, ys, x_range, y_range, colour) -> None:
    h, w = canvas.shape[:2]
    m = 40
    px = m + (np.asarray(xs, float) - x_range[0]) / max(x_range[1] - x_range[0], 1e-9) * (w - 2 * m)
    py = h - m - (np.asarray(ys, float) - y_range[0]) / max(y_range[1] - y_range[0], 1e-9) * (h - 2 * m)
    pts = np.stack([px, py], 1).round().astype(np.int32)
    if len(pts) == 1:
        cv2.circle(canvas, tuple(int(v) for v in pts[0]), 3, colour, -1)
    else:
        cv2.polylines(canvas, [pts], False, colour, 2, cv2.LINE_AA)


def _report_image(history: list, val_history: list, panels: list, width: int = 960) -> np.ndarray:
    """Loss curves (train blue, val red) above a row of validation depth maps."""
    canvas = np.full((300, width, 3), 255, np.uint8)
    series = [([r["step"] for r in history], [r["loss"] for r in history], (200, 80, 0)),
              ([r["step"] for r in val_history], [r["val_loss"] for r in val_history], (0, 0, 220))]
    allx = [x for s in series for x in s[0]]
    ally = [y for s in series for y in s[1]]
    cv2.rectangle(canvas, (40, 40), (width - 40, 260), (0, 0, 0), 1)
    if allx:
        xr, yr = (min(allx), max(allx) + 1e-9), (min(ally), max(ally) + 1e-9)
        for xs, ys, colour in series:
            if xs:
                _plot(canvas, xs, ys, xr, yr, colour)
        font = cv2.FONT_HERSHEY_SIMPLEX
        cv2.putText(canvas, f"{yr[1]:.4f}", (44, 54), font, 0.4, (0, 0, 0), 1)
        cv2.putText(canvas, f"{yr[0]:.4f}", (44, 276), font, 0.4, (0, 0, 0), 1)
        cv2.putText(canvas, f"step {int(xr[1])}", (width - 110, 290), font, 0.4, (0, 0, 0), 1)
    cv2.putText(canvas, "loss: train (blue), val (red)", (44, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (0, 0, 0), 1)
    if not panels:
        return canvas
    row = np.concatenate(panels, 1)
    scale = width / row.shape[1]
    row = cv2.resize(row, (width, max(1, int(round(row.shape[0] * scale)))),
                     interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_NEAREST)
    return np.concatenate([canvas, row], 0)
