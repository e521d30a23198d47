"""A batch on its way into the network: its padding rows dropped, its tensors contiguous on the device."""
from __future__ import annotations

import torch


def to_device(batch: dict, device: torch.device) -> dict:
    """The batch's tensors on `device`, contiguous (its other values as they are)."""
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
