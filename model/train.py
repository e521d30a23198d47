"""Self-supervised trainer for SimVODIS.

Entry point for the CLI::

    train(config: TrainConfig,
          train_batches_factory: Callable[[int, dict | None], Iterable[dict]],
          val_batches_factory: Callable[[], Iterable[dict]] | None = None,
          stream_state: Callable[[int], dict] | None = None,
          norm_batches_factory: Callable[[], Iterable[dict]] | None = None) -> dict

* ``train_batches_factory(epoch, resume_state)`` returns the batches of one epoch for this
  process (a DataLoader over TripletStream, or any iterable of batch dicts with ``frames`` uint8
  (B, 3, 3, H, W), ``K``/``inv_K`` float (B, 3, 3), ``index`` int64 (B,), optionally ``pad`` bool
  (B,): rows that only even out the ranks, left out of the step, see ``drop_padding``).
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

Checkpoints hold model (without the frozen Mask R-CNN unless finetune_encoder), optimizer,
scheduler, stream state, step/epoch/position in epoch, config and the loss RNG state, as plain
data (model/checkpoint.py reads them with ``weights_only=True``). Each is written whole or not at
all (core/durable.py): at every epoch end, every ``checkpoint_every`` steps, at ``max_steps``,
and when SIGINT or SIGTERM stops the run between two steps (``train`` then raises ``Stopped``).
A resume starts from the newest checkpoint that loads and cuts metrics.jsonl and val.jsonl back to
it, so the logs of a resumed run read as those of an uninterrupted one.
Returns {"step", "epoch", "loss" (of the last step), "checkpoint", "run_dir", "model"} (model: the
trained SimVODIS, unwrapped from DDP). Writes to ``config.run_dir``: checkpoints/last.pt
(+ epoch_XXX.pt), metrics.jsonl (one object per logged step: every ``log_every``-th, the last of
each epoch and of the run), val.jsonl, epoch_XXX.png (loss curves + validation depth maps),
TensorBoard events if installed.
Under torch.distributed (initialised by the caller) the model is wrapped in DDP, every rank
trains on its own batches and only rank 0 writes files.
"""
from __future__ import annotations

import dataclasses
import errno
import itertools
import json
import os
import shutil
import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Optional

import cv2
import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from . import records
from .checkpoint import load_init, newest_loadable
from .config import TrainConfig
from .device import cuda_settings, print_line, process_device, silent, use_amp
from .losses import LossConfig, compute_losses
from .network import ModelConfig, SimVODIS, fold_frozen_norms, set_bn_momentum
from ..core import durable
from ..core.errors import InputError
from ..core.run_folder import CHECKPOINTS, LAST

BatchesFactory = Callable[[int, Optional[dict]], Iterable[dict]]
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
FULL_BELOW = 1 << 20  # free bytes under which a failed checkpoint write is taken for a full disk
# No generator state: the tie-break noise of each step is seeded from (seed, rank, step) (`tie_break_seed`), so a
# checkpoint resumes on any device kind and world size, each rank with its own noise.
RESUME_KEYS = ("model", "optimizer", "scheduler", "step", "epoch", "batches_in_epoch",
               "samples_in_epoch", "stream", "history", "val_history")


class Stopped(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped the run between two steps, after it saved its checkpoint."""

    def __init__(self, signum: int, step: int, checkpoint: str):
        self.signum, self.step, self.checkpoint = signum, step, checkpoint
        super().__init__(f"stopped by {signal.Signals(signum).name} after step {step}; saved {checkpoint}")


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


def to_device(batch: dict, device: torch.device) -> dict:
    # Contiguous: a DataLoader collates in its workers into contiguous memory but in-process keeps the stream's
    # channels-first views, and convolutions on the two layouts differ in the last bits. So a run trains the
    # same with any number of workers, and resumes the same with another.
    return {k: v.contiguous().to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def drop_padding(batch: dict) -> tuple[dict, float]:
    """(the batch without its `pad` rows, loss weight). Pad rows repeat a row only to give every rank the
    same number of samples (docs/STREAM.md); dropping them before the forward pass keeps them out of the
    loss and out of BatchNorm's batch statistics. A batch of padding alone still runs, with weight 0, so
    that every DDP rank takes the step."""
    pad = batch.get("pad")
    if pad is None or not bool(pad.any()):
        return batch, 1.0
    if bool(pad.all()):
        return batch, 0.0
    keep = ~pad
    return {k: v[keep] if torch.is_tensor(v) and v.shape[:1] == pad.shape else v
            for k, v in batch.items()}, 1.0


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
        self.distributed = dist.is_available() and dist.is_initialized()
        self.rank = dist.get_rank() if self.distributed else 0
        self.world = dist.get_world_size() if self.distributed else 1
        say = print_line if self.rank == 0 else silent
        self.device = process_device(cfg.device, rank=self.rank if self.distributed else None, warn=say)
        cuda_settings(self.device)
        self.amp = use_amp(cfg.amp, self.device, say)
        torch.manual_seed(cfg.seed)
        self.core = SimVODIS(cfg.model_config())
        if self.device.type == "cuda":
            # GPU speed (docs/MODEL.md, "On a GPU"): no FrozenBatchNorm pass, whose fp32 buffers also turn bf16
            # activations into fp32, and NHWC convolutions for the tensor cores. The CPU keeps the network as built.
            if foldable(cfg):
                fold_frozen_norms(self.core.maskrcnn.backbone.body)
            self.core.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.core.to(self.device)
        set_bn_momentum(self.core, cfg.bn_momentum)
        self.model = self.core
        if self.distributed:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = DistributedDataParallel(self.core, device_ids=ids)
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
        self.pending: Optional[tuple[dict, dict]] = None  # the last step's losses while not logged
        self.stop_signal = 0              # set by a SIGINT/SIGTERM handler: stop after this step
        self.whole = False                # the state is one a checkpoint may hold (not mid-step)
        self.bar = None
        self.ckpt_dir = os.path.join(cfg.run_dir, CHECKPOINTS)
        self.writer = None
        if self.rank == 0:
            os.makedirs(self.ckpt_dir, exist_ok=True)

    def start(self) -> None:
        """Resume from the newest checkpoint that loads (if asked and there is one), cut the logs back to
        it, remove the temp files a killed write left, open the TensorBoard writer."""

        found = None
        if self.cfg.resume:
            found = newest_loadable(self.cfg.run_dir, warn=None if self.rank == 0 else lambda line: None)
            if found is not None:
                self.load(*found)
        if self.cfg.init and found is None:  # a resumed run continues from its own weights
            load_init(self.core, self.cfg.init)
        if self.rank == 0:
            for folder in (self.cfg.run_dir, self.ckpt_dir):
                _remove_stale_temps(folder)
            self.cut_logs()
            self.writer = records.tensorboard(self.cfg.run_dir, purge_step=self.step + 1)
        self.whole = True

    @contextmanager
    def busy(self) -> Iterator[None]:
        """A stretch in which the state is between two consistent ones: an interrupt here saves nothing."""
        self.whole = False
        yield
        self.whole = True

    # -- checkpoints -------------------------------------------------------------------------
    @torch.no_grad()
    def refresh_norm_statistics(self) -> None:
        """Recompute the trainable BatchNorms' running statistics at the current weights, a plain average over
        the norm factory's batches (train mode for the forward passes, no gradient); nothing without a factory."""
        norms = [m for m in self.core.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
        if self.norm_factory is None or not self.cfg.norm_batches or not norms or self.norms_at == self.step:
            return  # (the weights of this step have their statistics already: validation, then the checkpoint)
        self.norms_at = self.step
        for m in norms:
            m.reset_running_stats()
            m.momentum = None  # a cumulative average: every batch weighs the same
        was_training = self.core.training
        self.core.train()
        amp = self.amp
        try:
            for batch in itertools.islice(self.norm_factory(), self.cfg.norm_batches):
                batch, _ = drop_padding(batch)
                frames = to_device({"frames": batch["frames"]}, self.device)["frames"]
                with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=amp):
                    self.core(frames, detect=False)
        finally:
            set_bn_momentum(self.core, self.cfg.bn_momentum)
            self.core.train(was_training)

    def save(self, name: str = LAST) -> str:
        path = os.path.join(self.ckpt_dir, name)
        if self.rank != 0:
            return path
        self.refresh_norm_statistics()
        stream = self.stream_state(self.samples_in_epoch) if self.stream_state else None
        cfg = dataclasses.asdict(self.cfg)
        state = {"model": self.model_state(), "optimizer": self.optimizer.state_dict(),
                 "scheduler": self.scheduler.state_dict(), "step": self.step, "epoch": self.epoch,
                 "batches_in_epoch": self.batches_in_epoch,
                 "samples_in_epoch": self.samples_in_epoch, "stream": stream, "config": cfg,
                 "history": self.history,
                 "val_history": self.val_history}
        tmp = durable.temp_name(path)
        try:
            torch.save(state, tmp)
            durable.replace(tmp, path)  # fsync, rename, fsync the folder: whole or absent, even after a power loss
        except BaseException as exc:
            full = _full_disk(exc, self.ckpt_dir)  # measured before the partial temp file frees its space
            Path(tmp).unlink(missing_ok=True)
            if full is not None:
                raise InputError(path, full) from None
            raise
        return path

    def model_state(self) -> dict:
        # A frozen Mask R-CNN is rebuilt from its weights source (or the seed, for random
        # weights); leaving it out keeps checkpoints to the trained branches.
        state = self.core.state_dict()
        if self.cfg.finetune_encoder or self.cfg.maskrcnn_weights == "checkpoint":  # imported: nothing else holds it
            return state
        return {k: v for k, v in state.items() if not k.startswith("maskrcnn.")}

    def load(self, path: Path, state: dict) -> None:
        absent = [k for k in RESUME_KEYS if k not in state]
        if absent:
            raise InputError(path, f"checkpoint without {', '.join(absent)}: not one this trainer can resume")
        try:
            missing, unexpected = self.core.load_state_dict(state["model"], strict=False)
            wrong = unexpected + [k for k in missing if not k.startswith("maskrcnn.")]
            if wrong:
                raise RuntimeError(f"weights {', '.join(wrong[:3])} do not fit")
            self.optimizer.load_state_dict(state["optimizer"])
        except (RuntimeError, ValueError) as exc:
            first = str(exc).strip().splitlines()[0][:200]
            raise InputError(path, f"checkpoint of another model config than this run's ({first})") from None
        self.scheduler.load_state_dict(state["scheduler"])
        self.step, self.epoch = state["step"], state["epoch"]
        self.batches_in_epoch = state["batches_in_epoch"]
        self.samples_in_epoch = state["samples_in_epoch"]
        self.resume_stream = state["stream"]
        self.history, self.val_history = state["history"], state["val_history"]

    def cut_logs(self) -> None:
        """metrics.jsonl back to the steps up to the loaded checkpoint (a killed run may have logged past it,
        its last line maybe half written), val.jsonl to the validations the checkpoint holds: the run then
        appends what follows, and no line stands twice."""
        metrics = os.path.join(self.cfg.run_dir, "metrics.jsonl")
        if os.path.exists(metrics):
            kept = [line for line, record in records.jsonl_lines(metrics) if record.get("step", self.step + 1) <= self.step]
            durable.write_text(metrics, "".join(kept))
        val = os.path.join(self.cfg.run_dir, "val.jsonl")
        if os.path.exists(val):
            durable.write_text(val, "".join(json.dumps(r) + "\n" for r in self.val_history))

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
            self.generator.manual_seed(tie_break_seed(self.cfg.seed, self.rank, self.step))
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
                        disable=not self.cfg.progress or self.rank != 0, dynamic_ncols=True)
        window = {"wait": 0.0, "time": 0.0, "examples": 0}
        it = iter(batches)
        try:
            # data_wait_frac: the time spent in next(it) alone. A GPU step returns before its kernels ran, and
            # what waits for them (the stop flag's all-reduce, logging) is the GPU's time, not the data's.
            tick = time.perf_counter()
            batch = next(it, None)
            window["wait"] += time.perf_counter() - tick
            while batch is not None:
                losses, n = self.train_step(batch)
                window["examples"] += n * self.world
                self.bar.update(1)
                self.pending = (losses, window)  # before the peek, which may raise KeyboardInterrupt
                ends = self.reached_max_steps()
                # Peek to know whether this was the epoch's last step (which is logged); not past
                # max_steps, whose resumed run must find the next batch unread.
                asked = time.perf_counter()
                batch = None if ends else next(it, None)
                window["wait"] += time.perf_counter() - asked
                stop = self.stop_agreed()
                now = time.perf_counter()
                window["time"] += now - tick
                tick = now
                if self.step % self.cfg.log_every == 0 or ends or stop or batch is None:
                    self.log(losses, window)
                    window = {"wait": 0.0, "time": 0.0, "examples": 0}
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
        if self.distributed:
            on = self.device if dist.get_backend() == "nccl" else torch.device("cpu")
            flag = torch.tensor([self.stop_signal], device=on)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            self.stop_signal = int(flag.item())
        return bool(self.stop_signal)

    def log(self, losses: dict, window: dict) -> None:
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
        self.pending = None
        if self.rank != 0:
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
        if self.pending is not None and not self.distributed:
            self.log(*self.pending)

    # -- end of epoch ------------------------------------------------------------------------
    @torch.no_grad()
    def validate(self, val_factory: Optional[Callable[[], Iterable[dict]]]) -> list[np.ndarray]:
        """Mean validation loss (logged) and up to val_images (image, disparity) panels."""
        self.refresh_norm_statistics()
        self.core.eval()
        panels: list[np.ndarray] = []
        sums, count = {"loss": 0.0, "photometric": 0.0}, 0
        # Its own tie-break noise: validating (or not, at max_steps) never changes the training's.
        generator = torch.Generator(self.device).manual_seed(self.cfg.seed + 7919 * self.step)
        source = val_factory() if val_factory is not None else ([self.last_batch] if self.last_batch else [])
        for batch in itertools.islice(source, self.cfg.val_batches):
            batch, weight = drop_padding(batch)
            batch = to_device(batch, self.device)
            losses, out = loss_for_batch(self.core, batch, self.loss_cfg, self.amp, generator, weight)
            for k in sums:
                sums[k] += float(losses[k])
            count += 1
            if len(panels) < self.cfg.val_images:
                disp = out["disp"][0]
                for i in range(min(disp.shape[0], self.cfg.val_images - len(panels))):
                    panels.append(records.depth_panel(batch["frames"][i, 1], disp[i, 0]))
        self.core.train()
        if count and val_factory is not None:
            record = {"step": self.step, "epoch": self.epoch,
                      **{f"val_{k}": v / count for k, v in sums.items()}}
            self.val_history.append(record)
            if self.rank == 0:
                records.append_jsonl(os.path.join(self.cfg.run_dir, "val.jsonl"), record)
                if self.writer is not None:
                    self.writer.add_scalar("val/loss", record["val_loss"], self.step)
        return panels

    def report(self, val_factory) -> None:
        if self.rank != 0:
            return
        with self.busy():  # val_history grows before the PNG is written: no checkpoint in between
            panels = self.validate(val_factory)
            image = records.report_image(self.history, self.val_history, panels)
            durable.write_bytes(os.path.join(self.cfg.run_dir, f"epoch_{self.epoch:03d}.png"),
                                cv2.imencode(".png", image)[1].tobytes())


@contextmanager
def _stop_on_signals(run: _Run) -> Iterator[None]:
    """SIGINT and SIGTERM (what schedulers send) ask the run to stop after the current step, with a
    checkpoint; a second one interrupts at once (KeyboardInterrupt; checkpointed only between steps)."""
    if threading.current_thread() is not threading.main_thread():
        yield  # handlers can only be set from the main thread: signals keep their default meaning
        return

    def ask(signum, frame):
        if run.stop_signal:
            raise KeyboardInterrupt
        run.stop_signal = signum

    previous = {s: signal.signal(s, ask) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)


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
        with _stop_on_signals(run):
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


def _full_disk(exc: BaseException, folder: str) -> str | None:
    """The one line for a checkpoint write that failed on a full disk (torch says only "enforce fail at
    inline_container.cc"), or None for any other failure."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        pass
    elif not isinstance(exc, (OSError, RuntimeError)) or shutil.disk_usage(folder).free > FULL_BELOW:
        return None
    return (f"no space left on the device ({shutil.disk_usage(folder).free / 1e6:.1f} MB free) for this checkpoint; "
            "the previous one is kept: free some space and resume")


def _remove_stale_temps(folder: str) -> None:
    """Temp files a killed write left (core/durable.py's names, and the `last.pt.tmp` of older versions);
    a temp of a process still alive is its write in progress and stays."""
    for name in os.listdir(folder):
        if name.endswith(".pt.tmp") or durable.stale_temp(name):
            os.remove(os.path.join(folder, name))


