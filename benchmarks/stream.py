"""Streaming loader benchmark: TripletStream against the research-loader way and against the limit.

    python benchmarks/stream.py [--triplets 512] [--workers 2] [--batch 8] [--out benchmarks/RESULTS.md, Streaming loader]
    python benchmarks/stream.py --micro-only   # the colour-jitter micro-benchmark alone

Same triplets at 640x192 (rendered indoor and street frames), same worker count and batch size, one run:
  baseline  a map-style Dataset over pre-dumped JPEG files (one per frame, a cam.txt per scene read per
            sample), PIL decode, torchvision ColorJitter (p = 0.5, one draw per triplet), random flip,
            ToTensor, through a shuffling DataLoader: the monodepth2 / SfMLearner way.
  limit     reading and decoding the same triplets from the mix store (whole shards through Zarr, the
            cheapest access through the library), no augmentation, no framework: a process pool of the same size.
  floor     the same, without Zarr: each shard file in one read, every chunk CRC-checked and decoded
            (pipeline/storage/shards.py): what reading the triplets cannot go below.
  ours      TripletStream(augment=True) through a DataLoader.
Throughput is counted from the first batch on (worker start-up excluded); CPU seconds are those of the main
process and its workers over the same span; peak memory is the sum over main + workers of the proportional
set size (PSS: shared pages such as libtorch's counted once, not once per process), sampled every 200 ms.
Heavy imports are local so that the limit's pool workers load zarr and numpy only.

Jitter micro-benchmark (single thread, one process): CPU ms per jittered 3 x 640 x 192 triplet of
augment.jitter (one 3x4 affine map, one cv2.transform pass per frame) against the per-op OpenCV chain it
replaced (kept here as `jitter_chain`, HSV round trip for hue), best of N by time.process_time over the
same jittered draws; and how far each lands from torchvision's float path on the rendered frames.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import shutil
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import psutil
import zarr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SIZE = (640, 192)
K = np.array([[0.58 * 640, 0, 319.5], [0, 1.92 * 192, 95.5], [0, 0, 1]])  # KITTI-like, as monodepth2's


# --- data: rendered frames, stored both ways --------------------------------------------------------------


def render_scenes(unique: int) -> dict[str, np.ndarray]:
    from simvodis_data.pipeline.fixtures.render import indoor_path, outdoor_path, render, room_scene, street_scene

    t = np.arange(unique) * 0.1
    out = {}
    for name, scene, path in (("indoor", room_scene(0), indoor_path(t)), ("street", street_scene(0), outdoor_path(t))):
        out[name] = np.stack([render(scene, K, SIZE, c2w)[0] for c2w in path])
    return out


def triplet_list(frames: dict[str, np.ndarray], M: int) -> list[tuple[str, int]]:
    """(scene, centre frame) of each triplet: every centre of every scene in turn, repeated up to M."""
    centres = [(name, i) for name, f in frames.items() for i in range(1, len(f) - 1)]
    return [centres[k % len(centres)] for k in range(M)]


def write_mix(root: Path, frames: dict, triplets: list, S: int, codec) -> Path:
    """The mix contract (docs/FORMAT.md, "Mix folder"): rgb (M, 3, H, W, 3) one triplet a chunk, S a shard."""
    W, H = SIZE
    M = len(triplets)
    group = zarr.open_group(str(root / "triplets.zarr"), mode="w")
    rgb = group.create_array("rgb", shape=(M, 3, H, W, 3), dtype="uint8", chunks=(1, 3, H, W, 3),
                             shards=(S, 3, H, W, 3), compressors=codec, attributes={"shard_triplets": S})
    for s in range(0, M, S):
        rgb[s:s + S] = np.stack([frames[n][i - 1:i + 2] for n, i in triplets[s:s + S]])
    group.create_array("K", shape=(M, 3, 3), dtype="float32", chunks=(S, 3, 3))[:] = np.tile(K, (M, 1, 1))
    (root / "mix.json").write_text(json.dumps({"triplets": M, "shard_triplets": S, "size": list(SIZE)}))
    return root


def dump_jpegs(root: Path, frames: dict) -> Path:
    """One JPEG per frame and a cam.txt per scene, as the research loaders' pre-dumped folders are."""
    from PIL import Image

    for name, f in frames.items():
        (root / name).mkdir(parents=True)
        for i, img in enumerate(f):
            Image.fromarray(img).save(root / name / f"{i:06d}.jpg", quality=92)
        np.savetxt(root / name / "cam.txt", K)
    return root


# --- the three readers -------------------------------------------------------------------------------------


class JpegTriplets:
    """The research-loader way (a map-style dataset: PIL, torchvision transforms, float tensors)."""

    def __init__(self, root: Path, triplets: list):
        self.root, self.triplets = root, triplets

    def __len__(self) -> int:
        return len(self.triplets)

    def __getitem__(self, i: int) -> dict:
        import random

        import torch
        import torchvision.transforms as T
        import torchvision.transforms.functional as TF
        from PIL import Image

        name, c = self.triplets[i]
        K_ = np.loadtxt(self.root / name / "cam.txt").astype(np.float32)
        imgs = [Image.open(self.root / name / f"{c + o:06d}.jpg").convert("RGB") for o in (-1, 0, 1)]
        if random.random() < 0.5:  # one jitter draw for the triplet, as monodepth2
            order, b, con, s, h = T.ColorJitter.get_params((0.8, 1.2), (0.8, 1.2), (0.8, 1.2), (-0.1, 0.1))
            ops = {0: (TF.adjust_brightness, b), 1: (TF.adjust_contrast, con), 2: (TF.adjust_saturation, s),
                   3: (TF.adjust_hue, h)}
            for k in order.tolist():
                fn, v = ops[k]
                imgs = [fn(im, v) for im in imgs]
        if random.random() < 0.5:
            imgs = [im.transpose(Image.FLIP_LEFT_RIGHT) for im in imgs]
            K_[0, 2] = SIZE[0] - 1 - K_[0, 2]
        frames = torch.stack([TF.to_tensor(im) for im in imgs])
        return {"frames": frames, "K": torch.from_numpy(K_), "inv_K": torch.from_numpy(np.linalg.inv(K_))}


_LIMIT_RGB = None


def _limit_open(path: str) -> None:
    global _LIMIT_RGB
    _LIMIT_RGB = zarr.open_group(path, mode="r")["rgb"]


def _limit_read(shard: int) -> int:
    S = _LIMIT_RGB.shards[0]
    return len(_LIMIT_RGB[shard * S:(shard + 1) * S])


def _floor_read(shard: int) -> int:
    """The decoding floor: the shard file in one read, each chunk CRC-checked and decoded, no Zarr."""
    from simvodis_data.pipeline.storage import shards

    lay = shards.layout(_LIMIT_RGB)
    data = (Path(_LIMIT_RGB.store.root) / _LIMIT_RGB.path / shards.shard_key(_LIMIT_RGB, shard)).read_bytes()
    index = shards.decode_index(lay, data[-lay.index_bytes:], len(data))
    out = np.empty(_LIMIT_RGB.shape[1:], np.uint8)
    for offset, nbytes in index[index[:, 0] != shards.EMPTY]:
        shards.decode_chunk(lay, data[int(offset):int(offset + nbytes)], out)
    return int((index[:, 0] != shards.EMPTY).sum())


# --- colour-jitter micro-benchmark --------------------------------------------------------------------------


def jitter_chain(frames: np.ndarray, p, timings: dict | None = None) -> np.ndarray:
    """The jitter augment.jitter replaced: one uint8 OpenCV op per step, clamping after each, hue through HSV."""
    import cv2

    from simvodis_data.pipeline.stream.augment import GREY

    n, H, W, _ = frames.shape
    img = np.ascontiguousarray(frames).reshape(n * H, W, 3)
    for op in p.order:
        t = time.process_time()
        if op == 0:
            img = cv2.convertScaleAbs(img, alpha=p.brightness)
        elif op == 1:
            img = np.concatenate([cv2.addWeighted(f, p.contrast, f, 0.0,
                                                  (1.0 - p.contrast) * float(np.dot(cv2.mean(f)[:3], GREY)))
                                  for f in img.reshape(n, H, W, 3)]).reshape(n * H, W, 3)
        elif op == 2:
            img = cv2.transform(img, (p.saturation * np.eye(3) + (1 - p.saturation) * GREY[None]).astype(np.float32))
        else:
            hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV_FULL)
            ramp = np.arange(256)
            lut = np.stack([(ramp + int(round(p.hue * 256))) % 256, ramp, ramp], -1).astype(np.uint8)
            lut = lut.reshape(256, 1, 3)
            img = cv2.cvtColor(cv2.LUT(hsv, lut), cv2.COLOR_HSV2RGB_FULL)
        if timings is not None:
            timings[op] = timings.get(op, 0.0) + time.process_time() - t
    return img.reshape(n, H, W, 3)


def jitter_affine_hsv(frames: np.ndarray, p) -> np.ndarray:
    """The other way out, for comparison: the affine steps before and after hue as two affine passes, hue kept
    as torchvision's HSV shift (8-bit HSV round trip, as the chain)."""
    import dataclasses

    from simvodis_data.pipeline.stream import augment

    j = p.order.index(3)
    img = np.ascontiguousarray(frames)
    for k, part in enumerate((p.order[:j], p.order[j + 1:])):
        if part:
            img = augment.jitter(img, dataclasses.replace(p, order=part))
        if k == 0:
            img = jitter_chain(img, dataclasses.replace(p, order=(3,)))
    return img


def _torchvision(frames: np.ndarray, p) -> np.ndarray:
    import torch
    import torchvision.transforms.functional as TF

    ops = [TF.adjust_brightness, TF.adjust_contrast, TF.adjust_saturation, TF.adjust_hue]
    x = torch.from_numpy(frames.transpose(0, 3, 1, 2).copy()).float() / 255
    for op in p.order:
        x = torch.stack([ops[op](f, (p.brightness, p.contrast, p.saturation, p.hue)[op]) for f in x])
    return x.numpy().transpose(0, 2, 3, 1) * 255


def micro_jitter(frames: dict, draws: int = 16, repeats: int = 7) -> dict:
    """CPU ms per jittered triplet (best of `repeats` passes over `draws` jittered draws) and the differences
    from torchvision's float path, in grey levels, on rendered 640x192 triplets."""
    import dataclasses

    import cv2
    import torch

    from simvodis_data.pipeline.stream import augment

    cv2.setNumThreads(1)  # as in a stream worker
    torch.set_num_threads(1)
    scenes = list(frames.values())
    triplets = [np.ascontiguousarray(scenes[k % len(scenes)][(k // 2) % (len(scenes[0]) - 2):][:3])
                for k in range(draws)]
    params, k = [], 0
    while len(params) < draws:
        p = augment.draw(0, 0, k)
        k += 1
        if p.jitter:
            params.append(p)

    def best(fn) -> float:
        runs = []
        for _ in range(repeats):
            t = time.process_time()
            for tri, p in zip(triplets, params):
                fn(tri, p)
            runs.append(time.process_time() - t)
        return min(runs) / draws * 1e3

    out = {"affine": best(augment.jitter), "chain": best(jitter_chain), "affine_hsv": best(jitter_affine_hsv)}
    per_op = {}
    for _ in range(repeats):  # per-op CPU of the chain: mean over the passes (a step's share, not a best case)
        for tri, p in zip(triplets, params):
            jitter_chain(tri, p, per_op)
    out["chain_ops"] = {name: per_op[i] / (repeats * draws) * 1e3
                        for i, name in enumerate(("brightness", "contrast", "saturation", "hue"))}
    diffs = {"affine (now), all four steps": [], "chain (before), all four": [], "affine + HSV hue, all four": [],
             "affine (now), hue forced to 0": [], "affine (now), hue step only": [],
             "no hue step at all, against torchvision's hue step only (= what that step changes)": [],
             "(what our hue step alone changes, against the input)": []}
    for tri, p in zip(triplets, params):
        ref = _torchvision(tri, p)
        diffs["affine (now), all four steps"].append(np.abs(augment.jitter(tri, p) - ref).mean())
        diffs["chain (before), all four"].append(np.abs(jitter_chain(tri, p) - ref).mean())
        diffs["affine + HSV hue, all four"].append(np.abs(jitter_affine_hsv(tri, p) - ref).mean())
        q = dataclasses.replace(p, hue=0.0)
        diffs["affine (now), hue forced to 0"].append(np.abs(augment.jitter(tri, q) - _torchvision(tri, q)).mean())
        h = dataclasses.replace(p, brightness=1.0, contrast=1.0, saturation=1.0)
        ref_h = _torchvision(tri, h)
        diffs["affine (now), hue step only"].append(np.abs(augment.jitter(tri, h) - ref_h).mean())
        diffs["no hue step at all, against torchvision's hue step only (= what that step changes)"].append(
            np.abs(tri.astype(np.float32) - ref_h).mean())
        diffs["(what our hue step alone changes, against the input)"].append(
            np.abs(augment.jitter(tri, h).astype(np.float32) - tri).mean())
    out["diff"] = {name: float(np.mean(v)) for name, v in diffs.items()}
    out["mean_abs_hue"] = float(np.mean([abs(p.hue) for p in params]))
    return out


def format_micro(m: dict) -> str:
    ops = ", ".join(f"{name} {ms:.2f}" for name, ms in m["chain_ops"].items())
    lines = ["Colour jitter, CPU ms per jittered 3 x 640 x 192 triplet (single thread, best of 7 passes over 16 "
             "draws):",
             "", "| jitter | CPU ms/jittered triplet |", "| --- | --- |",
             f"| per-op OpenCV chain, hue via HSV (before; per step: {ops}) | {m['chain']:.2f} |",
             f"| one 3x4 affine map, cv2.transform (now) | {m['affine']:.2f} |",
             f"| for comparison: affine steps around torchvision's HSV hue | {m['affine_hsv']:.2f} |", "",
             f"Mean |difference| from torchvision's float path, grey levels, on the same draws (mean |hue| "
             f"{m['mean_abs_hue']:.3f}):", "", "| what | grey levels |", "| --- | --- |"]
    lines += [f"| {name} | {v:.2f} |" for name, v in m["diff"].items()]
    return "\n".join(lines) + "\n"


# --- measurement -------------------------------------------------------------------------------------------


class Meter:
    """CPU seconds of this process and its children between start() and stop(), less the meter's own (reading
    /proc/*/smaps is not free); peak PSS of them all."""

    def __init__(self):
        self.me = psutil.Process()
        self.peak = 0
        self.own_cpu = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)

    def _procs(self) -> list[psutil.Process]:
        return [self.me] + self.me.children(recursive=True)

    def _cpu(self) -> dict[int, float]:
        out = {}
        for p in self._procs():
            try:
                t = p.cpu_times()
                out[p.pid] = t.user + t.system
            except psutil.Error:
                pass
        return out

    def _poll(self) -> None:
        t0 = time.thread_time()
        while not self._stop.wait(0.2):
            total = 0
            for p in self._procs():
                try:
                    total += p.memory_full_info().pss
                except psutil.Error:
                    pass
            self.peak = max(self.peak, total)
        self.own_cpu = time.thread_time() - t0

    def start(self) -> None:
        self.t0, self.cpu0 = time.perf_counter(), self._cpu()
        self._thread.start()

    def stop(self) -> tuple[float, float, int]:
        wall = time.perf_counter() - self.t0
        self._stop.set()
        self._thread.join()
        cpu1 = self._cpu()
        return wall, sum(v - self.cpu0.get(pid, 0.0) for pid, v in cpu1.items()) - self.own_cpu, self.peak


def through_loader(dataset, workers: int, batch: int, shuffle: bool | None) -> dict:
    import torch

    kw = {"shuffle": True} if shuffle else {}
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch, num_workers=workers, persistent_workers=True,
                                         multiprocessing_context="spawn", **kw)
    meter = Meter()
    it = iter(loader)
    next(it)  # workers started and warm: the clock starts here
    meter.start()
    n = sum(len(b["frames"]) for b in it)
    wall, cpu, peak = meter.stop()  # before the persistent workers exit
    del it, loader
    return {"triplets": n, "seconds": wall, "cpu": cpu, "rss": peak}


def limit(path: Path, shards: int, workers: int, S: int, read=_limit_read) -> dict:
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_limit_open, initargs=(str(path / "triplets.zarr"),)) as pool:
        list(pool.map(read, range(min(workers, shards))))  # warm: started, zarr imported, store open
        meter = Meter()
        meter.start()
        n = sum(pool.map(read, range(shards)))
        wall, cpu, peak = meter.stop()
    return {"triplets": n, "seconds": wall, "cpu": cpu, "rss": peak}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--triplets", type=int, default=512)
    ap.add_argument("--unique", type=int, default=18, help="rendered frames per scene")
    ap.add_argument("--shard-triplets", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--micro-only", action="store_true", help="only the colour-jitter micro-benchmark")
    args = ap.parse_args()
    if args.micro_only:
        print(format_micro(micro_jitter(render_scenes(args.unique))))
        return
    import torch

    from simvodis_data.pipeline.stream.loader import TripletStream

    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="stream_bench_"))
    try:
        frames = render_scenes(args.unique)
        triplets = triplet_list(frames, args.triplets)
        jpegs = dump_jpegs(tmp / "jpeg", frames)
        rows = []
        from simvodis_data.pipeline.storage.shards import MIX_CODEC as CODEC

        for codec_name, codec in (("Blosc zstd 1 bitshuffle + crc32c (the mix's)", CODEC), ("none", None)):
            mix = write_mix(tmp / f"mix_{len(rows)}", frames, triplets, args.shard_triplets, codec)
            shards = -(-args.triplets // args.shard_triplets)
            lim = limit(mix, shards, args.workers, args.shard_triplets)
            floor = limit(mix, shards, args.workers, args.shard_triplets, _floor_read)
            plain = through_loader(TripletStream(mix, seed=0, augment=False, batch_size=args.batch), args.workers,
                                   args.batch, None)
            ours = through_loader(TripletStream(mix, seed=0, augment=True, batch_size=args.batch), args.workers,
                                  args.batch, None)
            rows.append((codec_name, lim, floor, plain, ours))
        base = through_loader(JpegTriplets(jpegs, triplets), args.workers, args.batch, True)
        report = format_report(args, base, rows, jpegs) + "\n" + format_micro(micro_jitter(frames))
        print(report)
        if args.out:
            args.out.write_text(report)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def format_report(args, base: dict, rows: list, jpegs: Path) -> str:
    def line(name: str, r: dict) -> str:
        rate = r["triplets"] / r["seconds"]
        return f"| {name} | {rate:.0f} | {r['cpu'] / r['triplets'] * 1e3:.1f} | {r['rss'] / 2**20:.0f} |"

    jpeg_bytes = sum(p.stat().st_size for p in jpegs.rglob("*.jpg")) / len(list(jpegs.rglob("*.jpg")))
    out = [f"Machine: {psutil.cpu_count()} CPU cores ({psutil.cpu_count(logical=False)} physical), "
           f"{psutil.virtual_memory().total / 2**30:.0f} GiB. {args.triplets} triplets at {SIZE[0]}x{SIZE[1]}, "
           f"{args.workers} DataLoader workers (spawn), batch {args.batch}, shards of {args.shard_triplets}; "
           f"JPEG quality 92, {jpeg_bytes / 1e3:.0f} kB a frame. All data in the page cache.", "",
           f"Load average at the end: {' '.join(f'{v:.1f}' for v in psutil.getloadavg())}.", "",
           "| reader | triplets/s | CPU ms/triplet | peak PSS MiB |", "| --- | --- | --- | --- |",
           line("baseline (JPEG + PIL + torchvision)", base)]
    for codec_name, lim, floor, plain, ours in rows:
        out += [line(f"limit, mix codec {codec_name}", lim), line(f"decoding floor, {codec_name}", floor),
                line(f"ours, augment=False, {codec_name}", plain), line(f"ours, augment=True, {codec_name}", ours)]
    out.append("")
    rate = lambda r: r["triplets"] / r["seconds"]  # noqa: E731
    for codec_name, lim, floor, plain, ours in rows:
        out.append(f"- {codec_name}: ours / baseline = {rate(ours) / rate(base):.2f}x, ours / limit = "
                   f"{rate(ours) / rate(lim):.2f} (without augmentation {rate(plain) / rate(lim):.2f}); CPU ms/triplet "
                   f"ours / limit = {ours['cpu'] / ours['triplets'] / (lim['cpu'] / lim['triplets']):.2f}; "
                   f"ours / decoding floor = {rate(ours) / rate(floor):.2f}")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    main()
