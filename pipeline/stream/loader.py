"""Stream the triplets of a mix (docs/FORMAT.md, "Mix folder") to a trainer: shuffled, sharded over ranks
and DataLoader workers, each row exactly once per epoch, resumable mid-epoch, elastic. Semantics in
docs/STREAM.md.

The epoch's order is one permutation of the rows that depends only on (seed, epoch): shards in a random
order, then the rows of every `shuffle_shards` consecutive shards shuffled together. Rank r of w takes the
global positions start + r, start + r + w, ...; a DataLoader worker takes blocks of `batch_size` of its rank's
positions in turn, so the loader hands out the rank's positions in order whatever the worker count. After n
samples on each rank the consumed positions are exactly [0, start + n * w): a resume, with any world size,
goes on from there.
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Iterator

import numpy as np
import torch
import zarr
from torch.utils.data import IterableDataset, get_worker_info

from . import augment as augmentation
from . import pool as batch_pool
from . import workers as stream_workers
from ..storage import checked, contents, location, shards, verify
from ..storage.mix_folder import mix_url, read_mix_json
from ...core.errors import InputError, UsageError

REMOTE_READ_THREADS = 8  # concurrent chunk reads per worker from an fsspec URL (one request per chunk)
# batch buffers per worker beyond the DataLoader's prefetch: the batch the trainer holds while it asks for the
# next, and one more, so that a trainer that keeps one batch never makes a worker collate a fresh one
POOL_SPARE_SLOTS = 2


class ShardError(InputError, OSError):
    """A mix shard that cannot be read: missing, truncated or failing its checksum. The message names it."""

    def __init__(self, message: str):
        super().__init__("", message)

    def __reduce__(self):
        return type(self), (self.message,)


def epoch_order(triplets: int, shard_triplets: int, seed: int, epoch: int, shuffle: bool = True,
                shuffle_shards: int = 4) -> np.ndarray:
    """Row at each global position of the epoch (a permutation of range(triplets)); no world size in it."""
    if not shuffle:
        return np.arange(triplets, dtype=np.int64)
    rng = np.random.default_rng([seed, epoch, 0x53545245])
    shards = rng.permutation(math.ceil(triplets / shard_triplets))
    out = []
    for i in range(0, len(shards), shuffle_shards):
        rows = np.concatenate([np.arange(s * shard_triplets, min((s + 1) * shard_triplets, triplets))
                               for s in shards[i:i + shuffle_shards]])
        out.append(rng.permutation(rows))
    return np.concatenate(out).astype(np.int64) if out else np.zeros(0, np.int64)


def rank_count(triplets: int, start: int, world_size: int, drop_last: bool) -> int:
    """Samples every rank yields from global position `start` to the end of the epoch."""
    left = max(triplets - start, 0)
    return left // world_size if drop_last else -(-left // world_size)


def worker_positions(triplets: int, start: int, rank: int, world_size: int, drop_last: bool,
                     worker: int = 0, num_workers: int = 1, batch_size: int = 1) -> np.ndarray:
    """Global positions one worker of one rank yields, in order. Positions >= `triplets` are padding."""
    local = np.arange(rank_count(triplets, start, world_size, drop_last), dtype=np.int64)
    mine = local[(local // batch_size) % num_workers == worker]
    return start + rank + mine * world_size


class TripletStream(IterableDataset):
    """The triplets of a mix as dicts: frames uint8 (3, 3, H, W) [prev, center, next], K and inv_K float32
    (3, 3), index int64 (row of manifest.parquet), pad bool (a repeat that equalizes the ranks: mask it).

    `batch_size` must be the DataLoader's when it has several workers, for state_dict(consumed=n) to be
    exact. Without `drop_last`, the ranks that are one sample short repeat a row flagged pad=True.
    """

    def __init__(self, path: str | os.PathLike, shuffle: bool = True, seed: int = 0, augment: bool = False,
                 rank: int | None = None, world_size: int | None = None, drop_last: bool = False,
                 batch_size: int = 1, shuffle_shards: int = 4, read_block: int = 8,
                 storage_options: dict | None = None):
        super().__init__()
        if rank is None or world_size is None:
            dist = torch.distributed.is_available() and torch.distributed.is_initialized()
            rank = rank if rank is not None else (torch.distributed.get_rank() if dist else 0)
            world_size = world_size if world_size is not None else (torch.distributed.get_world_size() if dist else 1)
        if not 0 <= rank < world_size:
            raise UsageError(f"rank {rank} is not in a world of {world_size}")
        if seed < 0 or batch_size < 1 or shuffle_shards < 1 or read_block < 1:
            raise UsageError("seed must be >= 0; batch_size, shuffle_shards and read_block >= 1")
        self.path = mix_url(path)
        self.storage_options = storage_options or {}
        self.info = read_mix_json(self.path, self.storage_options)
        # manifest.parquet and the zarr.json documents as the mix wrote them (a dtype edited in rgb/zarr.json
        # would stream other values); the shards carry their own CRC32C, checked as they are read
        contents.require(location.Folder(self.path, self.storage_options), contents.MIX, self.info)
        self.triplets = int(self.info["triplets"])
        self.shard_triplets = int(self.info["shard_triplets"])
        self.size = tuple(self.info["size"])  # W, H
        self.shuffle, self.seed, self.augment = shuffle, seed, augment
        self.rank, self.world_size, self.drop_last = rank, world_size, drop_last
        self.batch_size, self.shuffle_shards, self.read_block = batch_size, shuffle_shards, read_block
        self.epoch = 0
        self.start = 0  # global position this epoch resumes from
        self._yielded = 0  # samples yielded by the in-process iterator (num_workers=0)
        self._reader = None
        # persistent workers read (epoch, start) from here at each iteration (pipeline/stream/workers.py)
        self._handshake = stream_workers.EpochHandshake()
        self._loader, self._loader_key = None, None

    def __getstate__(self) -> dict:
        # Worker processes open the store themselves: zarr's event loop and thread pools do not cross processes.
        return {**self.__dict__, "_reader": None, "_loader": None}

    def __len__(self) -> int:
        return rank_count(self.triplets, self.start, self.world_size, self.drop_last)

    def set_epoch(self, epoch: int) -> None:
        """Start `epoch` from its beginning, unless it is the epoch a loaded state resumes."""
        if epoch != self.epoch:
            self.epoch, self.start, self._yielded = epoch, 0, 0
            self._handshake.publish(self.epoch, self.start)

    def state_dict(self, consumed: int | None = None) -> dict:
        """Where this epoch stands after each rank consumed `consumed` samples (default: what this process's
        own iterator yielded, right for num_workers=0). The same on every rank in step."""
        n = self._yielded if consumed is None else consumed
        if n < 0:
            raise UsageError(f"consumed must be >= 0, got {n}")
        n = min(n, len(self))
        position = min(self.start + n * self.world_size, self.triplets)
        return {"seed": self.seed, "epoch": self.epoch, "position": position, "triplets": self.triplets,
                "world_size": self.world_size}

    def load_state_dict(self, state: dict) -> None:
        """Resume: the next iteration yields the epoch's rows at positions >= state["position"], with the
        current world size (which may differ from the saved one)."""
        if state["seed"] != self.seed or state["triplets"] != self.triplets:
            raise UsageError(f"state is for seed {state['seed']} over {state['triplets']} triplets, this stream "
                             f"has seed {self.seed} over {self.triplets}")
        if not 0 <= state["position"] <= self.triplets:
            raise UsageError(f"state position {state['position']} outside 0..{self.triplets}")
        self.epoch, self.start, self._yielded = int(state["epoch"]), int(state["position"]), 0
        self._handshake.publish(self.epoch, self.start)

    def loader(self, num_workers: int = 0, **kwargs) -> torch.utils.data.DataLoader:
        """A DataLoader with this stream's batch size (which resuming relies on) and workers that live across
        epochs, forked from a forkserver that preloads torch and the stream (workers.worker_context), their batches
        in shared buffers (pool.py). Called again with the same arguments it returns the same DataLoader, so a
        trainer that asks for a loader every epoch reuses the running workers; `close()` stops them."""
        if num_workers:
            self.check_shared_memory(num_workers, kwargs.get("prefetch_factor"))
            kwargs.setdefault("multiprocessing_context", stream_workers.worker_context())
            kwargs.setdefault("persistent_workers", True)
        key = stream_workers.loader_key(num_workers, kwargs)
        if self._loader is None or key != self._loader_key:
            self.close()
            if num_workers:  # no worker may outlive a killed trainer (workers.Detached)
                kwargs["worker_init_fn"] = stream_workers.Detached(kwargs.get("worker_init_fn"))
            if self._pooled(num_workers, kwargs):
                # one iterator at a time (persistent workers): two worker sets would claim the same buffers
                pool = batch_pool.BatchPool(num_workers, (kwargs.get("prefetch_factor") or 2) + POOL_SPARE_SLOTS,
                                            self.batch_size, self.size)
                self._loader = batch_pool.PooledLoader(batch_pool.Batches(self, pool), num_workers=num_workers,
                                                       **kwargs)
            else:
                self._loader = torch.utils.data.DataLoader(self, batch_size=self.batch_size,
                                                           num_workers=num_workers, **kwargs)
            self._loader_key = key
        return self._loader

    def check_shared_memory(self, num_workers: int, prefetch_factor: int | None = None) -> None:
        """Refuse (InputError naming /dev/shm, one line) workers whose batches shared memory cannot hold: the
        pool's buffers and one fresh batch a worker (pool.py), before any worker starts."""
        if num_workers:
            per_worker = (prefetch_factor or 2) + POOL_SPARE_SLOTS + 1
            batch_pool.check_shared_memory(num_workers * per_worker, self.batch_size, self.size)

    @staticmethod
    def _pooled(num_workers: int, kwargs: dict) -> bool:
        """Whether loader() hands out batches from shared buffers (pipeline/stream/pool.py): with workers that
        live across epochs and the stream's own batching and collation."""
        own = {"batch_size", "collate_fn", "drop_last", "sampler", "batch_sampler"}
        return bool(num_workers) and kwargs.get("persistent_workers") and not own & set(kwargs) \
            and batch_pool.available()

    def close(self) -> None:
        """Stop the workers of the DataLoader `loader()` made (they also stop with this process)."""
        stream_workers.shutdown(self._loader)
        self._loader, self._loader_key = None, None

    def _positions(self, worker: int, num_workers: int) -> tuple[np.ndarray, np.ndarray]:
        """(rows, pad) for one worker, in yield order."""
        order = epoch_order(self.triplets, self.shard_triplets, self.seed, self.epoch, self.shuffle,
                            self.shuffle_shards)
        pos = worker_positions(self.triplets, self.start, self.rank, self.world_size, self.drop_last,
                               worker, num_workers, self.batch_size)
        pad = pos >= self.triplets
        # A padding position repeats the row of an earlier position of the epoch (there is at most one a rank).
        return order[pos % max(self.triplets, 1)], pad

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        if info is None:
            self._yielded = 0
            yield from self._iter_worker(0, 1, count=True)
        else:
            self._enter_worker()
            yield from self._iter_worker(info.id, info.num_workers)

    def _enter_worker(self) -> None:
        import cv2

        cv2.setNumThreads(1)  # the workers are the parallelism
        # A persistent worker's copy still holds the epoch it was started with: take the trainer's.
        self.epoch, self.start = self._handshake.read()

    def _open(self) -> None:
        # The store first: its arrays must hold what mix.json claims before the epoch's order is allocated.
        if self._reader is None or self._reader.pid != os.getpid():  # a forked worker opens its own too
            self._reader = _Reader(self.path, self.storage_options, self.shard_triplets, self.triplets, self.size,
                                   verify.mix_K_check(self.path, self.info, self.storage_options))

    def _iter_batches(self, worker: int, num_workers: int, pool: batch_pool.BatchPool,
                      iteration: int) -> Iterator[dict]:
        """One DataLoader worker's batches (the blocks of `batch_size` rows `_positions` gives it), each decoded,
        augmented in place and laid out channels first into a buffer of `pool`: pool.BatchPool.batch's message."""
        import cv2

        self._enter_worker()
        self._open()
        rows, pad = self._positions(worker, num_workers)
        B = self.batch_size
        scratch = np.empty((B, 3, self.size[1], self.size[0], 3), np.uint8)  # decoded, channels last
        for i in range(0, len(rows), B):
            block, n = rows[i:i + B], len(rows[i:i + B])
            Ks = self._reader.read_into(block, scratch[:n])
            Ks = np.stack(Ks)
            if self.augment:
                for j, row in enumerate(block):
                    Ks[j] = augmentation.apply_inplace(scratch[j], Ks[j], augmentation.draw(self.seed, self.epoch,
                                                                                            int(row)))
            slot, buffer = pool.claim(worker, iteration)
            planes = buffer.numpy()
            for j in range(n):
                for f in range(3):
                    cv2.split(scratch[j, f], [planes[j, f, 0], planes[j, f, 1], planes[j, f, 2]])
            K = Ks.astype(np.float32)
            yield {"worker": worker, "slot": slot, "n": n, "frames": None if slot is not None else buffer,
                   "K": K, "inv_K": np.linalg.inv(K.astype(np.float64)).astype(np.float32),
                   "index": block.astype(np.int64), "pad": pad[i:i + B].copy()}

    def _iter_worker(self, worker: int, num_workers: int, count: bool = False) -> Iterator[dict]:
        self._open()
        rows, pad = self._positions(worker, num_workers)
        for i in range(0, len(rows), self.read_block):
            block = rows[i:i + self.read_block]
            frames, Ks = self._reader.read(block)
            for row, f, K, p in zip(block, frames, Ks, pad[i:i + self.read_block]):
                sample = self._sample(int(row), f, K, bool(p))
                if count:  # counted when handed out, so state_dict() right after next() includes it
                    self._yielded += 1
                yield sample

    def _sample(self, row: int, frames: np.ndarray, K: np.ndarray, pad: bool) -> dict:
        if self.augment:
            frames, K = augmentation.apply(frames, K, augmentation.draw(self.seed, self.epoch, row))
        K = K.astype(np.float32)
        # Channels first as a view: the batch collation copies once anyway, so a transposing copy here is waste.
        return {"frames": torch.from_numpy(frames).permute(0, 3, 1, 2), "K": torch.from_numpy(K),
                "inv_K": torch.from_numpy(np.linalg.inv(K.astype(np.float64)).astype(np.float32)),
                "index": torch.tensor(row, dtype=torch.int64), "pad": torch.tensor(pad)}


class _Rows(checked.Reader):
    """triplets.zarr/rgb, read a row (three frames) at a time; a damaged shard is a ShardError."""

    unit = "row"

    def where(self) -> str:
        return ""

    def error(self, file: str, message: str) -> ShardError:
        return ShardError(f"{file}: {message}")


class _Reader:
    """One process's handle on triplets.zarr: chunk reads (threaded for URLs), shard checks, K cached per shard."""

    def __init__(self, path: str, storage_options: dict, shard_triplets: int, triplets: int,
                 size: tuple[int, int], K_check: verify.KCheck | None = None):
        root = location.join(path, "triplets.zarr")
        self.K_check = K_check  # each row's K against mix.json's record of its sequence's K
        group = zarr.open_group(root, mode="r", **location.zarr_options(root, storage_options))
        self.root, self.rgb, self.K = root, group["rgb"], group["K"]
        self.S = shard_triplets
        if self.rgb.shape[0] != triplets or self.rgb.shape[1] != 3 or self.K.shape != (triplets, 3, 3):
            raise UsageError(f"{root}: rgb {self.rgb.shape} / K {self.K.shape} do not hold {triplets} triplets")
        if tuple(self.rgb.shape[2:]) != (size[1], size[0], 3):
            raise UsageError(f"{root}/rgb: frames {self.rgb.shape[2:]} are not the {size[0]}x{size[1]} of mix.json")
        if self.rgb.shards is None or self.rgb.shards[0] != shard_triplets:
            raise UsageError(f"{root}/rgb: shards {self.rgb.shards} do not hold {shard_triplets} triplets each")
        # A mix Zarr wrote leaves out chunks equal to the fill value: those read as zeros, as Zarr reads them.
        self.rows = _Rows(location.join(root, "rgb"), storage_options, arr=self.rgb, allow_empty=True)
        self.pid = os.getpid()
        self.K_cache: dict[int, np.ndarray] = {}
        # Threads hide an object store's latency; on local files they only contend for the GIL.
        self.pool = ThreadPoolExecutor(REMOTE_READ_THREADS) if location.is_url(root) else None

    @property
    def layout(self) -> shards.Layout | None:
        return self.rows.layout

    def _row(self, row: int) -> np.ndarray:
        return self.rows.read_one(row)

    def _K(self, row: int) -> np.ndarray:
        shard = row // self.S
        if shard not in self.K_cache:
            if len(self.K_cache) >= 64:
                self.K_cache.clear()
            K_file = f"{self.root}/K/{shards.shard_key(self.K, shard)}"
            try:
                Ks = self.K[shard * self.S:(shard + 1) * self.S]
            except Exception as e:  # a chunk failing its CRC32C, or not decoding
                raise InputError(K_file, f"K of rows {shard * self.S}-{min((shard + 1) * self.S, self.K.shape[0]) - 1} "
                                         f"cannot be read ({type(e).__name__}: {' '.join(str(e).split())})") from None
            # a missing K chunk reads as zeros too: a real K has fx, fy > 0 and a last row (0, 0, 1)
            bad = ~(np.isfinite(Ks).all(axis=(1, 2)) & (Ks[:, 0, 0] > 0) & (Ks[:, 1, 1] > 0)
                    & (Ks[:, 2] == np.array([0, 0, 1], Ks.dtype)).all(axis=1))
            if bad.any():
                raise ShardError(f"{self.root}/K: row {shard * self.S + int(np.argmax(bad))} holds no valid K "
                                 f"(chunk {shard} missing or damaged), reading row {row}")
            if self.K_check is not None:
                self.K_check.check(shard * self.S, Ks, K_file)
            self.K_cache[shard] = Ks
        return self.K_cache[shard][row - shard * self.S]

    def read_into(self, rows: np.ndarray, out: np.ndarray) -> list[np.ndarray]:
        """Decode the frames of `rows` into out[i] (3, H, W, 3) each; their K."""
        rows = [int(r) for r in rows]
        if self.pool:
            for o, f in zip(out, self.pool.map(self._row, rows)):
                o[...] = f
        else:
            self.rows.read(rows, out)
        return [self._K(r) for r in rows]

    def read(self, rows: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Frames (3, H, W, 3) and K (3, 3) of each row."""
        rows = [int(r) for r in rows]
        frames = list(self.pool.map(self._row, rows)) if self.pool else [self._row(r) for r in rows]
        return frames, [self._K(r) for r in rows]
