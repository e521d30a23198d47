"""A training run's checkpoint: what it holds, written whole or not at all, checked and read back to resume,
and the run folder cleaned up to it (the logs cut back, the temp files of a killed write removed).

A checkpoint holds the model (without the frozen Mask R-CNN unless finetune_encoder), optimizer, scheduler,
stream state, step/epoch/position in epoch, config and the logged losses, as plain data (model/checkpoint.py
reads them with ``weights_only=True``). model/train.py writes one at every epoch end, every
``checkpoint_every`` steps, at ``max_steps``, and when SIGINT or SIGTERM stops the run between two steps.
"""
from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import torch

from . import records
from .config import TrainConfig
from ..core import durable
from ..core.errors import InputError

FULL_BELOW = 1 << 20  # free bytes under which a failed checkpoint write is taken for a full disk
# No generator state: the tie-break noise of each step is seeded from (seed, rank, step) (train.py's `tie_break_seed`), so a
# checkpoint resumes on any device kind and world size, each rank with its own noise.
RESUME_KEYS = ("model", "optimizer", "scheduler", "step", "epoch", "batches_in_epoch",
               "samples_in_epoch", "stream", "history", "val_history")


def model_state(core: torch.nn.Module, cfg: TrainConfig) -> dict:
    """The network's weights a checkpoint keeps."""
    # A frozen Mask R-CNN is rebuilt from its weights source (or the seed, for random
    # weights); leaving it out keeps checkpoints to the trained branches.
    state = core.state_dict()
    if cfg.finetune_encoder or cfg.maskrcnn_weights == "checkpoint":  # imported: nothing else holds it
        return state
    return {k: v for k, v in state.items() if not k.startswith("maskrcnn.")}


def write(path: str, state: dict) -> None:
    """`state` at `path`, whole or absent even after a power loss; a full disk is one line and keeps the
    previous checkpoint."""
    tmp = durable.temp_name(path)
    try:
        torch.save(state, tmp)
        durable.replace(tmp, path)  # fsync, rename, fsync the folder
    except BaseException as exc:
        full = _full_disk(exc, os.path.dirname(path))  # measured before the partial temp file frees its space
        Path(tmp).unlink(missing_ok=True)
        if full is not None:
            raise InputError(path, full) from None
        raise


def load_weights(core: torch.nn.Module, optimizer: torch.optim.Optimizer, path: Path, state: dict) -> None:
    """The network's and the optimiser's state from a checkpoint this run can resume, or one line saying why not."""
    absent = [k for k in RESUME_KEYS if k not in state]
    if absent:
        raise InputError(path, f"checkpoint without {', '.join(absent)}: not one this trainer can resume")
    try:
        missing, unexpected = core.load_state_dict(state["model"], strict=False)
        wrong = unexpected + [k for k in missing if not k.startswith("maskrcnn.")]
        if wrong:
            raise RuntimeError(f"weights {', '.join(wrong[:3])} do not fit")
        optimizer.load_state_dict(state["optimizer"])
    except (RuntimeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0][:200]
        raise InputError(path, f"checkpoint of another model config than this run's ({first})") from None


def cut_logs(run_dir: str, step: int, val_history: list[dict]) -> None:
    """metrics.jsonl back to the steps up to the loaded checkpoint's `step` (a killed run may have logged past it,
    its last line maybe half written), val.jsonl to the validations the checkpoint holds: the run then
    appends what follows, and no line stands twice."""
    metrics = os.path.join(run_dir, "metrics.jsonl")
    if os.path.exists(metrics):
        kept = [line for line, record in records.jsonl_lines(metrics) if record.get("step", step + 1) <= step]
        durable.write_text(metrics, "".join(kept))
    val = os.path.join(run_dir, "val.jsonl")
    if os.path.exists(val):
        durable.write_text(val, "".join(json.dumps(r) + "\n" for r in val_history))


def remove_stale_temps(folder: str) -> None:
    """Temp files a killed write left (core/durable.py's names, and the `last.pt.tmp` of older versions);
    a temp of a process still alive is its write in progress and stays."""
    for name in os.listdir(folder):
        if name.endswith(".pt.tmp") or durable.stale_temp(name):
            os.remove(os.path.join(folder, name))


def _full_disk(exc: BaseException, folder: str) -> str | None:
    """The one line for a checkpoint write that failed on a full disk (torch says only "enforce fail at
    inline_container.cc"), or None for any other failure."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        pass
    elif not isinstance(exc, (OSError, RuntimeError)) or shutil.disk_usage(folder).free > FULL_BELOW:
        return None
    return (f"no space left on the device ({shutil.disk_usage(folder).free / 1e6:.1f} MB free) for this checkpoint; "
            "the previous one is kept: free some space and resume")
