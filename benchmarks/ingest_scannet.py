"""Peak memory of ingesting a ~2 GB ScanNet .sens: the adapter must stream it, not load it.

Writes a .sens of full-size frames (1296x968 JPEG colour, 640x480 zlib depth) by repeating the encoded bytes of
a few rendered frames (rendering thousands would take hours; the reader cannot tell), ingests it with the CLI
in a subprocess, and reports the child's peak RSS (getrusage RUSAGE_CHILDREN) and wall time. The .sens and the
store are deleted afterwards. Not part of the test suite:

    python benchmarks/ingest_scannet.py [--gb 2] [--workdir /tmp]
"""
from __future__ import annotations

import argparse
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.scenegen.scannet import (COLOR_SIZE, DEPTH_SIZE, K_COLOR, K_DEPTH, T0_US, encode_frame, render_frames,
                                       sens_frame, sens_header, write_sens)
from pipeline.scenegen.render import indoor_path


def write_big_sens(path: Path, gigabytes: float, distinct: int = 4) -> int:
    encoded = [encode_frame(rgb, depth) for _, rgb, depth in render_frames(distinct, COLOR_SIZE, DEPTH_SIZE)]
    per_frame = np.mean([len(c) + len(d) for c, d in encoded]) + 96
    count = int(gigabytes * 2**30 / per_frame)

    def frames():
        for i in range(count):
            t = T0_US + round(i * 1e6 / 30)
            yield sens_frame(indoor_path([i / 30])[0], t, t, *encoded[i % distinct])

    write_sens(path, sens_header(K_COLOR, K_DEPTH, COLOR_SIZE, DEPTH_SIZE, count), frames())
    return count


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gb", type=float, default=2.0)
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()))
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="sens_bench_", dir=args.workdir))
    try:
        sens = work / "scans" / "scene0000_00" / "scene0000_00.sens"
        t0 = time.time()
        count = write_big_sens(sens, args.gb)
        size = sens.stat().st_size
        print(f"wrote {sens}: {size / 2**30:.2f} GiB, {count} frames, in {time.time() - t0:.0f} s", flush=True)
        t0 = time.time()
        res = subprocess.run([sys.executable, "-m", "pipeline.cli", "ingest", "scannet", str(sens.parent), "--out",
                              str(work / "data"), "--workers", str(args.workers), "--quiet"], capture_output=True, text=True)
        wall = time.time() - t0
        peak_mib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # Linux reports KiB
        print(res.stdout.strip() or res.stderr.strip())
        if res.returncode != 0:
            sys.exit(f"ingest failed: {res.stderr.strip()}")
        print(f"ingest of {size / 2**30:.2f} GiB ({count} frames): peak RSS {peak_mib:.0f} MiB, "
              f"{wall:.0f} s wall ({count / wall:.1f} frames/s), {args.workers} workers")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
