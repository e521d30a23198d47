"""Does a Dask ingest of many KITTI drives scale? Frames/s with 1 and 2 worker processes, and their ratio.

    python benchmarks/ingest_kitti.py [--drives 8] [--frames 256] [--rendered 64] [--tree DIR] [--repeats 2]

Builds (once, in --tree) a generated KITTI raw tree at the real 1242x375: --rendered frames of one drive are
rendered, tiled in time to --frames and the drive copied under the other names, two of them Eigen test drives
(so velodyne projection into depth_full is part of the work). Then ingests it with
IngestOptions(scheduler="processes", workers=1 and 2) at 640x192 and reports, per worker count, the best of
--repeats runs: end-to-end frames/s (including the local cluster's start) and frames/s once the cluster is up
(end-to-end minus the measured start of an idle cluster of that size).
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from simvodis_data.adapters import kitti
from simvodis_data.pipeline.cluster import dask_client
from simvodis_data.pipeline.ingest.run import IngestOptions, ingest
from simvodis_data.pipeline.fixtures.kitti import write_kitti_raw


def drive_names(count: int) -> list[str]:
    """Two Eigen test drives, then Eigen-Zhou training drives, all of 2011_09_26 (one calibration)."""
    test = sorted(d for d in kitti.eigen_test() if d.startswith("2011_09_26"))[:2]
    zhou = sorted({d for d, _ in kitti.eigen_zhou() if d.startswith("2011_09_26")})
    return (test + zhou)[:count]


def build_tree(tree: Path, drives: int, frames: int, rendered: int) -> list[str]:
    """`drives` drives of `frames` frames: `rendered` frames are rendered once, then tiled in time and copied."""
    names = drive_names(drives)
    date = tree / "2011_09_26"
    first = date / names[0]
    if not (first / "image_02" / "data" / f"{frames - 1:010d}.png").is_file():
        if not (first / "velodyne_points" / "data" / f"{rendered - 1:010d}.bin").is_file():
            shutil.rmtree(tree, ignore_errors=True)
            t0 = time.time()
            write_kitti_raw(tree, drives=(names[0],), frames=rendered, cameras=(2,))
            print(f"rendered {rendered} frames of 1242x375 in {time.time() - t0:.0f} s")
        tile(first, rendered, frames)
        for name in names[1:]:
            shutil.rmtree(date / name, ignore_errors=True)
    for name in names[1:]:
        if not (date / name).is_dir():
            shutil.copytree(first, date / name)
    for extra in date.iterdir():
        if extra.is_dir() and extra.name not in names:
            shutil.rmtree(extra)
    return names


def tile(drive: Path, rendered: int, frames: int) -> None:
    """Lengthen a drive to `frames` frames by repeating its rendered ones (real drives run to hundreds)."""
    for folder, ext in (("image_02/data", "png"), ("velodyne_points/data", "bin")):
        for i in range(rendered, frames):
            shutil.copy(drive / folder / f"{i % rendered:010d}.{ext}", drive / folder / f"{i:010d}.{ext}")
    for stamps in ("image_02/timestamps.txt", "velodyne_points/timestamps.txt", "velodyne_points/timestamps_start.txt",
                   "velodyne_points/timestamps_end.txt"):
        lines = (drive / stamps).read_text().splitlines()
        t0 = np.datetime64(lines[0].replace(" ", "T"), "ns")
        step = (np.datetime64(lines[-1].replace(" ", "T"), "ns") - t0) / (len(lines) - 1)
        stamps_ns = t0 + (np.arange(frames) * step).astype("timedelta64[ns]")
        (drive / stamps).write_text("".join(str(t).replace("T", " ") + "\n" for t in stamps_ns))


def cluster_start(workers: int) -> float:
    t0 = time.time()
    with dask_client("processes", workers):
        pass
    return time.time() - t0


def measure(tree: Path, out: Path, workers: int, repeats: int) -> tuple[float, float, int]:
    """Best wall seconds of an ingest, best cluster start, frames."""
    walls, starts, frames = [], [], 0
    for _ in range(repeats):
        starts.append(cluster_start(workers))
        t0 = time.time()
        info = ingest("kitti", [tree], out, IngestOptions(scheduler="processes", workers=workers, overwrite=True),
                      progress=False)
        walls.append(time.time() - t0)
        frames = info["counts"]["frames"]
    return min(walls), min(starts), frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drives", type=int, default=8)
    parser.add_argument("--frames", type=int, default=256, help="frames per drive")
    parser.add_argument("--rendered", type=int, default=64, help="distinct frames rendered (tiled to --frames)")
    parser.add_argument("--tree", type=Path, default=Path(tempfile.gettempdir()) / "simvodis-bench-kitti")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--workers", default="1,2", help="worker counts, in the order run (1 and 2 are needed)")
    args = parser.parse_args()
    names = build_tree(args.tree, args.drives, args.frames, args.rendered)
    print(f"tree: {len(names)} drives x {args.frames} frames (camera 2), {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f}")
    out = Path(tempfile.mkdtemp(prefix="simvodis-bench-out-"))
    rates = {}
    try:
        for workers in (int(w) for w in args.workers.split(",")):
            wall, start, frames = measure(args.tree, out, workers, args.repeats)
            rates[workers] = (frames / wall, frames / max(wall - start, 1e-9))
            print(f"workers={workers}: {frames} frames in {wall:.2f} s = {rates[workers][0]:.1f} frames/s end to end; "
                  f"cluster start {start:.2f} s; {rates[workers][1]:.1f} frames/s once started")
    finally:
        shutil.rmtree(out, ignore_errors=True)
    print(f"ratio 2/1: {rates[2][0] / rates[1][0]:.2f}x end to end, {rates[2][1] / rates[1][1]:.2f}x once started "
          f"(load average now {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
