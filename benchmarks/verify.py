"""`verify` throughput on an ingested store against the floor: plain sha256 of the same shard files' bytes, read
with no framework (os.read + hashlib). A second reference is the work verify cannot avoid, since the checksums
ingest.json records are over the raw frames: read + Blosc decode (numcodecs) + sha256 of the raw bytes.

    python benchmarks/verify.py [--frames 400] [--repeat 3]

Files are read from the page cache (each measurement is preceded by one read of everything), so the figures are
CPU rates, not disk rates.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tempfile
import timeit
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def shard_files(store: Path) -> list[Path]:
    return sorted(p for p in (store / "store.zarr").rglob("*") if p.is_file() and p.name != "zarr.json")


def floor_sha256(files: list[Path]) -> int:
    n = 0
    for path in files:
        with open(path, "rb", buffering=0) as f:
            data = f.read()
        hashlib.sha256(data).hexdigest()
        n += len(data)
    return n


def floor_decode(files: list[Path]) -> None:
    """Each chunk of each shard Blosc-decoded (the index read from the shard's end) and its raw bytes hashed."""
    import numcodecs
    import numpy as np

    blosc = numcodecs.Blosc()
    for path in files:
        data = path.read_bytes()
        chunks = 32  # every array of a store: shards.STORE_SHARD chunks a shard
        index = np.frombuffer(data[-(chunks * 16 + 4):-4], "<u8").reshape(chunks, 2)
        h = hashlib.sha256()
        for offset, nbytes in index:
            if offset != np.iinfo(np.uint64).max:
                h.update(blosc.decode(data[int(offset):int(offset + nbytes) - 4]))
        h.hexdigest()


def best(fn, repeat: int) -> float:
    """Fastest of `repeat` runs: the machine is shared, the minimum is the least disturbed."""
    return min(timeit.repeat(fn, number=1, repeat=repeat))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    from simvodis_data.pipeline.ingest.run import IngestOptions, ingest
    from simvodis_data.pipeline.fixtures.tum import write_tum
    from simvodis_data.pipeline.storage.verify import verify

    with tempfile.TemporaryDirectory() as tmp:
        raw = write_tum(Path(tmp) / "raw", frames=args.frames, freiburg=1, name="bench")
        ingest("tum", [raw], Path(tmp) / "data", IngestOptions(triplet_dt=0.1), progress=False)
        store = Path(tmp) / "data" / "tum"
        files = shard_files(store)
        size = floor_sha256(files)  # also warms the page cache
        print(f"load average {os.getloadavg()[0]:.1f}; {len(files)} shard files, {size / 1e6:.1f} MB, "
              f"{args.frames} frames 640x192 (rgb, depth, timestamp, pose)")
        report = verify(str(store), progress=False)
        assert report.ok, report.problems
        t_floor = best(lambda: floor_sha256(files), args.repeat)
        t_decode = best(lambda: floor_decode(files), args.repeat)
        t_verify = best(lambda: verify(str(store), progress=False), args.repeat)
        mb = size / 1e6
        print("| what | seconds | MB/s of shard files | ratio to the floor |")
        print("| --- | ---: | ---: | ---: |")
        for what, t in (("floor: sha256 of the file bytes (os.read + hashlib)", t_floor),
                        ("read + Blosc decode + sha256 of the raw frames (numcodecs + hashlib)", t_decode),
                        ("`verify` (checks every chunk's CRC32C and the index too)", t_verify)):
            print(f"| {what} | {t:.3f} | {mb / t:.0f} | {t_floor / t:.2f} |")
        print(f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
