"""A training run's folder, named once: `train` writes it; `--resume`, eval and infer read it.

Here in core/, not in model/, because infer's plan and the eval table read a run before (or without)
importing torch.
"""
from __future__ import annotations

import os
from pathlib import Path

RUN_FILE = "run.json"  # the mix paths and the training configuration (pipeline/cli/training.py)
CHECKPOINTS = "checkpoints"  # the checkpoint files (model/train.py)
LAST = "last.pt"  # the newest checkpoint, rewritten at every save; the others are epoch_NNN.pt


def run_file(run: str | os.PathLike) -> Path:
    """The run.json of run folder `run`."""
    return Path(run) / RUN_FILE


def last_checkpoint(run: str | os.PathLike) -> Path:
    """RUN/checkpoints/last.pt, the checkpoint every save rewrites."""
    return Path(run) / CHECKPOINTS / LAST


def run_of(checkpoint: str | os.PathLike) -> Path:
    """The run folder a checkpoint file sits in, where it sits in one (RUN/checkpoints/NAME.pt)."""
    return Path(checkpoint).parent.parent
