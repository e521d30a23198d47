"""ScanNet .sens ingest against its floor, with depth and with `--depth none`, and its peak memory.

Writes a .sens of full-size frames (1296x968 JPEG colour, 640x480 zlib depth) by repeating the encoded bytes of
a few rendered frames (rendering thousands would take hours; the reader cannot tell), and links it as three
scenes for a longer run. In the same run:

- floor: the work no ingest can avoid, with the same number of threads and no framework: read each frame's
  blobs, decode the JPEG colour, inflate the zlib depth, and encode the stored frame (640x192 rgb and depth) with
  the store's own shard encoder (pipeline/storage/shards.py: Blosc LZ4 bitshuffle + CRC32C). `--depth none`'s floor
  leaves out the depth. Two floors: the issue's, which decodes the JPEG at full size, and the strict one, which
  decodes it at the reduced scale ingest itself uses for a 640x192 store (1/2: libjpeg's DCT scaling).
- ours: `simvodis-data ingest scannet ... --workers W --scheduler threads --quiet` in a fresh process, its own
  wall time (start-up included) and peak RSS (os.wait4): one scene, then the three scenes in one call, and
  the marginal rate between the two (start-up cancelled: what a whole ScanNet of 1513 scenes runs at).
  Floors and ingest alternate `--repeat` times; the table keeps the best of each (this machine's speed moves by
  a fifth from minute to minute), and the repeats are printed above it.
- registration alone, CPU ms a frame: depth sampled once straight onto the stored grid (what ingest does for
  ScanNet's cameras, which share a centre), resampled onto the full colour grid, and the forward z-buffer used
  when the two cameras do not share a centre.

    python benchmarks/ingest_scannet.py [--frames 1500] [--workers 2] [--repeat 2] [--workdir /tmp]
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
from simvodis_data.adapters import scannet  # noqa: E402
from simvodis_data.adapters.depth import _project_depth, register_depth, resampling  # noqa: E402
from simvodis_data.adapters.images import REDUCED_COLOR, reduced_camera  # noqa: E402
from simvodis_data.pipeline.storage import shards, store  # noqa: E402
from simvodis_data.pipeline.ingest.normalize import Normalizer  # noqa: E402
from simvodis_data.pipeline.fixtures.hostile import measure_ingest  # noqa: E402
from simvodis_data.pipeline.fixtures.render import indoor_path  # noqa: E402
from simvodis_data.pipeline.fixtures.scannet import COLOR_SIZE, DEPTH_SIZE, K_COLOR, K_DEPTH, T0_US, encode_frame, render_frames, sens_frame, sens_header, write_sens  # noqa: E402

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


def floor_fps(sens: Path, encoded: list[tuple[bytes, bytes]], workers: int, with_depth: bool, work: Path,
              scale: int = 1) -> float:
    """Read blobs + JPEG decode (at 1/scale) + zlib inflate (+ nothing else) + the store's encode of stored-size
    frames."""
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
                cv2.imdecode(np.frombuffer(os.pread(fd, c_bytes, c_off), np.uint8), REDUCED_COLOR[scale])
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
    K_half, half = reduced_camera(K_COLOR, COLOR_SIZE, 2)
    stored = Normalizer(K_COLOR, COLOR_SIZE, None, STORED, "crop", reduce=2)
    affine = resampling(K_DEPTH, K_half)
    out = {}
    for name, run in (("sampled once onto the stored 640x192 grid (ScanNet's ingest)", lambda: stored.depth(raw, affine)),
                      ("resampling onto the 1296x968 colour pixels", lambda: register_depth(raw, K_DEPTH, K_COLOR, COLOR_SIZE)),
                      ("forward z-buffer (cameras apart)", lambda: _project_depth(raw, K_DEPTH, K_COLOR, COLOR_SIZE,
                                                                                         None, None, None))):
        run()
        t0, n = time.process_time(), 20
        for _ in range(n):
            run()
        out[name] = (time.process_time() - t0) / n * 1000
    return out


def ingest_run(scans: Path, depth: str, workers: int, out: Path) -> tuple[float, int]:
    """(seconds, peak RSS bytes) of one `simvodis-data ingest scannet` call in a fresh process."""
    run = measure_ingest(("scannet", str(scans), "--workers", str(workers), "--scheduler", "threads", "--depth", depth),
                         out, memory_limit=16 << 30)
    if run.code != 0:
        sys.exit(f"ingest failed: {run.stderr.strip()}")
    shutil.rmtree(out)
    return run.seconds, run.peak_rss


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1500)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=2, help="runs of each; the table keeps the best of each")
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()))
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="sens_bench_", dir=args.workdir))
    try:
        one, three = work / "one" / "scans", work / "three" / "scans"
        sens = one / "scene0000_00" / "scene0000_00.sens"
        encoded = write_big_sens(sens, args.frames)
        for k in range(3):  # the same bytes as three scenes: one file, hard-linked
            (three / f"scene000{k}_00").mkdir(parents=True)
            os.link(sens, three / f"scene000{k}_00" / f"scene000{k}_00.sens")
        print(f"{sens.stat().st_size / 2**30:.2f} GiB, {args.frames} frames; load average {os.getloadavg()[0]:.1f}; "
              f"{args.workers} workers (threads)", flush=True)
        for name, ms in registration_ms(encoded).items():
            print(f"registration, {name}: {ms:.1f} ms CPU a frame")
        print("| --depth | floor, full decode (f/s) | strict floor, 1/2 decode (f/s) | run | frames | seconds | "
              "ingest f/s | / floor | / strict floor | peak RSS MiB |\n| --- | ---: | ---: | --- | ---: | ---: | ---: | "
              "---: | ---: | ---: |", flush=True)
        for depth in ("registered", "none"):
            with_depth = depth == "registered"
            runs = []  # floor, strict floor and ingest alternate, so that each repeat sees the same machine
            for _ in range(args.repeat):
                runs.append((floor_fps(sens, encoded, args.workers, with_depth, work),
                             floor_fps(sens, encoded, args.workers, with_depth, work, scale=2),
                             *ingest_run(one / "scene0000_00", depth, args.workers, work / "data1"),
                             *ingest_run(three, depth, args.workers, work / "data3")))
            floor, strict = max(r[0] for r in runs), max(r[1] for r in runs)  # the best of the repeats, each
            t1, rss1 = min(r[2] for r in runs), max(r[3] for r in runs)
            t3, rss3 = min(r[4] for r in runs), max(r[5] for r in runs)
            print(f"{depth}: each repeat's floor, strict floor (f/s), one scene, three scenes (s): "
                  + "; ".join(f"{r[0]:.0f}, {r[1]:.0f}, {r[2]:.2f}, {r[4]:.2f}" for r in runs), flush=True)
            n = args.frames
            rows = [("one scene", n, t1, rss1), ("three scenes", 3 * n, t3, rss3),
                    ("marginal (three minus one)", 2 * n, t3 - t1, None)]
            for label, frames, seconds, rss in rows:
                rate = frames / seconds
                print(f"| {depth} | {floor:.0f} | {strict:.0f} | {label} | {frames} | {seconds:.2f} | {rate:.0f} | "
                      f"{rate / floor:.2f} | {rate / strict:.2f} | {'' if rss is None else f'{rss / 2**20:.0f}'} |",
                      flush=True)
        print(f"load average at the end {os.getloadavg()[0]:.1f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
