"""DataLoader workers that live across epochs (docs/STREAM.md, "Workers that live across epochs").

A persistent DataLoader worker keeps the copy of the dataset it was started with, so it cannot see the trainer's
`set_epoch` / `load_state_dict`. The handshake is two integers in shared memory, (epoch, start), that the
trainer's copy writes and every worker copy reads when it begins an iteration: the DataLoader's own resume
message (sent on each new `iter(loader)`, after the trainer's calls) orders the two, so a worker always starts
the epoch the trainer set, from the position the trainer loaded, and keeps its open store, its imports and its
K cache.
"""
from __future__ import annotations

import multiprocessing

import torch


class EpochHandshake:
    """(epoch, start) in a shared-memory tensor: it travels to spawned and forked workers as the same pages."""

    def __init__(self) -> None:
        self._t = torch.zeros(2, dtype=torch.int64).share_memory_()

    def publish(self, epoch: int, start: int) -> None:
        self._t[0], self._t[1] = epoch, start

    def read(self) -> tuple[int, int]:
        epoch, start = self._t.tolist()
        return int(epoch), int(start)


def loader_key(num_workers: int, kwargs: dict) -> str:
    """Equal for equal DataLoader arguments (the same callables and contexts by identity), so that a trainer
    calling `stream.loader(...)` every epoch gets the DataLoader whose workers are already running."""
    return repr((num_workers, sorted((k, v if isinstance(v, (int, float, str, bool, type(None))) else id(v))
                                     for k, v in kwargs.items())))


def shutdown(loader: torch.utils.data.DataLoader | None) -> None:
    """Stop a DataLoader's persistent workers now rather than when the garbage collector finds them."""
    it = getattr(loader, "_iterator", None)
    if it is not None and hasattr(it, "_shutdown_workers"):
        it._shutdown_workers()
        loader._iterator = None


def forkserver_context(preload: list[str]) -> multiprocessing.context.BaseContext:
    """A forkserver context whose server imports `preload` once: fresh workers per epoch that skip the imports
    (measured against persistent workers in benchmarks/peers.py)."""
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(preload)
    return ctx
