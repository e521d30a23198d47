"""ScanNet .sens ingest against its floor, with depth and with `--depth none`, and its peak memory.

Writes a .sens of full-size frames (1296x968 JPEG colour, 640x480 zlib depth) by repeating the encoded bytes of
a few rendered frames (rendering thousands would take hours; the reader cannot tell). In the same run:

- floor: the work no ingest can avoid, with the same number of threads and no framework: read each frame's
  blobs, decode the JPEG colour, inflate the zlib depth, and encode the stored frame (640x192 rgb and depth) with
  the store's own shard encoder (pipeline/shards.py: Blosc LZ4 bitshuffle + CRC32C). `--depth none`'s floor
  leaves out the depth.
- ours: `simvodis-data ingest scannet ... --workers W --scheduler threads --quiet` in a fresh process, its own
  wall time (start-up included) and peak RSS (os.wait4).
- registration alone, CPU ms a frame: the resampling ScanNet's cameras take, and the forward z-buffer used when
  the two cameras do not share a centre.

    python benchmarks/ingest_scannet.py [--frames 1500] [--workers 2] [--workdir /tmp]
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import zarr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from simvodis_data.adapters import base, scannet  # noqa: E402
from simvodis_data.pipeline import shards, store  # noqa: E402
from simvodis_data.pipeline.scenegen.hostile import measure_ingest  # noqa: E402
from simvodis_data.pipeline.scenegen.render import indoor_path  # noqa: E402
from simvodis_data.pipeline.scenegen.scannet import (COLOR_SIZE, DEPTH_SIZE, K_COLOR, K_DEPTH, T0_US, encode_frame,  # noqa: E402
                                       render_frames, sens_frame, sens_header, write_sens)

STORED = (640, 192)


def write_big_sens(path: Path, count: int, distinct: int = 4) -> list[tuple[bytes, bytes]]:
    encoded = [encode_frame(rgb, depth) for _, rgb, depth in render_frames(distinct, COLOR_SIZE, DEPTH_SIZE)]

    def frames():
        for i in range(count):
            t = T0_US + round(i * 1e6 / 30)
            yield sens_frame(indoor_path([i / 30])[0], t, t, *encoded[i % distinct])

    write_sens(path, sens_header(K_COLOR, K_DEPTH, COLOR_SIZE, DEPTH_SIZE, count), frames())
    return encoded


def store_layouts(work: Path) -> dict[str, shards.Layout]:
    """The store's own layouts (codec chain, shard size) for a stored rgb and depth array."""
    root = zarr.open_group(str(work / "layout.zarr"), mode="w")
    group = store.create_sequence(root, "s", shards.STORE_SHARD, STORED, True, store.depth_scale("indoor"))
    return {name: shards.layout(group[name]) for name in ("rgb", "depth")}


def floor_fps(sens: Path, encoded: list[tuple[bytes, bytes]], workers: int, with_depth: bool, work: Path) -> float:
    """Read blobs + JPEG decode + zlib inflate (+ nothing else) + the store's encode of stored-size frames."""
    _, index, offsets = scannet.index_sens(sens)
    layouts = store_layouts(work)
    W, H = STORED
    # The stored frames to encode: what the store holds of each distinct frame (made before the clock starts).
    rgb_stored = [cv2.resize(cv2.imdecode(np.frombuffer(c, np.uint8), cv2.IMREAD_COLOR), STORED) for c, _ in encoded]
    depth_stored = [np.full((H, W), 5000, np.uint16) for _ in encoded]
    starts = list(range(0, len(offsets), shards.STORE_SHARD))

    def shard(start: int) -> int:
        fd = os.open(sens, os.O_RDONLY)
        rgb, dep = [], []
        try:
            for i in range(start, min(start + shards.STORE_SHARD, len(offsets))):
                c_off, c_bytes, d_bytes = int(offsets[i]), int(index["c_bytes"][i]), int(index["d_bytes"][i])
                cv2.imdecode(np.frombuffer(os.pread(fd, c_bytes, c_off), np.uint8), cv2.IMREAD_COLOR)
                rgb.append(rgb_stored[i % len(encoded)])
                if with_depth:
                    zlib.decompress(os.pread(fd, d_bytes, c_off + c_bytes))
                    dep.append(depth_stored[i % len(encoded)])
        finally:
            os.close(fd)
        n = len(shards.encode(layouts["rgb"], np.stack(rgb)))
        return n + (len(shards.encode(layouts["depth"], np.stack(dep))) if with_depth else 0)

    t0 = time.perf_counter()
    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(shard, starts))
    return len(offsets) / (time.perf_counter() - t0)


def registration_ms(encoded: list[tuple[bytes, bytes]]) -> dict[str, float]:
    """CPU ms a frame of registering one ScanNet depth frame onto the colour pixels, each way."""
    raw = np.frombuffer(zlib.decompress(encoded[1][1]), "<u2").reshape(DEPTH_SIZE[::-1]).astype(np.float32) / 1000
    out = {}
    for name, run in (("resampling (shared centre: ScanNet)", lambda: base.register_depth(raw, K_DEPTH, K_COLOR, COLOR_SIZE)),
                      ("forward z-buffer (cameras apart)", lambda: base._project_depth(raw, K_DEPTH, K_COLOR, COLOR_SIZE,
                                                                                         None, None, None))):
        run()
        t0, n = time.process_time(), 20
        for _ in range(n):
            run()
        out[name] = (time.process_time() - t0) / n * 1000
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1500)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()))
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="sens_bench_", dir=args.workdir))
    try:
        sens = work / "scans" / "scene0000_00" / "scene0000_00.sens"
        encoded = write_big_sens(sens, args.frames)
        print(f"{sens.stat().st_size / 2**30:.2f} GiB, {args.frames} frames; load average {os.getloadavg()[0]:.1f}; "
              f"{args.workers} workers (threads)", flush=True)
        for name, ms in registration_ms(encoded).items():
            print(f"registration, {name}: {ms:.1f} ms CPU a frame")
        for depth in ("registered", "none"):
            floor = floor_fps(sens, encoded, args.workers, depth == "registered", work)
            run = measure_ingest(("scannet", str(sens.parent), "--workers", str(args.workers), "--scheduler", "threads",
                                  "--depth", depth), work / f"data_{depth}", memory_limit=16 << 30)
            if run.code != 0:
                sys.exit(f"ingest failed: {run.stderr.strip()}")
            ours = args.frames / run.seconds
            print(f"--depth {depth}: floor {floor:.1f} frames/s, ingest {ours:.1f} frames/s "
                  f"({run.seconds:.1f} s, start-up included), ratio {ours / floor:.2f}, peak RSS "
                  f"{run.peak_rss / 2**20:.0f} MiB; load average {os.getloadavg()[0]:.1f}", flush=True)
            shutil.rmtree(work / f"data_{depth}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
