"""The validation at an epoch's end: the mean losses over the validation batches, and the depth panels that
epoch_XXX.png shows (model/records.py draws them)."""
from __future__ import annotations

import itertools
from typing import Callable, Iterable, Optional

import numpy as np
import torch

from . import records
from .batches import drop_padding, to_device

# (batch on the device, loss weight) -> (losses, network outputs): the trainer's own step, with its own noise
LossesOf = Callable[[dict, float], tuple[dict[str, torch.Tensor], dict]]
MEANS = ("loss", "photometric")  # the losses val.jsonl holds


def losses_and_panels(batches: Iterable[dict], count: int, images: int, device: torch.device,
                      losses_of: LossesOf) -> tuple[Optional[dict[str, float]], list[np.ndarray]]:
    """The mean of MEANS over the first `count` batches (None where there was none) and up to `images`
    (centre frame, disparity) panels from the first of them."""
    panels: list[np.ndarray] = []
    sums, seen = dict.fromkeys(MEANS, 0.0), 0
    for batch in itertools.islice(batches, count):
        batch, weight = drop_padding(batch)
        batch = to_device(batch, device)
        losses, out = losses_of(batch, weight)
        for k in sums:
            sums[k] += float(losses[k])
        seen += 1
        if len(panels) < images:
            disp = out["disp"][0]
            for i in range(min(disp.shape[0], images - len(panels))):
                panels.append(records.depth_panel(batch["frames"][i, 1], disp[i, 0]))
    return ({k: v / seen for k, v in sums.items()} if seen else None), panels
