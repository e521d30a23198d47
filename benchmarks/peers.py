"""TripletStream against the loaders a user would pick instead, on the same triplets, in one run.

    python benchmarks/peers.py [--triplets 320 --unique 12] [--rounds 3] [--epochs 3] [--workers 2] [--batch 8]
                               [--work DIR] [--keep] [--json FILE]

From one mix (frames rendered by pipeline/fixtures, written to the mix contract with the mix's codec), the
same triplets are converted into Mosaic Streaming MDS (MDSWriter), LitData (litdata.optimize) and WebDataset
tars, each once as three JPEG q95 files and once as the raw uint8 triplet compressed with zstd level 1 (our
mix's own codec). Each is read with its own recommended loader (StreamingDataset + StreamingDataLoader;
litdata.StreamingDataset + StreamingDataLoader; wds.WebDataset with split_by_node and a shuffle buffer +
WebLoader), with the same decoder (cv2 / zstandard), the same augmentation (pipeline/augment.py: jitter and
flip drawn per row), batch and worker count.

Every loader runs in a fresh process (the clock starts at its Popen: first batch from process start), for
--epochs epochs; loaders alternate over --rounds rounds (rotated order), /proc/loadavg recorded at each run.
Per run: epoch start (iter() to first batch) of the first and of the later epochs, rate of the later epochs
whole and steady (from their first batch on), CPU ms per triplet of the whole process tree over the later
epochs (live processes plus reaped children), peak PSS of the tree (sampled every 0.25 s from outside).
The decoding floor (our shards read and zstd-decoded, CRC checked, no framework, 2 processes) runs in every
round. Finally each loader runs as 2 ranks (gloo) x 2 workers and the row ids are checked for duplicates,
missing rows and per-rank counts. Medians over the rounds are printed with the ratios to the floor.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PEERS = ["mds-zstd", "mds-jpeg", "litdata-zstd", "litdata-jpeg", "wds-zstd", "wds-jpeg"]
OURS = ["ours", "ours-fresh-spawn", "ours-forkserver-preload"]
PER_SHARD = 32  # samples per peer shard / chunk, as our mix's shard_triplets


# --- data -----------------------------------------------------------------------------------------------------


def make_mix(work: Path, triplets: int, unique: int) -> Path:
    """A mix folder written from the contract (docs/FORMAT.md, "Mix folder"), as the tests write theirs, with
    the mix's own codec: rendered indoor and street frames at 640x192 (pipeline/fixtures), `unique` a scene,
    repeated up to `triplets` (rendering whole TUM rooms and ingesting them takes minutes on the 2-core machine)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from benchmarks.stream import render_scenes, triplet_list, write_mix
    from simvodis_data.pipeline.storage import shards

    frames = render_scenes(unique)
    rows = triplet_list(frames, triplets)
    mix = write_mix(work / "mix", frames, rows, PER_SHARD, shards.MIX_CODEC)
    M = len(rows)
    pq.write_table(pa.table({"index": np.arange(M), "dataset": ["gen"] * M, "sequence": [n for n, _ in rows],
                             "prev": [i - 1 for _, i in rows], "center": [i for _, i in rows],
                             "next": [i + 1 for _, i in rows], "environment": ["indoor"] * M,
                             "shard": np.arange(M) // PER_SHARD}), mix / "manifest.parquet")
    return mix


def encode(frames: np.ndarray, how: str) -> dict[str, bytes]:
    """frames uint8 (3, H, W, 3) RGB -> the stored fields of one sample."""
    if how == "zstd":
        import zstandard

        return {"frames": zstandard.ZstdCompressor(level=1).compress(np.ascontiguousarray(frames).tobytes())}
    import cv2

    return {k: cv2.imencode(".jpg", f[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
            for k, f in zip(("prev", "center", "next"), frames)}


def decode(fields: dict, how: str, shape: tuple[int, int]) -> np.ndarray:
    W, H = shape
    if how == "zstd":
        import zstandard

        raw = zstandard.ZstdDecompressor().decompress(fields["frames"], max_output_size=3 * H * W * 3)
        return np.frombuffer(raw, np.uint8).reshape(3, H, W, 3)
    import cv2

    out = np.empty((3, H, W, 3), np.uint8)
    for i, k in enumerate(("prev", "center", "next")):
        cv2.cvtColor(cv2.imdecode(np.frombuffer(fields[k], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB, dst=out[i])
    return out


def sample(row: int, frames: np.ndarray, K: np.ndarray, epoch: int = 0) -> dict:
    """What every loader yields: ours's dict (augmented the same way, channels first)."""
    import torch

    from simvodis_data.pipeline.stream import augment

    frames, K = augment.apply(frames, K, augment.draw(0, epoch, row))
    K = K.astype(np.float32)
    return {"frames": torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2),
            "K": torch.from_numpy(K), "index": torch.tensor(row)}


_ROWS = None


def _row(args: tuple[str, int, str]) -> dict:
    """One stored sample of the peers' formats, read from the mix (litdata.optimize calls this in its workers)."""
    global _ROWS
    mix, row, how = args
    if _ROWS is None:
        from simvodis_data.pipeline.stream.loader import TripletStream

        ds = TripletStream(mix, shuffle=False)
        next(iter(ds))  # opens the reader
        _ROWS = ds
    frames, Ks = _ROWS._reader.read(np.array([row]))
    return {"index": row, "K": np.asarray(Ks[0], np.float32).tobytes(), **encode(frames[0], how)}


def convert(mix: Path, out: Path) -> dict[str, Path]:
    import litdata
    import webdataset as wds
    from streaming import MDSWriter

    M = json.loads((mix / "mix.json").read_text())["triplets"]
    paths = {}
    for name in PEERS:  # what an interrupted conversion left
        shutil.rmtree(out / name, ignore_errors=True)
    for how in ("zstd", "jpeg"):
        rows = [_row((str(mix), r, how)) for r in range(M)]
        cols = {"index": "int", "K": "bytes", **{k: "bytes" for k in rows[0] if k not in ("index", "K")}}
        limit = max(1 << 20, sum(len(v) for k, v in rows[0].items() if k != "index") * PER_SHARD)
        with MDSWriter(out=str(out / f"mds-{how}"), columns=cols, size_limit=limit) as w:
            for r in rows:
                w.write(r)
        (out / f"wds-{how}").mkdir(parents=True)
        with wds.ShardWriter(str(out / f"wds-{how}" / "%06d.tar"), maxcount=PER_SHARD, verbose=0) as sink:
            for r in rows:
                sink.write({"__key__": f"{r['index']:07d}", "idx": str(r["index"]).encode(),
                            **{k: v for k, v in r.items() if k != "index"}})
        del rows
        litdata.optimize(fn=_row, inputs=[(str(mix), r, how) for r in range(M)],
                         output_dir=str(out / f"litdata-{how}"), chunk_size=PER_SHARD, num_workers=1,
                         mode="overwrite")
        paths.update({f"mds-{how}": out / f"mds-{how}", f"wds-{how}": out / f"wds-{how}",
                      f"litdata-{how}": out / f"litdata-{how}"})
    paths["ours"] = paths["ours-fresh-spawn"] = paths["ours-forkserver-preload"] = mix / "triplets.zarr"
    return paths


def disk_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


# --- the loaders (run in a child process) --------------------------------------------------------------------


def build(name: str, work: Path, mix: Path, workers: int, batch: int):
    """(loader, set_epoch) for one configuration, as its documentation recommends it."""
    import torch

    info = json.loads((mix / "mix.json").read_text())
    shape = tuple(info["size"])
    how = name.rsplit("-", 1)[-1]
    if name.startswith("ours"):
        from simvodis_data.pipeline import forkserver as process_forkserver
        from simvodis_data.pipeline.stream.loader import TripletStream

        ds = TripletStream(mix, shuffle=True, seed=0, augment=True, batch_size=batch)
        kw = {}
        if name == "ours-fresh-spawn":
            kw = {"persistent_workers": False, "multiprocessing_context": "spawn"}
        elif name == "ours-forkserver-preload":
            kw = {"persistent_workers": False, "multiprocessing_context": process_forkserver.context(
                ["torch", "cv2", "zarr", "simvodis_data.pipeline.stream.loader"])}
        return ds.loader(num_workers=workers, **kw), ds.set_epoch
    if name.startswith("mds"):
        import streaming

        class MDS(streaming.StreamingDataset):
            def __getitem__(self, i):
                s = super().__getitem__(i)
                return sample(int(s["index"]), decode(s, how, shape), np.frombuffer(s["K"], np.float32).reshape(3, 3))

        streaming.base.util.clean_stale_shared_memory()
        ds = MDS(local=str(work / name), shuffle=True, shuffle_seed=0, batch_size=batch)
        return streaming.StreamingDataLoader(ds, batch_size=batch, num_workers=workers), lambda e: None
    if name.startswith("litdata"):
        import litdata

        class Lit(litdata.StreamingDataset):
            def __getitem__(self, i):
                s = super().__getitem__(i)
                return sample(int(s["index"]), decode(s, how, shape), np.frombuffer(s["K"], np.float32).reshape(3, 3))

        ds = Lit(str(work / name), shuffle=True, seed=0)
        return litdata.StreamingDataLoader(ds, batch_size=batch, num_workers=workers), lambda e: None
    import webdataset as wds

    urls = sorted(str(p) for p in (work / name).glob("*.tar"))

    def to_sample(s):
        return sample(int(s["idx"]), decode(s, how, shape), np.frombuffer(s["k"], np.float32).reshape(3, 3))

    ds = (wds.WebDataset(urls, shardshuffle=len(urls), nodesplitter=wds.split_by_node, seed=0)
          .shuffle(4 * PER_SHARD).map(to_sample))
    return wds.WebLoader(ds, batch_size=batch, num_workers=workers), lambda e: None


def tree_cpu() -> float:
    import psutil

    me = psutil.Process()
    t = me.cpu_times()
    total = t.user + t.system + t.children_user + t.children_system
    for p in me.children(recursive=True):
        try:
            c = p.cpu_times()
            total += c.user + c.system + c.children_user + c.children_system
        except psutil.Error:
            pass
    return total


def child(args) -> None:
    """One configuration for --epochs epochs: a JSON line per epoch."""
    work, mix = Path(args.work), Path(args.work) / "mix"
    loader, set_epoch = build(args.child, work, mix, args.workers, args.batch)
    for epoch in range(args.epochs):
        set_epoch(epoch)
        cpu0, t0 = tree_cpu(), time.time()
        first, n = None, 0
        for b in loader:
            n += len(b["index"])
            if first is None:
                first = time.time()
        t1 = time.time()
        print(json.dumps({"epoch": epoch, "t0": t0, "first": first, "end": t1, "n": n,
                          "cpu": tree_cpu() - cpu0}), flush=True)
    if args.child.startswith("ours"):  # its workers live across epochs until closed, as the trainer closes them
        set_epoch.__self__.close()


def rank_child(args) -> None:
    """One rank of 2 (gloo): the row ids this rank's loader gives in one epoch."""
    import torch.distributed as dist

    dist.init_process_group("gloo")
    work, mix = Path(args.work), Path(args.work) / "mix"
    loader, set_epoch = build(args.child, work, mix, args.workers, args.batch)
    set_epoch(0)
    ids, pads = [], 0
    for b in loader:
        p = b.get("pad", None)
        for k, i in enumerate(b["index"].tolist()):
            if p is not None and bool(p[k]):
                pads += 1
            else:
                ids.append(i)
    print(json.dumps({"ids": ids, "pads": pads}), flush=True)
    if args.child.startswith("ours"):
        set_epoch.__self__.close()
    dist.destroy_process_group()


# --- the orchestrator ---------------------------------------------------------------------------------------


def loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def measure(name: str, args) -> dict:
    import psutil

    cmd = [sys.executable, __file__, "--child", name, "--work", str(args.work), "--workers", str(args.workers),
           "--batch", str(args.batch), "--epochs", str(args.epochs)]
    load = loadavg()
    start = time.time()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    peak, stop = [0], threading.Event()

    def poll():
        root = psutil.Process(proc.pid)
        while not stop.wait(0.25):
            total = 0
            try:
                for p in [root] + root.children(recursive=True):
                    total += p.memory_full_info().pss
            except psutil.Error:
                pass
            peak[0] = max(peak[0], total)

    t = threading.Thread(target=poll, daemon=True)
    t.start()
    out, _ = proc.communicate(timeout=1200)
    stop.set()
    t.join()
    if proc.returncode:
        raise RuntimeError(f"{name} failed (exit {proc.returncode})")
    ep = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    later = ep[1:]
    n = sum(e["n"] for e in later)
    return {"name": name, "load": load, "first_batch_from_start": ep[0]["first"] - start,
            "start_first": ep[0]["first"] - ep[0]["t0"],
            "start_later": statistics.median(e["first"] - e["t0"] for e in later),
            "epoch_rate": n / sum(e["end"] - e["t0"] for e in later),
            "steady_rate": sum(e["n"] - args.batch for e in later) / sum(e["end"] - e["first"] for e in later),
            "cpu_ms": 1000 * sum(e["cpu"] for e in later) / n, "pss_gib": peak[0] / 2**30, "n": ep[0]["n"]}


_FLOOR = None


def _floor_open(rgb_path: str) -> None:
    global _FLOOR
    import zarr

    _FLOOR = zarr.open_array(rgb_path, mode="r")


def _floor_shard(shard: int) -> int:
    from simvodis_data.pipeline.storage import shards

    lay = shards.layout(_FLOOR)
    data = (Path(_FLOOR.store.root) / _FLOOR.path / shards.shard_key(_FLOOR, shard)).read_bytes()
    index = shards.decode_index(lay, data[-lay.index_bytes:], len(data))
    out = np.empty(_FLOOR.shape[1:], np.uint8)
    for offset, nbytes in index[index[:, 0] != shards.EMPTY]:
        shards.decode_chunk(lay, data[int(offset):int(offset + nbytes)], out)
    return int((index[:, 0] != shards.EMPTY).sum())


def floor(mix: Path, workers: int) -> dict:
    """Our codec's decoding floor: each shard read whole, every chunk CRC-checked and zstd-decoded, no framework."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    info = json.loads((mix / "mix.json").read_text())
    n_shards = -(-info["triplets"] // info["shard_triplets"])
    load = loadavg()
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_floor_open,
                             initargs=(str(mix / "triplets.zarr" / "rgb"),)) as pool:
        list(pool.map(_floor_shard, range(min(workers, n_shards))))  # started and warm
        t = time.perf_counter()
        n = sum(pool.map(_floor_shard, range(n_shards)))
        return {"rate": n / (time.perf_counter() - t), "load": load}


def ranks_check(name: str, args) -> dict:
    """2 ranks x 2 workers: duplicated and missing row ids, per-rank counts."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = []
    for rank in range(2):
        env = {**os.environ, "RANK": str(rank), "WORLD_SIZE": "2", "LOCAL_RANK": str(rank), "LOCAL_WORLD_SIZE": "2",
               "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}
        procs.append(subprocess.Popen([sys.executable, __file__, "--rank-child", "--child", name, "--work",
                                       str(args.work), "--workers", "2", "--batch", str(args.batch)],
                                      stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT))
    got = []
    for p in procs:
        out, _ = p.communicate(timeout=900)
        if p.returncode:
            return {"name": name, "error": f"exit {p.returncode}"}
        got.append(json.loads([line for line in out.splitlines() if line.startswith("{")][-1]))
    M = json.loads((Path(args.work) / "mix" / "mix.json").read_text())["triplets"]
    ids = [i for g in got for i in g["ids"]]
    return {"name": name, "rows": [len(g["ids"]) + g["pads"] for g in got], "pads": sum(g["pads"] for g in got),
            "duplicated": len(ids) - len(set(ids)), "missing": M - len(set(ids))}


def real_frames(size: tuple[int, int]) -> dict[str, np.ndarray]:
    """The real TUM and NYU sample frames (tests/data/real), centre-cropped to the aspect and resized as ingest's
    --fit crop does."""
    import cv2

    W, H = size
    out = {}
    for name, path in (("TUM", "tum/TUM_color.png"), ("NYU", "nyu/NYU_color.ppm")):
        img = cv2.imread(str(ROOT / "tests/data/real" / path), cv2.IMREAD_COLOR)[..., ::-1]
        h = round(img.shape[1] * H / W)
        top = (img.shape[0] - h) // 2
        out[name] = cv2.resize(np.ascontiguousarray(img[top:top + h]), (W, H), interpolation=cv2.INTER_AREA)
    return out


def codec_figures(mix: Path | None, repeats: int = 20) -> list[dict]:
    """Bytes and single-thread decode ms per 640x192 frame: zstd-1 (our mix's codec), LZ4 (frame, default level),
    JPEG q95 (cv2), on the real frames and on rendered ones; best of `repeats`."""
    import cv2
    import lz4.frame
    import zstandard

    frames = real_frames((640, 192))
    if mix is not None:
        from simvodis_data.pipeline.stream.loader import TripletStream

        s = next(iter(TripletStream(mix, shuffle=False)))
        frames["rendered"] = s["frames"][1].permute(1, 2, 0).numpy()
    rows = []
    for name, f in frames.items():
        raw = np.ascontiguousarray(f).tobytes()
        codecs = {"zstd-1": (zstandard.ZstdCompressor(level=1).compress(raw),
                             lambda b: zstandard.ZstdDecompressor().decompress(b)),
                  "lz4": (lz4.frame.compress(raw), lz4.frame.decompress),
                  "jpeg-q95": (cv2.imencode(".jpg", f[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes(),
                               lambda b: cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR))}
        for codec, (blob, dec) in codecs.items():
            best = float("inf")
            for _ in range(repeats):
                t = time.process_time()
                dec(blob)
                best = min(best, time.process_time() - t)
            rows.append({"frame": name, "codec": codec, "bytes": len(blob), "ratio": len(raw) / len(blob),
                         "decode_ms": best * 1e3, "load": loadavg()})
    return rows


def report(args, runs: list[dict], floors: list[dict], disk: dict, checks: list[dict], M: int) -> str:
    fl = statistics.median(f["rate"] for f in floors)
    rounds = ", ".join(f"{f['rate']:.0f} at load {f['load']}" for f in floors)
    lines = [f"{M} triplets, batch {args.batch}, {args.workers} workers, shuffle and augmentation on, "
             f"{args.epochs} epochs a run, {args.rounds} rounds (medians); floor {fl:.0f} triplets/s "
             f"(rounds: {rounds})", "",
             "| loader | epoch rate | steady rate | steady / floor | epoch start, 1st / later | first batch from "
             "process start | CPU ms / triplet | peak PSS GiB | bytes on disk / triplet | load average of each round |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]
    for name in OURS + PEERS:
        rs = [r for r in runs if r["name"] == name]
        if not rs:
            continue
        med = {k: statistics.median(r[k] for r in rs) for k in rs[0] if isinstance(rs[0][k], float)}
        lines.append(f"| {name} | {med['epoch_rate']:.0f} | {med['steady_rate']:.0f} | {med['steady_rate'] / fl:.2f} "
                     f"| {med['start_first']:.2f} / {med['start_later']:.2f} s | {med['first_batch_from_start']:.1f} s "
                     f"| {med['cpu_ms']:.1f} | {med['pss_gib']:.2f} | {disk[name] / M / 1e3:.0f} kB "
                     f"| {'; '.join(r['load'] for r in rs)} |")
    lines += ["", "2 ranks x 2 workers, one epoch:", "",
              "| loader | rows per rank | pad rows flagged | duplicated | missing |", "| --- | --- | ---: | ---: | ---: |"]
    for c in checks:
        lines.append(f"| {c['name']} | {c.get('error') or ' / '.join(map(str, c['rows']))} | {c.get('pads', '')} "
                     f"| {c.get('duplicated', '')} | {c.get('missing', '')} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--triplets", type=int, default=320)
    p.add_argument("--unique", type=int, default=12, help="frames rendered per scene (indoor, street)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--only", default=None, help="comma-separated loader names (default: all)")
    p.add_argument("--no-ranks", action="store_true", help="skip the 2 ranks x 2 workers check")
    p.add_argument("--work", default=None, help="working folder (reused if it holds a mix and the conversions)")
    p.add_argument("--keep", action="store_true")
    p.add_argument("--json", default=None)
    p.add_argument("--codecs-only", action="store_true", help="only the codec figures on the real sample frames")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--rank-child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        if args.child == "ours":  # as `simvodis-data train` does: the workers' server a fork of this process
            from simvodis_data.pipeline.stream import workers

            workers.worker_context(fork_here=True)
        rank_child(args) if args.rank_child else child(args)
        return 0
    if args.codecs_only:
        print(json.dumps(codec_figures(None), indent=1))
        return 0
    work_given = args.work is not None
    work = Path(args.work or tempfile.mkdtemp(prefix="peers-"))
    args.work = work
    try:
        mix = work / "mix"
        if not (mix / "mix.json").exists():
            t = time.perf_counter()
            make_mix(work, args.triplets, args.unique)
            print(f"mix made in {time.perf_counter() - t:.0f} s", flush=True)
        if not (work / "wds-jpeg").exists():
            t = time.perf_counter()
            convert(mix, work)
            print(f"converted in {time.perf_counter() - t:.0f} s", flush=True)
        M = json.loads((mix / "mix.json").read_text())["triplets"]
        names = args.only.split(",") if args.only else OURS + PEERS
        disk = {n: disk_bytes(work / n) if not n.startswith("ours") else disk_bytes(mix / "triplets.zarr")
                for n in names}
        runs, floors = [], []
        for r in range(args.rounds):
            floors.append(floor(mix, args.workers))
            order = names[r % len(names):] + names[:r % len(names)]
            for name in order:
                runs.append(measure(name, args))
                print(json.dumps({"round": r, **runs[-1]}), flush=True)
        checks = [] if args.no_ranks else [ranks_check(n, args) for n in names if n != "ours-forkserver-preload"]
        text = report(args, runs, floors, disk, checks, M)
        codecs = codec_figures(mix)
        text += "\n\nper 640x192 frame, one thread, best of 20:\n\n| frame | codec | bytes | ratio | decode ms |\n" \
                "| --- | --- | ---: | ---: | ---: |\n" + "\n".join(
                    f"| {c['frame']} | {c['codec']} | {c['bytes']} | {c['ratio']:.2f} | {c['decode_ms']:.2f} |"
                    for c in codecs)
        print(f"\nmachine: {os.cpu_count()} cores; {text}")
        if args.json:
            Path(args.json).write_text(json.dumps({"runs": runs, "floors": floors, "disk": disk, "checks": checks, "codecs": codecs,
                                                   "triplets": M}, indent=1))
    finally:
        if not args.keep and not work_given:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
