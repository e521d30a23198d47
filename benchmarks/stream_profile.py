"""Where a batch of the stream's time goes: a worker's per-batch work stage by stage, and the trainer's side.

    python benchmarks/stream_profile.py --work DIR [--batch 8] [--epochs 2] [--workers 2] [--cprofile]

DIR holds benchmarks/peers.py's mix (made there if absent: 320 rendered 640x192 triplets). Part 1 runs a worker's
work in this process, one stage at a time, over the epoch's rows in batches (augmentation on), with
time.perf_counter around each stage: the ranged read, the CRC32C, the decode (the mix codec), the copy into the frame
buffer, the augmentation, the sample dict, the collation into a fresh shared-memory batch (its allocation, then
the stack that first-touches it; and the same stack into a batch buffer already touched, for the difference),
and the pickling a worker's queue does (ForkingPickler: each tensor's storage is shared by file descriptor).
Part 2 runs the loader as a trainer does (`TripletStream.loader`, workers that live across epochs) and counts
the trainer process's own CPU per batch over the later epochs (the receive: unpickling, each storage's file
descriptor fetched from the worker, mmap, the tensors rebuilt); --cprofile prints its top functions.
Nothing here goes into the product: the stages are re-enacted with the product's own functions.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def worker_stages(mix: Path, batch: int, epochs: int) -> dict[str, float]:
    """ms per triplet of each stage of a worker's work, summed over `epochs` epochs of the whole mix."""
    import torch
    from multiprocessing.reduction import ForkingPickler

    from simvodis_data.pipeline.storage import shards
    from simvodis_data.pipeline.stream import augment as augmentation
    from simvodis_data.pipeline.stream.loader import TripletStream, epoch_order

    ds = TripletStream(mix, shuffle=True, seed=0, augment=True, batch_size=batch)
    next(iter(ds))  # opens the reader, reads the shard indexes
    reader = ds._reader
    native = reader.rows.native
    lay = native.lay
    T: dict[str, float] = {}
    clock = time.perf_counter

    def add(key, t0):
        t = clock()
        T[key] = T.get(key, 0.0) + t - t0
        return t

    n = 0
    touched = None
    for epoch in range(epochs):
        order = epoch_order(ds.triplets, ds.shard_triplets, 0, epoch)
        for b in range(0, len(order), batch):
            samples = []
            for row in order[b:b + batch]:
                row = int(row)
                t = clock()
                shard, offset, nbytes = native._where(row)
                data = native._read_ranges(shard, [(offset, nbytes)])[0]
                t = add("read (pread)", t)
                view = memoryview(data)
                ok = shards.crc(view[:-4]) == data[-4:]
                t = add("CRC32C", t)
                raw = lay.compressor.decode(view[:-4])
                t = add("decode (the mix codec: Blosc zstd-1, bitshuffle)", t)
                out = np.empty(lay.chunk_shape, lay.dtype)
                out.reshape(-1)[:] = np.frombuffer(raw, np.uint8)
                t = add("copy into frame buffer", t)
                assert ok
                K = reader._K(row)
                frames, K = augmentation.apply(out, K, augmentation.draw(0, epoch, row))
                t = add("augment", t)
                samples.append(_sample(row, frames, K))
                add("sample dict (K, inv_K, tensors)", t)
                n += 1
            t = clock()
            frames = [s["frames"] for s in samples]
            numel = sum(x.numel() for x in frames)
            storage = frames[0]._typed_storage()._new_shared(numel, device=frames[0].device)
            out = frames[0].new(storage).resize_(len(frames), *frames[0].shape)
            t = add("collate: shared-memory batch allocation", t)
            torch.stack(frames, 0, out=out)
            t = add("collate: stack into it (first touch)", t)
            if touched is None or touched.shape != out.shape:
                touched = torch.empty_like(out).share_memory_()
                touched.fill_(0)
            t = clock()
            torch.stack(frames, 0, out=touched)
            T["(stack into a touched buffer)"] = T.get("(stack into a touched buffer)", 0.0) + clock() - t
            t = clock()
            small = {k: torch.stack([s[k] for s in samples]).share_memory_() for k in ("K", "inv_K", "index", "pad")}
            t = add("collate: K, inv_K, index, pad (4 more shared tensors)", t)
            ForkingPickler.dumps({"frames": out, **small})
            add("pickle for the queue (5 storages by fd)", t)
    return {k: 1e3 * v / n for k, v in T.items()}


def pooled_stages(mix: Path, batch: int, epochs: int) -> dict[str, float]:
    """ms per triplet of the pooled path (TripletStream._iter_batches): decode straight into a reused buffer,
    augment in place, channels first into a batch buffer (cv2.split into its planes), K and inv_K a batch."""
    import cv2

    from simvodis_data.pipeline.stream import augment as augmentation
    from simvodis_data.pipeline.stream.loader import TripletStream, epoch_order

    ds = TripletStream(mix, shuffle=True, seed=0, augment=True, batch_size=batch)
    next(iter(ds))
    W, H = ds.size
    scratch = np.empty((batch, 3, H, W, 3), np.uint8)
    slot = np.empty((batch, 3, 3, H, W), np.uint8)
    T: dict[str, float] = {}
    clock = time.perf_counter
    n = 0
    for epoch in range(epochs):
        order = epoch_order(ds.triplets, ds.shard_triplets, 0, epoch)
        for b in range(0, len(order), batch):
            block = order[b:b + batch]
            t = clock()
            Ks = np.stack(ds._reader.read_into(block, scratch[:len(block)]))
            t1 = clock()
            T["read + CRC32C + decode into a reused buffer"] = T.get("read + CRC32C + decode into a reused buffer", 0) + t1 - t
            for j, row in enumerate(block):
                Ks[j] = augmentation.apply_inplace(scratch[j], Ks[j], augmentation.draw(0, epoch, int(row)))
            t2 = clock()
            T["augment in place"] = T.get("augment in place", 0) + t2 - t1
            for j in range(len(block)):
                for f in range(3):
                    cv2.split(scratch[j, f], [slot[j, f, 0], slot[j, f, 1], slot[j, f, 2]])
            t3 = clock()
            T["channels first into the batch buffer"] = T.get("channels first into the batch buffer", 0) + t3 - t2
            K = Ks.astype(np.float32)
            np.linalg.inv(K.astype(np.float64)).astype(np.float32)
            T["K, inv_K of the batch"] = T.get("K, inv_K of the batch", 0) + clock() - t3
            n += len(block)
    return {k: 1e3 * v / n for k, v in T.items()}


def _sample(row, frames, K):
    import torch

    K = K.astype(np.float32)
    return {"frames": torch.from_numpy(frames).permute(0, 3, 1, 2), "K": torch.from_numpy(K),
            "inv_K": torch.from_numpy(np.linalg.inv(K.astype(np.float64)).astype(np.float32)),
            "index": torch.tensor(row, dtype=torch.int64), "pad": torch.tensor(False)}


def trainer_side(mix: Path, batch: int, epochs: int, workers: int, profile: bool) -> dict:
    """The trainer process's CPU ms per batch over the later epochs (workers already up), and its wall time."""
    from simvodis_data.pipeline.stream.loader import TripletStream

    ds = TripletStream(mix, shuffle=True, seed=0, augment=True, batch_size=batch)
    loader = ds.loader(num_workers=workers)
    prof = cProfile.Profile() if profile else None
    cpu = wall = 0.0
    batches = triplets = 0
    try:
        for epoch in range(epochs):
            ds.set_epoch(epoch)
            it = iter(loader)
            first = next(it)
            c0, w0 = time.process_time(), time.perf_counter()
            if epoch and prof:
                prof.enable()
            for b in it:
                if epoch:
                    batches += 1
                    triplets += len(b["index"])
            if prof:
                prof.disable()
            if epoch:
                cpu += time.process_time() - c0
                wall += time.perf_counter() - w0
            del first
    finally:
        ds.close()
    out = {"main_cpu_ms_per_batch": 1e3 * cpu / max(batches, 1), "steady_rate": triplets / max(wall, 1e-9)}
    if prof:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(14)
        out["profile"] = s.getvalue()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", required=True)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--cprofile", action="store_true")
    p.add_argument("--skip-trainer", action="store_true")
    args = p.parse_args(argv)
    work = Path(args.work)
    mix = work / "mix"
    if not (mix / "mix.json").exists():
        from benchmarks.peers import make_mix

        make_mix(work, 320, 12)
    load = loadavg()
    stages = worker_stages(mix, args.batch, args.epochs)
    print(f"worker's work, ms per triplet (batch {args.batch}, {args.epochs} epochs, load at start {load}):")
    for k, v in stages.items():
        print(f"  {k:55s} {v:6.3f}")
    print(f"  {'total (without the parenthesised line)':55s} "
          f"{sum(v for k, v in stages.items() if not k.startswith('(')):6.3f}")
    pooled = pooled_stages(mix, args.batch, args.epochs)
    print("the pooled worker's work, ms per triplet:")
    for k, v in pooled.items():
        print(f"  {k:55s} {v:6.3f}")
    print(f"  {'total':55s} {sum(pooled.values()):6.3f}")
    if not args.skip_trainer:
        load = loadavg()
        t = trainer_side(mix, args.batch, args.epochs + 1, args.workers, args.cprofile)
        print(f"trainer process: {t['main_cpu_ms_per_batch']:.2f} CPU ms per batch of {args.batch} "
              f"({t['main_cpu_ms_per_batch'] / args.batch:.3f} ms a triplet), steady rate {t['steady_rate']:.0f}/s, "
              f"load at start {load}, now {loadavg()}")
        if "profile" in t:
            print(t["profile"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
