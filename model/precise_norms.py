"""Precise BatchNorm: every trainable BatchNorm's running statistics recomputed at the network's current weights.

The trainer calls it before each checkpoint and each validation, over the same batches every time
(`TrainConfig.norm_batches` of them), so that what is evaluated, saved and inferred uses statistics of its own
weights, not an average over the weights of earlier steps (benchmarks/RESULTS.md, Learning, round 4).
"""
from __future__ import annotations

import itertools
from typing import Callable, Iterable

import torch

from .batches import drop_padding, to_device
from .network import set_bn_momentum


@torch.no_grad()
def recompute(core: torch.nn.Module, batches: Callable[[], Iterable[dict]], count: int, device: torch.device,
              amp: bool, momentum: float) -> bool:
    """A plain average over the first `count` of `batches()` (train mode for the forward passes, no gradient),
    then `momentum` again for training; False, with nothing read, where there is nothing to recompute."""
    norms = [m for m in core.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if not count or not norms:
        return False
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # a cumulative average: every batch weighs the same
    was_training = core.training
    core.train()
    try:
        for batch in itertools.islice(batches(), count):
            batch, _ = drop_padding(batch)
            frames = to_device({"frames": batch["frames"]}, device)["frames"]
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                core(frames, detect=False)
    finally:
        set_bn_momentum(core, momentum)
        core.train(was_training)
    return True
