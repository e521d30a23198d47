"""Mix benchmarks: throughput against the limit, planning a variant-a-sized mix, and the mix rgb codec.

    python benchmarks/mix.py [--frames 160] [--workers 2] [--plan-triplets 230000] [--parts plan,throughput,codecs] [--out FILE.json]

Throughput: generated TUM sequences ingested at 640x192, mixed with `mix` (threads and a local Dask cluster).
The limit is what no mix can avoid, on the same planned triplets with the same number of threads: read each
shard's frames from the source stores and write them into a Zarr array of the same layout and codec
(no planning, no Dask, no checksums, no markers). Planning: generated triplets/frames parquet of five
datasets (~230,000 triplets, no pixels), `plan_mix` of variant a in a fresh process (wall time, peak RSS).
Codecs: bytes/triplet, write and read triplets/s for rendered and for real (TUM/NYU sample) frames.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec, GzipCodec, ZstdCodec

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipeline import mix as mixmod  # noqa: E402
from pipeline.cluster import dask_client  # noqa: E402
from pipeline.ingest import IngestOptions, ingest  # noqa: E402
from pipeline.scenegen.tum import write_tum  # noqa: E402

REAL = Path(__file__).resolve().parents[1] / "tests" / "data" / "real"
SIZE = (640, 192)


# --- sources ---------------------------------------------------------------------------------------------


def long_tum(root: Path, frames: int, name: str, unique: int = 12) -> Path:
    """A TUM sequence of `frames` frames whose rgb.txt/depth.txt cycle through `unique` rendered files
    (rendering is the slow part), moving 0.3 m/s so no triplet is static."""
    seq = write_tum(root, frames=unique, freiburg=1, name=name)
    lines = lambda n: [l.split() for l in (seq / n).read_text().splitlines() if not l.startswith("#")]
    head = lambda n: "".join(l for l in (seq / n).read_text().splitlines(keepends=True) if l.startswith("#"))
    rgb, dep = lines("rgb.txt"), lines("depth.txt")
    t = 1305031102.0 + np.arange(frames) / 30.0
    (seq / "rgb.txt").write_text(head("rgb.txt") + "".join(f"{s:.6f} {rgb[k % unique][1]}\n" for k, s in enumerate(t)))
    (seq / "depth.txt").write_text(head("depth.txt") + "".join(f"{s + 0.001:.6f} {dep[k % unique][1]}\n" for k, s in enumerate(t)))
    gt_t = np.arange(-0.2, frames / 30.0 + 0.2, 0.01)
    (seq / "groundtruth.txt").write_text(head("groundtruth.txt") + "".join(
        f"{1305031102.0 + s:.4f} {0.3 * s:.6f} 0 0 0 0 0 1\n" for s in gt_t))
    return seq


def make_sources(root: Path, frames: int, workers: int) -> Path:
    raws = [long_tum(root / "raw", frames, f"bench{i}") for i in range(2)]
    ingest("tum", raws, root / "data", IngestOptions(size=SIZE, triplet_dt=0.1, scheduler="threads", workers=workers),
           progress=False)
    return root / "data"


# --- throughput ----------------------------------------------------------------------------------------------


def limit(plan: mixmod.MixPlan, out: Path, S: int, workers: int) -> float:
    """Seconds to read every shard's frames from the sources and write them into the same layout, nothing else."""
    M, (W, H) = len(plan.manifest), plan.size
    group = zarr.open_group(str(out), mode="w")
    rgb = group.create_array("rgb", shape=(M, 3, H, W, 3), dtype="uint8", chunks=(1, 3, H, W, 3),
                             shards=(S, 3, H, W, 3), compressors=mixmod.CODEC, fill_value=0)
    refs = np.column_stack([plan.seq_id, plan.manifest[["prev", "center", "next"]].to_numpy()])
    sources = [zarr.open_array(f"{g}/rgb", mode="r") for g in plan.groups]

    def shard(s: int) -> None:
        r = refs[s * S:(s + 1) * S]
        block = np.empty((len(r), 3, H, W, 3), np.uint8)
        for sid in np.unique(r[:, 0]):
            rows = np.flatnonzero(r[:, 0] == sid)
            want = np.unique(r[rows, 1:])
            frames = sources[sid].get_orthogonal_selection((want,))
            for j in range(3):
                block[rows, j] = frames[np.searchsorted(want, r[rows, 1 + j])]
        rgb[s * S:s * S + len(r)] = block

    t0 = time.perf_counter()
    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(shard, range(math.ceil(M / S))))
    return time.perf_counter() - t0


def throughput(data: Path, root: Path, workers: int, S: int) -> dict:
    recipe = root / "bench.toml"
    recipe.write_text('name = "bench"\n[[source]]\ndataset = "tum"\nrepeat = 2\n')
    import dask

    with dask.config.set(scheduler="threads"):
        plan = mixmod.plan_mix(recipe, data, seed=0)
    M = len(plan.manifest)
    rows = {"triplets": M, "shard_triplets": S, "workers": workers}
    rows["limit_s"] = min(limit(plan, root / f"limit{i}.zarr", S, workers) for i in range(2))
    t0 = time.perf_counter()
    with dask_client("processes", workers) as client:  # the local cluster `mix` starts, timed apart
        rows["cluster_startup_s"] = time.perf_counter() - t0
        for name, scheduler in (("threads", "threads"), ("local_cluster", client.scheduler.address)):
            best = math.inf
            for i in range(2):
                out = root / f"mix_{name}{i}"
                t0 = time.perf_counter()
                mixmod.mix(recipe, data, out, seed=0, workers=workers, scheduler=scheduler, shard_triplets=S,
                           progress=False)
                best = min(best, time.perf_counter() - t0)
                shutil.rmtree(out)
            rows[f"{name}_s"] = best
    rows["limit_tps"] = M / rows["limit_s"]
    for name in ("threads", "local_cluster"):
        rows[f"{name}_tps"] = M / rows[f"{name}_s"]
        rows[f"{name}_ratio"] = rows["limit_s"] / rows[f"{name}_s"]
    return rows


# --- planning a variant-a-sized mix ------------------------------------------------------------------------------

PLAN_SHAPE = {  # dataset: (triplets share, sequences) -- roughly the paper's variant a
    "kitti": (0.17, 60), "malaga": (0.07, 9), "scannet": (0.65, 1200), "nyu": (0.07, 400), "tum": (0.04, 6)}


def write_manifest_only(data: Path, total: int) -> None:
    """DATA/<dataset>/ folders with ingest.json, frames/triplets.parquet and sequence groups (metadata, no pixels)."""
    eigen = sorted(mixmod._eigen_test_drives())
    for ds, (share, nseq) in PLAN_SHAPE.items():
        folder = data / ds
        root = zarr.open_group(str(folder / "store.zarr"), mode="w")
        per = max(3, round(share * total / nseq / 0.9))  # a tenth of each sequence is val
        env = "outdoor" if ds in ("kitti", "malaga") else "indoor"
        frames, trips, seqs = [], [], {}
        for i in range(nseq):
            name = (f"{eigen[i]}_sync_image_02" if i < len(eigen) // 4 else f"2011_10_03_drive_{i:04d}_sync_image_02") \
                if ds == "kitti" else f"{ds}_{i:04d}"
            n = per + 2
            g = root.create_group(name)
            g.create_array("rgb", shape=(n, SIZE[1], SIZE[0], 3), dtype="uint8", chunks=(1, SIZE[1], SIZE[0], 3),
                           shards=(32, SIZE[1], SIZE[0], 3))
            g.attrs.update({"K": [[300.0, 0, 319.5], [0, 300.0, 95.5], [0, 0, 1]], "size": list(SIZE),
                            "checksums": {"rgb": "sha256:0"}, "environment": env, "frames": n})
            split = np.where(np.arange(n) >= n - n // 10, "val", "train")
            frames.append(pd_frame(ds, name, split))
            c = np.arange(1, n - 1)
            keep = (split[c - 1] == split[c]) & (split[c + 1] == split[c])
            c = c[keep]
            trips.append(pa.table({"dataset": [ds] * len(c), "sequence": [name] * len(c), "prev": c - 1, "center": c,
                                   "next": c + 1, "dt_prev": np.full(len(c), 0.1), "dt_next": np.full(len(c), 0.1),
                                   "split": split[c], "environment": [env] * len(c)}))
            seqs[name] = {"frames": n, "checksums": {}}
        pq.write_table(pa.concat_tables(frames), folder / "frames.parquet")
        pq.write_table(pa.concat_tables(trips), folder / "triplets.parquet")
        (folder / "ingest.json").write_text(json.dumps({"dataset": ds, "sequences": seqs}))


def pd_frame(ds: str, name: str, split: np.ndarray) -> pa.Table:
    n = len(split)
    return pa.table({"dataset": [ds] * n, "sequence": [name] * n, "frame": np.arange(n), "timestamp": np.arange(n) / 10.0,
                     "source_rgb": [""] * n, "split": split})


PLAN_CHILD = """
import resource, sys, time, dask
sys.path.insert(0, {repo!r})
from pipeline.mix import plan_mix
t0 = time.perf_counter()
with dask.config.set(scheduler="threads", num_workers={workers}):
    plan = plan_mix("a", {data!r}, seed=1)
print(len(plan.manifest), time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
      len(plan.dropped))
"""


def planning(root: Path, total: int, workers: int) -> dict:
    data = root / "plan_data"
    write_manifest_only(data, total)
    code = PLAN_CHILD.format(repo=str(Path(__file__).resolve().parents[1]), data=str(data), workers=workers)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    M, seconds, rss, dropped = int(out[0]), float(out[1]), int(out[2]), int(out[3])
    return {"triplets": M, "seconds": seconds, "peak_rss_gib": rss / 2**30, "dropped_test_scenes": dropped}


# --- codecs --------------------------------------------------------------------------------------------------------

CODECS = {
    "none": [],
    "zstd 1": [ZstdCodec(level=1)],
    "zstd 1 + crc32c": [ZstdCodec(level=1), Crc32cCodec()],
    "zstd 3": [ZstdCodec(level=3)],
    "zstd 9": [ZstdCodec(level=9)],
    "blosc lz4 bitshuffle": [BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle", typesize=1)],
    "blosc zstd 1 bitshuffle": [BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle", typesize=1)],
    "blosc zstd 1 bitshuffle + crc32c": [BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle", typesize=1), Crc32cCodec()],
    "gzip 1": [GzipCodec(level=1)],
}


def real_triplets(n: int) -> np.ndarray:
    """Triplets made from the real TUM and NYU sample frames: each frame a slightly zoomed and shifted
    (sub-pixel, bilinear) 640x192 window of one photo, as neighbouring video frames are: no exact repeats
    between the three, which a codec could exploit but real footage does not offer."""
    imgs = [cv2.cvtColor(cv2.imread(str(REAL / "tum" / "TUM_color.png")), cv2.COLOR_BGR2RGB),
            cv2.cvtColor(cv2.imread(str(REAL / "nyu" / "NYU_color.ppm")), cv2.COLOR_BGR2RGB)]
    rng = np.random.default_rng(0)
    out = np.empty((n, 3, SIZE[1], SIZE[0], 3), np.uint8)
    for i in range(n):
        img = imgs[i % 2]
        y0 = rng.uniform(20, img.shape[0] - SIZE[1] * img.shape[1] / SIZE[0] * 0.5 - 20)
        for j in range(3):
            zoom = SIZE[0] / img.shape[1] * (1 + 0.012 * j)
            A = np.array([[zoom, 0, -1.7 * j], [0, zoom, -(y0 + 2.3 * j) * zoom]])
            out[i, j] = cv2.warpAffine(img, A, SIZE, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return out


def _best(fn, repeat: int = 3) -> float:
    """Fastest of `repeat` runs: the machine is shared, the minimum is the least disturbed."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def codecs(rendered: np.ndarray, real: np.ndarray, root: Path, S: int) -> list[dict]:
    rows = []
    for label, triplets in (("rendered", rendered), ("real", real)):
        M = len(triplets)
        H, W = triplets.shape[2:4]
        order = np.random.default_rng(0).permutation(M)
        for name, codec in CODECS.items():
            path = root / f"codec_{label}_{name.replace(' ', '_')}.zarr"

            def write():
                arr = zarr.create_array(str(path), shape=triplets.shape, dtype="uint8", chunks=(1, 3, H, W, 3),
                                        shards=(S, 3, H, W, 3), compressors=codec, fill_value=0, overwrite=True)
                arr[:] = triplets

            write_s = _best(write)
            size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file() and f.name != "zarr.json")
            arr = zarr.open_array(str(path), mode="r")
            one_s = _best(lambda: [arr[int(i)] for i in order])  # the loader's access: one triplet (chunk) at a time
            whole_s = _best(lambda: arr[:])
            rows.append({"frames": label, "codec": name, "bytes_per_triplet": size / M, "ratio": triplets[0].nbytes * M / size,
                         "write_tps": M / write_s, "read_one_tps": M / one_s, "read_shards_tps": M / whole_s})
            shutil.rmtree(path)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=160, help="frames per generated source sequence (2 sequences)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--shard-triplets", type=int, default=mixmod.SHARD_TRIPLETS)
    ap.add_argument("--plan-triplets", type=int, default=230_000)
    ap.add_argument("--parts", default="plan,throughput,codecs", help="comma-separated: plan, throughput, codecs")
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = ap.parse_args()
    results = {"cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory(prefix="mixbench_") as tmp:
        root = Path(tmp)
        parts = args.parts.split(",")
        if "plan" in parts:
            results["planning"] = planning(root, args.plan_triplets, args.workers)
            print("planning", json.dumps(results["planning"]), flush=True)
        data = make_sources(root, args.frames if "throughput" in parts else 40, args.workers)
        if "throughput" in parts:
            results["throughput"] = throughput(data, root, args.workers, args.shard_triplets)
            print("throughput", json.dumps(results["throughput"]), flush=True)
        if "codecs" not in parts:
            return _save(args.out, results)
        g = zarr.open_group(str(root / "data" / "tum" / "store.zarr"), mode="r")
        seq = g[sorted(g.group_keys())[0]]["rgb"][:]
        rendered = np.stack([seq[i:i + 3] for i in range(min(96, len(seq) - 2))])
        results["codecs"] = codecs(rendered, real_triplets(len(rendered)), root, args.shard_triplets)
        for row in results["codecs"]:
            print("codec", json.dumps(row), flush=True)
    _save(args.out, results)


def _save(path: Path | None, results: dict) -> None:
    if path:
        path.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
