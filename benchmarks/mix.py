"""Mix benchmarks: throughput against the codec floor, peak memory, planning a variant-a-sized mix, the rgb codec.

    python benchmarks/mix.py [--frames 120] [--repeat 2] [--mix-repeat 2] [--workers 2] [--plan-triplets 230000]
                             [--parts plan,throughput,codecs] [--out FILE.json]

Throughput: two generated TUM sequences ingested at 640x192, mixed with recipe `repeat = R` and `repeat = 10 R`
(the same rooms, ten times the triplets), each with `mix --scheduler threads` and with the local Dask cluster
`mix` starts itself (its start counted), every call in a fresh process whose tree's peak RSS is sampled;
the two ways alternate `--mix-repeat` times and each keeps its fastest call, as the floor keeps the faster of
its two runs (every call's seconds are in the JSON).
The floor is the work no mix can avoid, on the same planned triplets with the same number of threads and no
framework: per output shard, decode each distinct source frame chunk it needs (Blosc LZ4), then encode each
triplet (Blosc zstd 1 bitshuffle) and CRC32C it; the source chunks' bytes are read into memory first. The
Zarr path (read through Zarr's orthogonal selection, write through Zarr's sharding codec: what `mix` did
before pipeline/storage/shards.py) stays as a reference row, on the small mix only (it is ~25 times slower).
Planning: generated triplets/frames parquet of five datasets (~230,000 triplets, no pixels), `plan_mix` of
variant a in a fresh process (wall time, peak RSS). Codecs: bytes/triplet, write and read triplets/s through
Zarr for rendered and for real (TUM/NYU sample) frames.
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
import google_crc32c
import numpy as np
import psutil
import pyarrow as pa
import pyarrow.parquet as pq
import zarr
from fsspec.implementations.local import LocalFileSystem
from zarr.codecs import Crc32cCodec, GzipCodec, ZstdCodec

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from simvodis_data.adapters import kitti  # noqa: E402
from simvodis_data.pipeline import mix as mixmod  # noqa: E402
from simvodis_data.pipeline.storage import shards  # noqa: E402
from simvodis_data.pipeline.ingest.run import IngestOptions, ingest  # noqa: E402
from simvodis_data.pipeline.fixtures.tum import write_tum  # noqa: E402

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


def _plan(data: Path, recipe: Path) -> mixmod.MixPlan:
    import dask

    with dask.config.set(scheduler="threads"):
        return mixmod.plan_mix(recipe, data, seed=0)


def _source_chunks(plan: mixmod.MixPlan) -> dict[tuple[int, int], bytes]:
    """The stored bytes (without their CRC) of every source frame chunk the plan uses, read before any clock."""
    refs = np.column_stack([plan.seq_id, plan.manifest[["prev", "center", "next"]].to_numpy()])
    out = {}
    for sid in np.unique(refs[:, 0]):
        src = plan.arrays[sid]
        reader = shards.ShardReader(LocalFileSystem(), src.url, src.layout, src.frames)
        files = {}
        for f in np.unique(refs[refs[:, 0] == sid, 1:]):
            shard, k = divmod(int(f), src.layout.chunks)
            offset, nbytes = (int(v) for v in reader.index(shard)[k])
            data = files.setdefault(shard, Path(reader.path(shard)).read_bytes())
            out[(int(sid), int(f))] = data[offset:offset + nbytes - 4]
    return out


def floor_seconds(plan: mixmod.MixPlan, S: int, workers: int) -> tuple[float, float]:
    """Decode the distinct source chunks of each output shard, encode and CRC32C each triplet, nothing else:
    (wall seconds, CPU seconds)."""
    chunks = _source_chunks(plan)
    W, H = plan.size
    refs = np.column_stack([plan.seq_id, plan.manifest[["prev", "center", "next"]].to_numpy()])
    lz4, zstd = shards.compressor(shards.STORE_CODEC), shards.compressor(shards.MIX_CODEC)

    def shard(s: int) -> int:
        r = refs[s * S:(s + 1) * S]
        frames = {}
        for sid, f in {(int(a), int(b)) for a, *fs in r for b in fs}:
            frames[(sid, f)] = lz4.decode(chunks[(sid, f)], out=np.empty((H, W, 3), np.uint8))
        n = 0
        for sid, *fs in r:
            encoded = zstd.encode(np.stack([frames[(int(sid), int(f))] for f in fs]))
            n += len(encoded) + len(np.uint32(google_crc32c.value(encoded)).tobytes())
        return n

    t0, c0 = time.perf_counter(), time.process_time()
    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(shard, range(math.ceil(len(refs) / S))))
    return time.perf_counter() - t0, time.process_time() - c0


def zarr_path_seconds(plan: mixmod.MixPlan, out: Path, S: int, workers: int) -> tuple[float, float]:
    """The reference: each shard's frames read through Zarr and written through Zarr's sharding codec."""
    M, (W, H) = len(plan.manifest), plan.size
    rgb = zarr.create_array(str(out), shape=(M, 3, H, W, 3), dtype="uint8", chunks=(1, 3, H, W, 3),
                            shards=(S, 3, H, W, 3), compressors=shards.MIX_CODEC, fill_value=0)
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

    t0, c0 = time.perf_counter(), time.process_time()
    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(shard, range(math.ceil(M / S))))
    return time.perf_counter() - t0, time.process_time() - c0


MIX_CHILD = """
import resource, sys, time
sys.path.insert(0, {repo!r})
from simvodis_data.pipeline.mix import mix
cpu = lambda who: resource.getrusage(who).ru_utime + resource.getrusage(who).ru_stime
t0, c0 = time.perf_counter(), cpu(resource.RUSAGE_SELF)
summary = mix({recipe!r}, {data!r}, {out!r}, seed=0, workers={workers}, scheduler={scheduler!r}, shard_triplets={S},
              progress=False)
# this process's CPU in the call; its child processes' (the local cluster's) the parent samples
print(time.perf_counter() - t0, cpu(resource.RUSAGE_SELF) - c0, summary["triplets"])
"""


def mix_in_child(recipe: Path, data: Path, out: Path, workers: int, scheduler: str | None, S: int) -> dict:
    """One `mix` call in a fresh process: its seconds (from the call, imports excluded), CPU seconds, and the
    peak RSS of its process tree (the main process and, with the local cluster, the fork server and worker
    processes), sampled. The children's CPU is sampled too: worker processes forked by the fork server are not
    this child's to reap, so RUSAGE_CHILDREN would miss them."""
    code = MIX_CHILD.format(repo=str(REPO), recipe=str(recipe), data=str(data), out=str(out), workers=workers,
                            scheduler=scheduler, S=S)
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc, peak_tree, peak_main, kids_cpu = psutil.Process(child.pid), 0, 0, {}
    while child.poll() is None:
        try:
            main_rss, tree = proc.memory_info().rss, 0
            for p in proc.children(recursive=True):
                with p.oneshot():
                    tree += p.memory_info().rss
                    kids_cpu[p.pid] = sum(p.cpu_times()[:2])
        except psutil.Error:
            continue
        peak_main, peak_tree = max(peak_main, main_rss), max(peak_tree, main_rss + tree)
        time.sleep(0.05)
    stdout, stderr = child.communicate()
    if child.returncode:
        raise RuntimeError(f"mix failed: {stderr[-2000:]}")
    seconds, cpu_s, triplets = stdout.split()[-3:]
    shutil.rmtree(out)
    return {"seconds": float(seconds), "cpu_s": float(cpu_s) + sum(kids_cpu.values()), "triplets": int(triplets),
            "peak_rss_main_gib": peak_main / 2**30, "peak_rss_tree_gib": peak_tree / 2**30}


def format_throughput(rows: dict) -> str:
    """The throughput figures as the Markdown table RESULTS.md keeps."""
    out = ["| mix | triplets | what | seconds | triplets/s | / floor | CPU s | / floor by CPU | peak RSS GiB (main / tree) |",
           "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | --- |"]
    for label, row in rows["sizes"].items():
        M, name = row["triplets"], f"{label} (repeat {row['repeat']})"
        out.append(f"| {name} | {M} | floor: decode + encode + CRC32C, {rows['workers']} threads | {row['floor_s']:.2f} | "
                   f"{M / row['floor_s']:.0f} | 1.00 | {row['floor_cpu_s']:.1f} | 1.00 | |")
        for key, what in (("threads", "`mix --scheduler threads`"), ("local_cluster", "`mix`, local cluster, its start counted")):
            r = row[key]
            out.append(f"| {name} | {M} | {what} | {r['seconds']:.2f} | {M / r['seconds']:.0f} | {r['ratio']:.2f} | "
                       f"{r['cpu_s']:.1f} | {r['cpu_ratio']:.2f} | {r['peak_rss_main_gib']:.2f} / {r['peak_rss_tree_gib']:.2f} |")
        if "zarr_path_s" in row:
            out.append(f"| {name} | {M} | reference: the Zarr path (read and write through Zarr) | {row['zarr_path_s']:.2f} | "
                       f"{M / row['zarr_path_s']:.0f} | {row['zarr_path_ratio']:.2f} | {row['zarr_path_cpu_s']:.1f} | "
                       f"{row['floor_cpu_s'] / row['zarr_path_cpu_s']:.2f} | |")
    out.append("")
    out.append(f"Marginal rate (large minus small) against the floor's: threads {rows['threads_marginal_ratio']:.2f}, "
               f"local cluster {rows['local_cluster_marginal_ratio']:.2f}. Peak RSS large / small: threads "
               f"{rows['threads_rss_ratio']:.2f}, local cluster {rows['local_cluster_rss_ratio']:.2f}. Load average "
               f"at the end: {' '.join(f'{v:.1f}' for v in rows['load_average'])}. Every call (s): " + "; ".join(
                   f"{label} {key} {', '.join(f'{t:.2f}' for t in row[key]['all_seconds'])}"
                   for label, row in rows["sizes"].items() for key in ("threads", "local_cluster")) + ".")
    return "\n".join(out)


def throughput(data: Path, root: Path, workers: int, S: int, repeat: int, mix_repeat: int) -> dict:
    rows = {"workers": workers, "shard_triplets": S, "sizes": {}}
    for label, r in (("small", repeat), ("large", 10 * repeat)):
        recipe = root / f"bench_{label}.toml"
        recipe.write_text(f"name = \"bench\"\n[[source]]\ndataset = \"tum\"\nrepeat = {r}\n")
        plan = _plan(data, recipe)
        M = len(plan.manifest)
        row = {"repeat": r, "triplets": M}
        row["floor_s"], row["floor_cpu_s"] = min(floor_seconds(plan, S, workers) for _ in range(2))
        runs = {"threads": [], "local_cluster": []}
        for _ in range(mix_repeat):  # alternating, so that each way sees the same minutes of the machine
            for name, scheduler in (("threads", "threads"), ("local_cluster", None)):
                runs[name].append(mix_in_child(recipe, data, root / f"mix_{label}_{name}", workers, scheduler, S))
        for name, done in runs.items():  # the fastest, as for the floor (best of 2)
            row[name] = min(done, key=lambda r: r["seconds"])
            row[name]["all_seconds"] = [round(r["seconds"], 2) for r in done]
            row[name]["ratio"] = row["floor_s"] / row[name]["seconds"]
            row[name]["cpu_ratio"] = row["floor_cpu_s"] / row[name]["cpu_s"]
        if label == "small":
            row["zarr_path_s"], row["zarr_path_cpu_s"] = zarr_path_seconds(plan, root / "zarr_path.zarr", S, workers)
            row["zarr_path_ratio"] = row["floor_s"] / row["zarr_path_s"]
        row["floor_tps"] = M / row["floor_s"]
        rows["sizes"][label] = row
        print(label, json.dumps(row), flush=True)
    small, large = rows["sizes"]["small"], rows["sizes"]["large"]
    dm = large["triplets"] - small["triplets"]
    for name in ("threads", "local_cluster"):  # the marginal rate: start-up and planning cancel out
        marginal = dm / (large[name]["seconds"] - small[name]["seconds"])
        rows[f"{name}_marginal_ratio"] = marginal / (dm / (large["floor_s"] - small["floor_s"]))
        rows[f"{name}_rss_ratio"] = large[name]["peak_rss_tree_gib"] / small[name]["peak_rss_tree_gib"]
    rows["load_average"] = os.getloadavg()
    return rows


# --- planning a variant-a-sized mix ------------------------------------------------------------------------------

PLAN_SHAPE = {  # dataset: (triplets share, sequences) -- roughly the paper's variant a
    "kitti": (0.17, 60), "malaga": (0.07, 9), "scannet": (0.65, 1200), "nyu": (0.07, 400), "tum": (0.04, 6)}


def write_manifest_only(data: Path, total: int) -> None:
    """DATA/<dataset>/ folders with ingest.json, frames/triplets.parquet and sequence groups (metadata, no pixels)."""
    eigen = sorted(d.removesuffix("_sync") for d in kitti.eigen_test())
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
            reason = kitti.held_out(name.removesuffix("_image_02")) if ds == "kitti" else None
            seqs[name] = {"frames": n, "checksums": {}, "test_scene": reason is not None,
                          "test_scene_reason": reason, "derived_from": []}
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
from simvodis_data.pipeline.mix import plan_mix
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
    "blosc lz4 bitshuffle + crc32c (the store's)": shards.STORE_CODEC,
    "blosc zstd 1 bitshuffle": shards.MIX_CODEC[:1],
    "blosc zstd 1 bitshuffle + crc32c (the mix's)": shards.MIX_CODEC,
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
    ap.add_argument("--frames", type=int, default=120, help="frames per generated source sequence (2 sequences)")
    ap.add_argument("--repeat", type=int, default=2, help="repeat of the small mix (the large one: 10 times it)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--mix-repeat", type=int, default=2, help="calls of each mix way; the table keeps the fastest")
    ap.add_argument("--shard-triplets", type=int, default=shards.MIX_SHARD)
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
            results["throughput"] = throughput(data, root, args.workers, args.shard_triplets, args.repeat,
                                               args.mix_repeat)
            print(format_throughput(results["throughput"]), flush=True)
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
