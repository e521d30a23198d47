"""Batches in shared buffers that the workers fill and the trainer hands back (docs/STREAM.md, "Batch buffers").

A DataLoader worker normally collates every batch into a fresh shared-memory segment: allocating it and
first-touching its pages cost ~3.7 ms a batch of 8 640x192 triplets, and the trainer fetches each of the
batch's five storages' file descriptors from the worker over a socket (benchmarks/RESULTS.md, "Where a batch's
time goes"). Here the trainer's process allocates a few frame buffers per worker once, before the workers
start; they travel to the workers with the dataset. A worker fills a free buffer and sends only its number and
the small arrays (K, inv_K, index, pad: pickled by value); the trainer's batch is a view of its own mapping.

A buffer is free again once nothing in the trainer's process uses its storage any more: the trainer dropped
the batch and every view of it. That is the storage's reference count (one for the pool's own tensor, one for
its storage object), read before each batch is handed out; a pinned copy (pin_memory) frees it at once. So a
batch the trainer holds is never overwritten, whatever it does with it (views, `.to(device, non_blocking=True)`
from pageable memory returns once the source was read). When every buffer of a worker is held, the worker
collates into a fresh segment as the DataLoader would.

Each buffer's state is one int32 in shared memory: 0 free, g > 0 claimed by a worker during iteration g, -1 handed
to the trainer. Only a worker turns 0 into g and only the trainer turns a non-zero state into -1 or 0, so no
state is written by two processes at once. A new iteration drains the old one's batches in flight (the
DataLoader's reset); their buffers, claimed in an earlier iteration and never handed out, are freed then.
"""
from __future__ import annotations

import functools
import os
import shutil

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from ...core.errors import InputError

FREE, HANDED = 0, -1
SHM = "/dev/shm"  # where torch's shared tensors live on Linux (shm_open); Docker gives a container 64 MB of it


def storage_users(storage: torch.UntypedStorage) -> int | None:
    """The reference count of a storage's C++ object, read through torch's private `_storage_Use_Count`: the one
    private torch call of the pool. None where this torch lacks it (docs/STREAM.md, "Private APIs")."""
    count = getattr(torch._C, "_storage_Use_Count", None)
    handle = getattr(storage, "_cdata", None)
    return None if count is None or handle is None else int(count(handle))


def _users(storage: torch.UntypedStorage) -> int:
    users = storage_users(storage)
    if users is None:  # loader() builds a pool only where available()
        raise RuntimeError("batch buffers need torch's storage reference count: see pool.available()")
    return users


@functools.cache
def available() -> bool:
    """Whether the pool can tell a held buffer from a free one on this torch: `storage_users` answers, and a
    view of a tensor counts as a user while it lives. Where not, loader() collates as the DataLoader does."""
    tensor = torch.empty(4, dtype=torch.uint8)
    storage = tensor.untyped_storage()
    base = storage_users(storage)
    if base is None:
        return False
    view = tensor[1:]
    held = storage_users(storage)
    del view
    return held is not None and held > base and storage_users(storage) == base


def keep(message):
    """The DataLoader's collate_fn for pooled batches: a worker's message goes to the trainer as it is."""
    return message


def check_shared_memory(buffers: int, batch: int, size: tuple[int, int], path: str = SHM) -> None:
    """Refuse, in one line, batch buffers that `path` cannot hold: `buffers` (B, 3, 3, H, W) uint8 batches for
    each training process on the node (torchrun's LOCAL_WORLD_SIZE). Past its size a worker's write is a bus
    error in the middle of a run, not an error; so this is said before any work."""
    if not os.path.isdir(path):
        return  # no /dev/shm: not Linux, where shared memory has no such fixed size
    W, H = size
    ranks = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    need = ranks * buffers * batch * 3 * 3 * H * W
    free = free_bytes(path)
    if need > free:
        ranks_text = f" x {ranks} processes" if ranks > 1 else ""
        raise InputError(path, f"{free / 2**20:.0f} MiB free, the loader's batches need {need / 2**20:.0f} MiB "
                               f"({buffers} buffers of batch {batch} at {W}x{H}{ranks_text}): run the container "
                               f"with --ipc=host or --shm-size={_shm_size(need)}, or fewer --workers or a smaller "
                               f"--batch-size")


def free_bytes(path: str) -> int:
    return shutil.disk_usage(path).free


def _shm_size(need: int) -> str:
    """Docker's --shm-size for `need` bytes and the rest of the system's use: the next power of two GiB above 1.5x."""
    gib = 1
    while gib * 2**30 < 1.5 * need:
        gib *= 2
    return f"{gib}g"


class BatchPool:
    """`slots` frame buffers (batch, 3, 3, H, W) uint8 per worker, and their states, in shared memory."""

    def __init__(self, workers: int, slots: int, batch: int, size: tuple[int, int]):
        W, H = size
        self.shape = (batch, 3, 3, H, W)
        self.buffers = [[torch.empty(self.shape, dtype=torch.uint8).share_memory_() for _ in range(slots)]
                        for _ in range(workers)]
        self.state = torch.zeros((workers, slots), dtype=torch.int32).share_memory_()
        self.iteration = torch.zeros(1, dtype=torch.int64).share_memory_()
        self._local()

    def _local(self) -> None:
        # The storage objects stay referenced here, so a buffer nobody else uses has a constant count.
        self.storages = [[b.untyped_storage() for b in row] for row in self.buffers]
        self.base = [[_users(s) for s in row] for row in self.storages]
        self.handed: set[tuple[int, int]] = set()
        self.fallbacks = 0  # batches collated into a fresh segment (every buffer held): for benchmarks

    def __getstate__(self) -> dict:
        return {"shape": self.shape, "buffers": self.buffers, "state": self.state, "iteration": self.iteration}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._local()

    # --- in a worker -------------------------------------------------------------------------------------------
    def claim(self, worker: int, iteration: int) -> tuple[int | None, torch.Tensor]:
        """(slot, its buffer) of a free buffer of this worker, claimed; (None, a fresh shared tensor) if none."""
        row = self.state[worker]
        free = (row == FREE).nonzero()
        if len(free):
            k = int(free[0])
            row[k] = iteration
            return k, self.buffers[worker][k]
        return None, torch.empty(self.shape, dtype=torch.uint8).share_memory_()

    # --- in the trainer's process --------------------------------------------------------------------------------
    def begin(self) -> None:
        """Before a new iteration: its workers claim with the next iteration number."""
        self.iteration += 1

    def sweep(self) -> None:
        """After the DataLoader's reset: buffers of batches of earlier iterations that were drained unseen."""
        row = self.state
        lost = (row > 0) & (row < int(self.iteration))
        row[lost] = FREE

    def release(self) -> None:
        """Free every handed-out buffer whose storage nothing but the pool uses any more."""
        for w, k in list(self.handed):
            if _users(self.storages[w][k]) <= self.base[w][k]:
                self.state[w, k] = FREE
                self.handed.discard((w, k))

    def batch(self, message: dict, pin: bool) -> dict:
        """The trainer's batch dict from a worker's message."""
        n, w, k = message["n"], message["worker"], message["slot"]
        frames = (message["frames"] if k is None else self.buffers[w][k])[:n]
        self.fallbacks += k is None
        out = {"frames": frames, **{key: torch.from_numpy(message[key]) for key in ("K", "inv_K", "index", "pad")}}
        if pin:
            out = {key: v.pin_memory() for key, v in out.items()}
        if k is not None:
            if pin:  # a pinned copy: the buffer is free as soon as it is made
                self.state[w, k] = FREE
            else:
                self.state[w, k] = HANDED
                self.handed.add((w, k))
        return out


class Batches(IterableDataset):
    """What a pooled DataLoader's workers iterate: the stream's batches, filled into the pool's buffers."""

    def __init__(self, stream, pool: BatchPool):
        super().__init__()
        self.stream, self.pool = stream, pool

    def __len__(self) -> int:
        return -(-len(self.stream) // self.stream.batch_size)

    def __iter__(self):
        info = get_worker_info()
        if info is None:
            raise RuntimeError("pooled batches are made in DataLoader workers")
        yield from self.stream._iter_batches(info.id, info.num_workers, self.pool, int(self.pool.iteration))


class _Iterator:
    def __init__(self, it, pool: BatchPool):
        self.it, self.pool = it, pool

    def __iter__(self):
        return self

    def __len__(self) -> int:
        return len(self.it)

    def __next__(self) -> dict:
        self.pool.release()
        return self.pool.batch(next(self.it), self.it._pin_memory)


class PooledLoader(torch.utils.data.DataLoader):
    """A DataLoader over `Batches` whose iterators turn the workers' messages into batches (`BatchPool.batch`)."""

    def __init__(self, dataset: Batches, **kwargs):
        super().__init__(dataset, batch_size=None, collate_fn=keep, **kwargs)

    def __iter__(self) -> _Iterator:
        pool = self.dataset.pool
        pool.release()
        pool.begin()
        it = super().__iter__()
        pool.sweep()
        return _Iterator(it, pool)
