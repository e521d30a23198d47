"""The self-supervised training loop of SimVODIS: one step, one epoch, the run (`train`).

Entry point for the CLI::

    train(config: TrainConfig,
          train_batches_factory: Callable[[int, dict | None], Iterable[dict]],
          val_batches_factory: Callable[[], Iterable[dict]] | None = None,
          stream_state: Callable[[int], dict] | None = None,
          norm_batches_factory: Callable[[], Iterable[dict]] | None = None) -> dict

* ``train_batches_factory(epoch, resume_state)`` returns the batches of one epoch for this
  process (a DataLoader over TripletStream, or any iterable of batch dicts with ``frames`` uint8
  (B, 3, 3, H, W), ``K``/``inv_K`` float (B, 3, 3), ``index`` int64 (B,), optionally ``pad`` bool
  (B,): rows that only even out the ranks, left out of the step: model/batches.py).
  ``resume_state`` is None except for the first epoch after a resume, when it is the dict
  ``stream_state`` returned at checkpoint time: hand it to ``TripletStream.load_state_dict`` after
  ``set_epoch(epoch)``.
* ``stream_state(consumed)`` is called when checkpointing with the number of samples this process
  consumed in the current epoch (e.g. ``lambda n: stream.state_dict(consumed=n)``). Without it
  the trainer resumes mid-epoch by skipping the batches already used, which is exact for any
  deterministic iterable.
* ``val_batches_factory()`` returns validation batches (same format); optional.
* ``norm_batches_factory()`` returns training batches (the same ones every call, e.g. a fixed slice of epoch 0)
  over which every trainable BatchNorm's running statistics are recomputed at the current weights before each
  checkpoint and each validation (``TrainConfig.norm_batches`` of them: "precise BatchNorm"), so that what is
  evaluated, saved and inferred uses statistics of its own weights, not an average over the weights of earlier
  steps (benchmarks/RESULTS.md, Learning, round 4). Without it the statistics are the running average
  (``bn_momentum``). The same batches every time keep a resumed run's checkpoints and validations bit for bit
  those of an uninterrupted one.

Checkpoints (model/run_state.py) are written whole or not at all: at every epoch end, every
``checkpoint_every`` steps, at ``max_steps``, and when SIGINT or SIGTERM stops the run between two steps
(model/stopping.py; ``train`` then raises ``Stopped``). A resume starts from the newest checkpoint that loads
and cuts metrics.jsonl and val.jsonl back to it, so the logs of a resumed run read as those of an uninterrupted one.
Returns {"step", "epoch", "loss" (of the last step), "checkpoint", "run_dir", "model"} (model: the
trained SimVODIS, unwrapped from DDP). Writes to ``config.run_dir``: checkpoints/last.pt
(+ epoch_XXX.pt), metrics.jsonl (one object per logged step: every ``log_every``-th, the last of
each epoch and of the run), val.jsonl, epoch_XXX.png (loss curves + validation depth maps),
TensorBoard events if installed.
Under torch.distributed (initialised by the caller; model/ranks.py) the model is wrapped in DDP, every rank
trains on its own batches and only rank 0 writes files.
"""
from __future__ import annotations

import dataclasses
import itertools
import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterable, Iterator, Optional

import cv2
import numpy as np
import torch
from tqdm import tqdm

from . import precise_norms, records, run_state, validation
from .batches import drop_padding, to_device
from .checkpoint import load_init, newest_loadable
from .config import TrainConfig
from .device import cuda_settings, print_line, process_device, silent, use_amp
from .losses import LossConfig, compute_losses
from .network import SimVODIS, place, set_bn_momentum
from .ranks import Ranks
from .stopping import Stopped, stop_on_signals
from ..core import durable
from ..core.errors import InputError
from ..core.run_folder import CHECKPOINTS, LAST

BatchesFactory = Callable[[int, Optional[dict]], Iterable[dict]]


def tie_break_seed(seed: int, rank: int, step: int) -> int:
    """The seed of the auto-mask tie-break noise of optimiser step `step` on `rank`. A checkpoint then needs no
    generator state, whose kind and size depend on the device (the CPU's Mersenne Twister is 5,056 bytes, CUDA's
    Philox 16): a run resumes on another device kind or world size, and every rank draws its own noise."""
    return int(np.random.SeedSequence([seed, rank, step]).generate_state(1, np.uint64)[0])


def foldable(cfg: TrainConfig) -> bool:
    """Whether the backbone's FrozenBatchNorm may be folded into its convolutions: frozen, with weights that
    checkpoints leave out (rebuilt from their source), so no state dict of the folded network is ever read or written."""
    return (not cfg.finetune_encoder and cfg.encoder_norm == "frozen" and cfg.init is None
            and cfg.maskrcnn_weights != "checkpoint")


def loss_for_batch(model: torch.nn.Module, batch: dict, loss_cfg: LossConfig, amp: bool,
                   generator: Optional[torch.Generator] = None, weight: float = 1.0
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
    if weight != 1.0:
        losses = {k: v * weight for k, v in losses.items()}
    return losses, out


class _Run:
    """State of one training run; methods are the steps of train()."""

    def __init__(self, cfg: TrainConfig, stream_state: Optional[Callable[[int], dict]],
                 norm_factory: Optional[Callable[[], Iterable[dict]]] = None):
        self.cfg = cfg
        self.stream_state = stream_state
        self.norm_factory = norm_factory
        self.norms_at: Optional[int] = None  # the step whose weights the statistics were recomputed for
        self.ranks = Ranks.of_this_process()
        say = print_line if self.ranks.rank == 0 else silent
        self.device = process_device(cfg.device, rank=self.ranks.rank if self.ranks.distributed else None, warn=say)
        cuda_settings(self.device)
        self.amp = use_amp(cfg.amp, self.device, say)
        torch.manual_seed(cfg.seed)
        self.core = SimVODIS(cfg.model_config())
        place(self.core, self.device, fold=foldable(cfg))
        set_bn_momentum(self.core, cfg.bn_momentum)
        self.model = self.ranks.wrap(self.core, self.device)
        params = [p for p in self.core.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(params, lr=cfg.lr)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, cfg.lr_step, cfg.lr_gamma)
        # Own generator for the auto-mask tie-break so data loaders drawing from the global RNG
        # cannot change the result of a resumed run; seeded at every step (tie_break_seed).
        self.generator = torch.Generator(self.device)
        self.loss_cfg = cfg.loss_config()
        self.step, self.epoch, self.batches_in_epoch, self.samples_in_epoch = 0, 0, 0, 0
        self.resume_stream: Optional[dict] = None
        self.history: list[dict] = []     # logged train losses, for the PNG curves
        self.val_history: list[dict] = []
        self.last_batch: Optional[dict] = None
        self.pending: Optional[tuple[dict, records.Window]] = None  # the last step's losses while not logged
        self.stop_signal = 0              # set by a SIGINT/SIGTERM handler: stop after this step
        self.whole = False                # the state is one a checkpoint may hold (not mid-step)
        self.bar = None
        self.ckpt_dir = os.path.join(cfg.run_dir, CHECKPOINTS)
        self.writer = None
        if self.ranks.rank == 0:
            os.makedirs(self.ckpt_dir, exist_ok=True)

    def start(self) -> None:
        """Resume from the newest checkpoint that loads (if asked and there is one), cut the logs back to
        it, remove the temp files a killed write left, open the TensorBoard writer."""

        found = None
        if self.cfg.resume:
            found = newest_loadable(self.cfg.run_dir, warn=None if self.ranks.rank == 0 else lambda line: None)
            if found is not None:
                self.load(*found)
        if self.cfg.init and found is None:  # a resumed run continues from its own weights
            load_init(self.core, self.cfg.init)
        if self.ranks.rank == 0:
            for folder in (self.cfg.run_dir, self.ckpt_dir):
                run_state.remove_stale_temps(folder)
            run_state.cut_logs(self.cfg.run_dir, self.step, self.val_history)
            self.writer = records.tensorboard(self.cfg.run_dir, purge_step=self.step + 1)
        self.whole = True

    @contextmanager
    def busy(self) -> Iterator[None]:
        """A stretch in which the state is between two consistent ones: an interrupt here saves nothing."""
        self.whole = False
        yield
        self.whole = True

    # -- checkpoints -------------------------------------------------------------------------
    def refresh_norm_statistics(self) -> None:
        """Precise BatchNorm at the current weights (model/precise_norms.py); nothing without a norm factory."""
        if self.norm_factory is None or self.norms_at == self.step:
            return  # (the weights of this step have their statistics already: validation, then the checkpoint)
        if precise_norms.recompute(self.core, self.norm_factory, self.cfg.norm_batches, self.device, self.amp,
                                   self.cfg.bn_momentum):
            self.norms_at = self.step

    def save(self, name: str = LAST) -> str:
        """A checkpoint of the run as it stands (rank 0 writes it); returns its path."""
        path = os.path.join(self.ckpt_dir, name)
        if self.ranks.rank != 0:
            return path
        self.refresh_norm_statistics()
        stream = self.stream_state(self.samples_in_epoch) if self.stream_state else None
        cfg = dataclasses.asdict(self.cfg)
        run_state.write(path, {
            "model": run_state.model_state(self.core, self.cfg), "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(), "step": self.step, "epoch": self.epoch,
            "batches_in_epoch": self.batches_in_epoch, "samples_in_epoch": self.samples_in_epoch, "stream": stream,
            "config": cfg, "history": self.history, "val_history": self.val_history})
        return path

    def load(self, path: Path, state: dict) -> None:
        run_state.load_weights(self.core, self.optimizer, path, state)
        self.scheduler.load_state_dict(state["scheduler"])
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

    def train_step(self, batch: dict) -> tuple[dict[str, torch.Tensor], int]:
        """One optimiser step -> (losses, samples consumed, padding included: the stream counts those)."""
        n = int(batch["frames"].shape[0])
        batch, weight = drop_padding(batch)
        batch = to_device(batch, self.device)
        with self.busy():
            self.generator.manual_seed(tie_break_seed(self.cfg.seed, self.ranks.rank, self.step))
            losses, _ = loss_for_batch(self.model, batch, self.loss_cfg, self.amp, self.generator, weight)
            self.optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            self.optimizer.step()
            self.step += 1
            self.batches_in_epoch += 1
            self.samples_in_epoch += n
        self.last_batch = batch
        return {k: v.detach() for k, v in losses.items()}, n

    def run_epoch(self, factory: BatchesFactory) -> bool:
        """Train until the epoch's batches run out (True), or max_steps or a stop signal ends the run (False)."""
        batches = self.epoch_batches(factory)
        self.bar = tqdm(total=_len_or_none(batches), initial=0, desc=f"epoch {self.epoch}",
                        disable=not self.cfg.progress or self.ranks.rank != 0, dynamic_ncols=True)
        window = records.Window()
        it = iter(batches)
        try:
            # data_wait_frac: the time spent in next(it) alone. A GPU step returns before its kernels ran, and
            # what waits for them (the stop flag's all-reduce, logging) is the GPU's time, not the data's.
            tick = time.perf_counter()
            batch = next(it, None)
            window.wait += time.perf_counter() - tick
            while batch is not None:
                losses, n = self.train_step(batch)
                window.examples += n * self.ranks.world
                self.bar.update(1)
                self.pending = (losses, window)  # before the peek, which may raise KeyboardInterrupt
                ends = self.reached_max_steps()
                # Peek to know whether this was the epoch's last step (which is logged); not past
                # max_steps, whose resumed run must find the next batch unread.
                asked = time.perf_counter()
                batch = None if ends else next(it, None)
                window.wait += time.perf_counter() - asked
                stop = self.stop_agreed()
                now = time.perf_counter()
                window.time += now - tick
                tick = now
                if self.step % self.cfg.log_every == 0 or ends or stop or batch is None:
                    self.log(losses, window)
                    window = records.Window()
                every = self.cfg.checkpoint_every
                if every and self.step % every == 0 and not (ends or stop):
                    self.save()
                if ends or stop:
                    return False
        finally:
            self.bar.close()
            self.bar = None
            del it  # a DataLoader's workers shut down here, before a checkpoint is written
        return True

    def reached_max_steps(self) -> bool:
        return self.cfg.max_steps is not None and self.step >= self.cfg.max_steps

    def stop_agreed(self) -> bool:
        """Whether a stop signal reached this process or, under DDP, any rank: all ranks stop after one step."""
        if self.ranks.distributed:  # (outside DDP not even read and written back: a signal may come in between)
            self.stop_signal = self.ranks.most(self.stop_signal, self.device)
        return bool(self.stop_signal)

    def log(self, losses: dict, window: records.Window) -> None:
        """One line of metrics.jsonl (rank 0), the losses averaged over the ranks."""
        values = self.ranks.mean(torch.stack([losses["loss"], losses["photometric"], losses["smoothness"]]).float())
        loss, photo, smooth = values.tolist()
        record = {"step": self.step, "epoch": self.epoch, "loss": loss, "photometric": photo,
                  "smoothness": smooth, "lr": self.optimizer.param_groups[0]["lr"], **window.rates()}
        self.history.append({"step": self.step, "loss": loss})
        self.pending = None
        if self.ranks.rank != 0:
            return
        if self.bar is not None:
            self.bar.set_postfix(loss=f"{loss:.4f}", ex_s=f"{record['examples_per_s']:.1f}",
                                 wait=f"{record['data_wait_frac']:.0%}")
        records.append_jsonl(os.path.join(self.cfg.run_dir, "metrics.jsonl"), record)
        if self.writer is not None:
            for key in ("loss", "photometric", "smoothness", "lr", "examples_per_s", "data_wait_frac"):
                self.writer.add_scalar(f"train/{key}", record[key], self.step)

    def flush(self) -> None:
        """Log the last step if it is not yet (an interrupt between steps); alone, since other DDP ranks
        may not be here to reduce with."""
        if self.pending is not None and not self.ranks.distributed:
            self.log(*self.pending)

    # -- end of epoch ------------------------------------------------------------------------
    @torch.no_grad()
    def validate(self, val_factory: Optional[Callable[[], Iterable[dict]]]) -> list[np.ndarray]:
        """Mean validation loss (logged) and up to val_images (image, disparity) panels."""
        self.refresh_norm_statistics()
        self.core.eval()
        # Its own tie-break noise: validating (or not, at max_steps) never changes the training's.
        generator = torch.Generator(self.device).manual_seed(self.cfg.seed + 7919 * self.step)
        source = val_factory() if val_factory is not None else ([self.last_batch] if self.last_batch else [])
        means, panels = validation.losses_and_panels(
            source, self.cfg.val_batches, self.cfg.val_images, self.device,
            lambda batch, weight: loss_for_batch(self.core, batch, self.loss_cfg, self.amp, generator, weight))
        self.core.train()
        if means is not None and val_factory is not None:
            record = {"step": self.step, "epoch": self.epoch, **{f"val_{k}": v for k, v in means.items()}}
            self.val_history.append(record)
            if self.ranks.rank == 0:
                records.append_jsonl(os.path.join(self.cfg.run_dir, "val.jsonl"), record)
                if self.writer is not None:
                    self.writer.add_scalar("val/loss", record["val_loss"], self.step)
        return panels

    def report(self, val_factory) -> None:
        """Validation, then epoch_XXX.png (rank 0)."""
        if self.ranks.rank != 0:
            return
        with self.busy():  # val_history grows before the PNG is written: no checkpoint in between
            panels = self.validate(val_factory)
            image = records.report_image(self.history, self.val_history, panels)
            durable.write_bytes(os.path.join(self.cfg.run_dir, f"epoch_{self.epoch:03d}.png"),
                                cv2.imencode(".png", image)[1].tobytes())


def _epochs(run: _Run, factory: BatchesFactory, val_factory) -> None:
    cfg = run.cfg
    if run.reached_max_steps() or run.epoch >= cfg.epochs and not os.path.exists(os.path.join(run.ckpt_dir, LAST)):
        run.save()  # max_steps 0 or epochs 0: the initialised network (an untrained baseline), the checkpoint named
        return
    while run.epoch < cfg.epochs and not run.reached_max_steps():
        if not run.run_epoch(factory):
            if not run.stop_signal:  # a stop saves at once: a scheduler's grace period is short
                run.report(val_factory)
            run.save()
            return
        run.report(val_factory)
        run.scheduler.step()
        run.epoch += 1
        run.batches_in_epoch = run.samples_in_epoch = 0
        run.save()
        if cfg.keep_epoch_checkpoints:
            run.save(f"epoch_{run.epoch - 1:03d}.pt")
        if run.stop_agreed():
            return


def train(config: TrainConfig, train_batches_factory: BatchesFactory,
          val_batches_factory: Optional[Callable[[], Iterable[dict]]] = None,
          stream_state: Optional[Callable[[int], dict]] = None,
          norm_batches_factory: Optional[Callable[[], Iterable[dict]]] = None) -> dict:
    """Train SimVODIS (see the module docstring for the arguments)."""
    run = _Run(config, stream_state, norm_batches_factory)
    try:
        with stop_on_signals(run):
            run.start()
            _epochs(run, train_batches_factory, val_batches_factory)
    except KeyboardInterrupt:
        if run.whole:  # raised between two steps (e.g. by a data loader): the state is one to keep
            run.flush()
            run.save()
        raise
    except RuntimeError as exc:
        if not (run.whole and "DataLoader worker" in str(exc)):
            raise
        run.flush()  # a worker died (killed, out of memory) while the trainer waited between two steps
        last = run.save()
        why = " ".join(str(exc).split())
        raise InputError("", f"{why}; checkpointed at step {run.step} ({last}): continue with "
                             f"`simvodis-data train --resume {config.run_dir}`") from None
    finally:
        if run.writer is not None:
            run.writer.close()
    last = os.path.join(run.ckpt_dir, LAST)
    if run.stop_signal:
        raise Stopped(run.stop_signal, run.step, last)
    loss = run.history[-1]["loss"] if run.history else float("nan")
    return {"step": run.step, "epoch": run.epoch, "loss": loss, "checkpoint": last,
            "run_dir": config.run_dir, "model": run.core}


# -- helpers --------------------------------------------------------------------------------
def _len_or_none(x) -> Optional[int]:
    try:
        return len(x)
    except TypeError:
        return None
