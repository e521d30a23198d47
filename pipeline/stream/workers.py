"""DataLoader workers that live across epochs (docs/STREAM.md, "Workers that live across epochs").

A persistent DataLoader worker keeps the copy of the dataset it was started with, so it cannot see the trainer's
`set_epoch` / `load_state_dict`. The handshake is two integers in shared memory, (epoch, start), that the
trainer's copy writes and every worker copy reads when it begins an iteration: the DataLoader's own resume
message (sent on each new `iter(loader)`, after the trainer's calls) orders the two, so a worker always starts
the epoch the trainer set, from the position the trainer loaded, and keeps its open store, its imports and its
K cache.

The workers are forked from a forkserver that has imported torch, cv2, zarr and the stream once
(`worker_context`): a worker starts without importing anything, and shares those modules' pages with the server.
The server is a fresh interpreter that never opens a store or runs cv2, so it is safe where `fork` from the
trainer is not. `simvodis-data train` starts it before it imports torch itself, so the two imports overlap
(this module imports no torch for that reason).
"""
from __future__ import annotations

import multiprocessing
import multiprocessing.forkserver
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

# what the forkserver imports before it forks the first worker
PRELOAD = ["torch", "cv2", "zarr", "simvodis_data.pipeline.stream.loader"]


def worker_context() -> multiprocessing.context.BaseContext:
    """The context `TripletStream.loader()` starts its workers with: the forkserver preloading PRELOAD, started
    now if it is not running yet (call it first thing to overlap its imports with the caller's); spawn where the
    platform has no forkserver."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)  # no effect once the server runs
    multiprocessing.forkserver.ensure_running()
    return ctx


class EpochHandshake:
    """(epoch, start) in a shared-memory tensor: it travels to spawned and forked workers as the same pages."""

    def __init__(self) -> None:
        import torch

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
