"""Ingest benchmarks (TUM layout, generated): throughput against the limit, peak RSS against length, codecs.

    python benchmarks/ingest.py [--frames 400] [--long 2000] [--workers 2]

The limit is the work ingest cannot avoid, on the same frames with the same number of threads: decode the
source PNGs, undistort, crop/resize, compress with the store's codec (Blosc LZ4 bitshuffle). Ours is the full `ingest` (Zarr
shards, manifests, checksums). Peak RSS is measured in a fresh process per length.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import zarr
from zarr.codecs import BloscCodec, ZstdCodec

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from simvodis_data.adapters import tum  # noqa: E402
from simvodis_data.adapters.images import read_rgb, read_uint16  # noqa: E402
from simvodis_data.pipeline.ingest.run import IngestOptions, ingest  # noqa: E402
from simvodis_data.pipeline.ingest.normalize import Normalizer  # noqa: E402
from simvodis_data.pipeline.storage import shards  # noqa: E402
from simvodis_data.pipeline.fixtures.tum import write_tum  # noqa: E402

REAL_COLOUR = Path(__file__).resolve().parents[1] / "tests" / "data" / "real" / "tum" / "TUM_color.png"


def long_sequence(root: Path, frames: int, unique: int = 16) -> Path:
    """A TUM sequence of `frames` frames made of `unique` rendered ones repeated (rendering is the slow part)."""
    seq = write_tum(root, frames=unique, freiburg=1, name=f"bench{frames}")
    rgb = [l.split() for l in (seq / "rgb.txt").read_text().splitlines()[3:]]
    dep = [l.split() for l in (seq / "depth.txt").read_text().splitlines()[3:]]
    head = lambda name: "".join((seq / name).read_text().splitlines(keepends=True)[:3])
    (seq / "rgb").rename(seq / "rgb_src")
    (seq / "depth").rename(seq / "depth_src")
    (seq / "rgb").mkdir()
    (seq / "depth").mkdir()
    rgb_lines, dep_lines = [], []
    for k in range(frames):
        t = 1305031102.0 + k / 30.0
        src_rgb = seq / rgb[k % unique][1].replace("rgb/", "rgb_src/")
        src_dep = seq / dep[k % unique][1].replace("depth/", "depth_src/")
        shutil.copy(src_rgb, seq / "rgb" / f"{t:.6f}.png")
        shutil.copy(src_dep, seq / "depth" / f"{t + 0.001:.6f}.png")
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png\n")
        dep_lines.append(f"{t + 0.001:.6f} depth/{t + 0.001:.6f}.png\n")
    (seq / "rgb.txt").write_text(head("rgb.txt") + "".join(rgb_lines))
    (seq / "depth.txt").write_text(head("depth.txt") + "".join(dep_lines))
    gt_t = np.arange(-0.2, frames / 30.0 + 0.2, 0.01)
    gt = "".join(f"{1305031102.0 + t:.4f} {0.3 * t:.6f} 0 0 0 0 0 1\n" for t in gt_t)
    (seq / "groundtruth.txt").write_text(head("groundtruth.txt") + gt)
    return seq


def limit_fps(seq: Path, workers: int) -> float:
    """Decode + undistort + crop/resize + compress, nothing else, with `workers` threads."""
    src = tum.load_sequence(seq)
    norm = Normalizer(src.camera.K, src.camera.size, src.camera.dist, (640, 192), "crop")
    blosc = {n: shards.compressor(shards.STORE_CODEC, f"u{n}") for n in (1, 2)}  # rgb, depth

    def one(ref):
        rgb = norm.rgb(read_rgb(ref.source_rgb))
        depth = norm.depth(read_uint16(ref.key).astype(np.float32) / 5000.0)
        return len(blosc[1].encode(rgb)) + len(blosc[2].encode(np.round(depth * 5000).astype(np.uint16)))

    t0 = time.perf_counter()
    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(one, src.frames))
    return len(src.frames) / (time.perf_counter() - t0)


def ours_fps(seq: Path, out: Path, workers: int) -> float:
    t0 = time.perf_counter()
    ingest("tum", [seq], out, IngestOptions(workers=workers, overwrite=True), progress=False)
    return len(tum.load_sequence(seq).frames) / (time.perf_counter() - t0)


def peak_rss_mb(seq: Path, out: Path) -> float:
    """Peak RSS of a fresh process that ingests `seq`."""
    code = ("import sys, resource; sys.path.insert(0, %r); from simvodis_data.pipeline.ingest.run import ingest, IngestOptions; "
            "ingest('tum', [%r], %r, IngestOptions(overwrite=True), progress=False); "
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)") % (str(Path(__file__).resolve().parents[1]), str(seq), str(out))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(res.stdout.strip().splitlines()[-1]) / 1024


def codec_table(frames: list[np.ndarray]) -> list[dict]:
    """Bytes per frame and encode/decode MB/s of the candidate rgb codecs, on 640x192 frames."""
    x = np.stack(frames)
    rows = []
    for name, comp in [("none", None), ("zstd-1", ZstdCodec(level=1)), ("zstd-3", ZstdCodec(level=3)),
                       ("blosc-lz4-bitshuffle (the store's)", shards.STORE_CODEC[0]),
                       ("blosc-zstd1-bitshuffle", BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle"))]:
        d = tempfile.mkdtemp()
        arr = zarr.create_array(d, shape=x.shape, dtype="uint8", chunks=(1,) + x.shape[1:], shards=x.shape,
                                compressors=comp)
        t0 = time.perf_counter()
        arr[:] = x
        enc = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in Path(d).rglob("*") if p.is_file())
        reader = zarr.open_array(d, mode="r")
        t0 = time.perf_counter()
        for i in np.random.default_rng(0).permutation(len(x)):
            reader[int(i)]
        dec = time.perf_counter() - t0
        rows.append({"codec": name, "kB/frame": size / len(x) / 1e3, "encode MB/s": x.nbytes / enc / 1e6,
                     "decode MB/s (random frame reads)": x.nbytes / dec / 1e6, "lossless": True})
        shutil.rmtree(d)
    for name, ext, params in [("JPEG q95 (OpenCV)", ".jpg", [cv2.IMWRITE_JPEG_QUALITY, 95]),
                              ("PNG level 1 (OpenCV)", ".png", [cv2.IMWRITE_PNG_COMPRESSION, 1])]:
        t0 = time.perf_counter()
        blobs = [cv2.imencode(ext, f, params)[1] for f in frames]
        enc = time.perf_counter() - t0
        t0 = time.perf_counter()
        decoded = [cv2.imdecode(b, cv2.IMREAD_COLOR) for b in blobs]
        dec = time.perf_counter() - t0
        err = float(np.mean([np.abs(a.astype(int) - b).mean() for a, b in zip(decoded, frames)]))
        rows.append({"codec": name, "kB/frame": np.mean([b.size for b in blobs]) / 1e3, "encode MB/s": x.nbytes / enc / 1e6,
                     "decode MB/s (random frame reads)": x.nbytes / dec / 1e6, "lossless": err == 0.0})
    return rows


def print_table(rows: list[dict]) -> None:
    cols = list(rows[0])
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(f"{r[c]:.1f}" if isinstance(r[c], float) else str(r[c]) for c in cols))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--long", type=int, default=2000)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-ingest-"))
    try:
        short = long_sequence(work / "raw", args.frames)
        limit = limit_fps(short, args.workers)
        # The first ingest in a process also pays pyarrow's lazy import of pandas (~0.3 s, once per process);
        # the second is the steady rate a long or multi-sequence ingest runs at. Both are printed.
        first = ours_fps(short, work / "out", args.workers)
        ours = ours_fps(short, work / "out", args.workers)
        print(f"throughput, {args.frames} frames 640x480 -> 640x192, {args.workers} workers: "
              f"limit {limit:.1f} frames/s, ingest {ours:.1f} frames/s, ratio {ours / limit:.2f} "
              f"(first ingest in the process: {first:.1f} frames/s, ratio {first / limit:.2f})")
        rss_short = peak_rss_mb(short, work / "out_rss")
        longer = long_sequence(work / "raw_long", args.long)
        rss_long = peak_rss_mb(longer, work / "out_rss")
        print(f"peak RSS: {args.frames} frames {rss_short:.0f} MB, {args.long} frames {rss_long:.0f} MB, "
              f"ratio {rss_long / rss_short:.2f}")
        root = zarr.open_group(str(work / "out" / "tum" / "store.zarr"), mode="r")
        generated = [root[k]["rgb"][i] for k in root.group_keys() for i in range(16)]
        print("\ncodecs on generated 640x192 frames (the renderer's texture is busier than real images):")
        print_table(codec_table(generated))
        if REAL_COLOUR.is_file():
            real = cv2.cvtColor(cv2.imread(str(REAL_COLOUR)), cv2.COLOR_BGR2RGB)[144:336]
            print("\ncodecs on the real TUM colour frame, cropped to 640x192 (16 copies):")
            print_table(codec_table([real.copy() for _ in range(16)]))
        print(json.dumps({"limit_fps": limit, "ours_fps": ours, "first_fps": first, "rss_short_mb": rss_short, "rss_long_mb": rss_long}))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
