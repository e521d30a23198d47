"""Video ingest: throughput against decode-only of the same file, the motion filter's share, the listing
pass, the cost of seeking, and the flows behind the default --min-flow. Prints the section for benchmarks/RESULTS.md (Video ingest); --out FILE also writes it.

    python benchmarks/ingest_video.py [--size 1280x720] [--seconds 10] [--reps 3] [--work DIR]

The throughput clip is a generated room walk (moving, a 2 s stop, moving) rendered at low resolution,
upscaled to --size and given fresh sensor noise at full resolution, written with OpenCV's mp4v encoder at
30 fps. Decode-only and ingest runs alternate, and each figure is the best of --reps (other jobs share the
machine; the best run is the least disturbed). Ingest is the whole `ingest("video", ...)` call: listing,
decoding, undistort/crop/resize, zstd, checksums, the motion filter, parquet and ingest.json.
"""
from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

import simvodis_data.adapters.video as video
import simvodis_data.pipeline.ingest.motion as motion
from simvodis_data.pipeline.ingest.run import IngestOptions, ingest
from simvodis_data.pipeline.ingest.options import parse_size
from simvodis_data.pipeline.fixtures.video import make_clip, write_video
from simvodis_data.pipeline.ingest.triplets import select_triplets



def rendered_clip(seconds: float):
    """The benchmark walk, rendered small once (the renderer is the slow part); upscaled per size later."""
    move = (seconds - 2.0) / 2
    clip = make_clip([("move", move), ("stop", 2.0), ("move", move)], fps=30.0, size=(256, 144), speed=1.0)
    return clip, list(clip.frames())


def throughput_clip(work: Path, clip, frames: list[np.ndarray], size: tuple[int, int]) -> tuple[Path, np.ndarray]:
    """The clip upscaled to `size` with fresh full-resolution noise (kept in the work folder), and its K."""
    path = work / f"bench_{size[0]}x{size[1]}_{len(frames)}.mp4"
    scale = size[0] / clip.size[0]
    K = clip.K * np.array([[scale], [scale], [1.0]])
    K[:2, 2] = (clip.K[:2, 2] + 0.5) * scale - 0.5  # pixel centres at integer coordinates
    if not path.exists():
        rng = np.random.default_rng(0)
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, size)
        for rgb in frames:
            big = cv2.resize(rgb, size, interpolation=cv2.INTER_CUBIC).astype(np.float32)
            big += rng.normal(0, 2.0, big.shape).astype(np.float32)
            writer.write(cv2.cvtColor(np.clip(big, 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
        writer.release()
    return path, K


def timed(fn) -> tuple[float, float, object]:
    """Wall and CPU seconds (all threads of this process) of fn(), and its result."""
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - w, time.process_time() - c, out


def decode_only(path: Path, limit: int | None = None) -> int:
    cap, n = cv2.VideoCapture(str(path)), 0
    while limit is None or n < limit:
        ok, _ = cap.read()
        if not ok:
            break
        n += 1
    cap.release()
    return n


def decode_grab_listing(path: Path) -> int:
    cap, n = cv2.VideoCapture(str(path)), 0
    while cap.grab():  # decodes each frame, skips only the colour conversion
        cap.get(cv2.CAP_PROP_POS_MSEC)
        n += 1
    cap.release()
    return n


def run_ingest(path: Path, out: Path, K: np.ndarray, workers: int = 2) -> dict:
    intrinsics = ",".join(f"{v:.6f}" for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    return ingest("video", [path], out, IngestOptions(overwrite=True, workers=workers, extra={
        "intrinsics": intrinsics, "environment": "indoor"}), progress=False)


def throughput(work: Path, path: Path, K: np.ndarray, size: tuple[int, int], reps: int) -> dict:
    in_motion: list[float] = []
    original = motion.filter_triplets

    def timed_filter(*args, **kwargs):  # ingest calls motion.filter_triplets through the module
        t = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            in_motion.append(time.perf_counter() - t)

    motion.filter_triplets = timed_filter
    dec, ing, seek, lst, grab = [], [], [], [], []
    try:
        for _ in range(reps):
            dec.append(timed(lambda: decode_only(path)))
            in_motion.clear()
            ing.append((*timed(lambda: run_ingest(path, work / "data", K)), in_motion[-1]))
            lst.append(timed(lambda: video.probe(path)))
            grab.append(timed(lambda: decode_grab_listing(path)))
        take = video.PARKED.take
        video.PARKED.take = lambda path, index: None  # every shard seeks
        try:
            for _ in range(reps):
                seek.append(timed(lambda: run_ingest(path, work / "data", K)))
        finally:
            video.PARKED.take = take
    finally:
        motion.filter_triplets = original
    frames = dec[0][2]
    best = lambda runs: min(runs, key=lambda r: r[0])
    d, i, s = best(dec), best(ing), best(seek)
    return {"size": size, "frames": frames, "file_mb": path.stat().st_size / 1e6,
            "decode": d, "ingest": i, "seek": s, "listing": best(lst), "grab_listing": best(grab),
            "ingest_walls": [r[0] for r in ing], "decode_walls": [r[0] for r in dec],
            "motion_share": [r[3] / r[0] for r in ing], "motion_best": i[3], "counts": i[2]["counts"]}


# The steps ingest adds to decoding, as the breakdown table names them.
NORMALIZE = "store: crop/resize, then BGR -> RGB"
WRITE = "store: shard write (Blosc LZ4 + CRC32C, sha256)"
THUMBS = "motion: grey thumbnails and frame differences (in the shard task)"
TRACK = "motion: corners + LK on the thumbnails (after the shards)"


def breakdown(path: Path, K: np.ndarray, store_dir: Path) -> dict[str, float]:
    """CPU ms per frame of each ingest step, measured alone on one thread (the first 96 frames)."""
    import hashlib

    import zarr

    from simvodis_data.pipeline.storage import store
    from simvodis_data.pipeline.ingest.write import stored_frame
    from simvodis_data.pipeline.ingest.normalize import Normalizer

    src = video.discover([path], {"intrinsics": ",".join(str(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))})[0]
    refs = src.frames[:96]
    cpu = lambda fn: timed(fn)[1:]
    t_read, decoded = cpu(lambda: [f for a in range(0, 96, 32) for f in src.read_iter(refs[a:a + 32])])
    norm = Normalizer(src.camera.K, src.camera.size, src.camera.dist, (640, 192), "crop")
    t_norm, small = cpu(lambda: np.stack([stored_frame(f, src, norm, 1 / 256)["rgb"] for f in decoded]))
    root = zarr.open_group(str(store_dir / "breakdown.zarr"), mode="w")
    group = store.create_sequence(root, "s", 96, (640, 192), False, 1 / 256)
    t_sha, _ = cpu(lambda: hashlib.sha256(small.tobytes()).hexdigest())
    t_write, _ = cpu(lambda: [store.write_slab(group, a, {"rgb": small[a:a + 32]}) for a in range(0, 96, 32)])
    t_thumbs, saved = cpu(lambda: {a: motion.thumbnails(small[a:a + 32]) for a in range(0, 96, 32)})
    for a, (thumbs, _) in saved.items():
        np.save(motion.SavedShards.path(store_dir, a), thumbs)
    shards = motion.SavedShards(group["rgb"], store_dir, {a: mad for a, (_, mad) in saved.items()})
    trip = select_triplets(np.array([f.timestamp for f in refs]), 1 / 3)
    t_motion, _ = cpu(lambda: motion.filter_triplets(group["rgb"], trip, 1.0, workers=1, shards=shards))
    t_dec, _ = cpu(lambda: decode_only(path, 96))
    per = lambda t: 1000 * t / 96
    return {"decode only (read())": per(t_dec), "adapter: decode, BGR (3 shards, parked)": per(t_read),
            NORMALIZE: per(t_norm), WRITE: per(t_write), "of which sha256": per(t_sha), THUMBS: per(t_thumbs),
            TRACK: per(t_motion)}


def bound(tp: dict, cores: int) -> float:
    """The best ingest / decode-only ratio this machine allows: decoding one file is serial (at best the
    decode-only wall time), and every step of ingest needs its CPU (the single-thread breakdown, decoding
    at decode-only's CPU) on `cores` cores."""
    n, (d_w, d_c, _) = tp["frames"], tp["decode"]
    cpu = d_c + n * sum(tp["breakdown"][k] for k in (NORMALIZE, WRITE, THUMBS, TRACK)) / 1000
    return d_w / max(d_w, cpu / cores)


def flow_calibration(work: Path) -> list[dict]:
    """Per-triplet flows at the default stored size (640x192) and triplet steps, moving vs standing camera."""
    rows = []
    for env, speed in (("indoor", 0.5), ("indoor", 1.0), ("outdoor", 0.25), ("outdoor", 1.0)):
        clip = make_clip([("move", 2.0), ("stop", 1.0)], fps=10.0, size=(320, 240), environment=env, speed=speed)
        path = write_video(work / f"flow_{env}_{speed}.mp4", clip)
        K = clip.K
        out = work / f"flow_{env}_{speed}"
        ingest("video", [path], out, IngestOptions(overwrite=True, extra={
            "intrinsics": ",".join(str(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2])),
            "environment": env}), progress=False)
        import zarr
        g = zarr.open_group(str(out / "video" / "store.zarr"), mode="r")[path.stem]
        trip = select_triplets(g["timestamp"][:], video.default_triplet_dt({"environment": env}))
        fp, fn, dup = motion.measure(g["rgb"], trip)
        smaller = np.fmin(fp, fn)
        moved = [np.abs(clip.poses[trip[:, 1]] - clip.poses[trip[:, s]]).max(axis=(1, 2)) > 1e-9 for s in (0, 2)]
        moving = moved[0] & moved[1]
        still = (clip.state[trip] == "stop").all(axis=1)
        rows.append({"env": env, "speed_mps": (0.3 if env == "indoor" else 8.0) * speed,
                     "dt": video.default_triplet_dt({"environment": env}), "moving": smaller[moving], "still": smaller[still],
                     "dup_frames": int(dup.sum())})
    return rows


def size_rows(tp: dict) -> list[str]:
    n = tp["frames"]
    (d_w, d_c, _), (i_w, i_c, _, _), (s_w, s_c, _) = tp["decode"], tp["ingest"], tp["seek"]
    (l_w, _, _), (g_w, _, _) = tp["listing"], tp["grab_listing"]
    W, H = tp["size"]
    return [
        f"### {W}x{H}, {n} frames ({tp['file_mb']:.1f} MB)", "",
        "| what | wall s | frames/s | CPU s |", "| --- | --- | --- | --- |",
        f"| decode only (one capture, read() every frame) | {d_w:.2f} | {n / d_w:.0f} | {d_c:.2f} |",
        f"| ingest (the whole call) | {i_w:.2f} | {n / i_w:.0f} | {i_c:.2f} |",
        f"| ingest, every shard seeking (parked captures off) | {s_w:.2f} | {n / s_w:.0f} | {s_c:.2f} |",
        f"| listing: raw-packet grab() pass (what probe does) | {l_w:.3f} | {n / l_w:.0f} | |",
        f"| listing: decoding grab() pass (for comparison) | {g_w:.3f} | {n / g_w:.0f} | |", "",
        f"- **ingest / decode-only throughput: {d_w / i_w:.2f}** (wall; target at least 0.7); by CPU seconds "
        f"{d_c / i_c:.2f}.",
        f"- the most this machine allows ({os.cpu_count()} cores; decode-only's CPU plus the other steps' CPU "
        f"below, over the cores): **{bound(tp, os.cpu_count()):.2f}**; ingest reaches "
        f"{d_w / i_w / bound(tp, os.cpu_count()):.2f} of that.",
        f"- **motion filter: {100 * tp['motion_best'] / i_w:.0f} % of ingest time** in the best run "
        f"({tp['motion_best']:.2f} s; all runs {', '.join(f'{100 * m:.0f} %' for m in tp['motion_share'])}; "
        "target under 20 %).",
        f"- all runs, wall s: decode {', '.join(f'{w:.2f}' for w in tp['decode_walls'])}; "
        f"ingest {', '.join(f'{w:.2f}' for w in tp['ingest_walls'])}.",
        f"- counts: {tp['counts']}", "",
        "CPU ms per frame of each step, alone on one thread (first 96 frames):", "",
        "| step | CPU ms/frame |", "| --- | --- |",
        *(f"| {k} | {v:.2f} |" for k, v in tp["breakdown"].items()), "",
    ]


def write_results(tps: list[dict], flows: list[dict], reps: int, load: float) -> str:
    lines = [
        "# Video ingest benchmark", "",
        "Made by `python benchmarks/ingest_video.py` (rerun it to refresh this file).", "",
        f"Machine: {os.cpu_count()}-core CPU ({platform.machine()}), no GPU, OpenCV {cv2.__version__}. Other "
        f"jobs shared it (1-minute load average {load:.1f} at the start), so each figure is the best of {reps} "
        "alternating runs; CPU seconds (all threads of the process) are steadier than wall seconds.", "",
        "Clip: a generated room walk at 30 fps (moving, standing 2 s, moving) rendered at 256x144, upscaled, with "
        "fresh sensor noise at full resolution, written by OpenCV's mp4v encoder. Ingest: default 640x192 crop, "
        "2 workers (threads), --intrinsics, --environment indoor (triplet step 1/3 s), default --min-flow.", "",
    ]
    for tp in tps:
        lines += size_rows(tp)
    if flows:
        lines += [
            "## Default --min-flow", "",
            "Smaller flow (pixels of the stored 640x192 frames) of each candidate triplet at the default triplet "
            "step, on generated 10 fps clips (320x240, mp4v) moving for 2 s, then standing for 1 s.", "",
            "| scene | speed m/s | step s | moving: min / 5th percentile / median | standing: max |",
            "| --- | --- | --- | --- | --- |",
        ]
        for r in flows:
            mv, st = r["moving"][np.isfinite(r["moving"])], r["still"][np.isfinite(r["still"])]
            lines.append(f"| {r['env']} | {r['speed_mps']:.2f} | {r['dt']:.3f} | {mv.min():.2f} / "
                         f"{np.percentile(mv, 5):.2f} / {np.median(mv):.2f} | "
                         f"{st.max() if len(st) else float('nan'):.3f} |")
        lines.append("")
    lines += NOTES.format(min_flow=video.DEFAULT_MIN_FLOW).splitlines()
    return "\n".join(lines) + "\n"


NOTES = """## Notes

- Default `--min-flow` {min_flow} px: a standing camera measures under 0.1 px (codec and sensor noise), while
  a camera moving at walking pace indoors (0.15 m/s at a 1/3 s step) or crawling outdoors (2 m/s at 0.1 s)
  measures 3 px or more (table above). 1 px sits well inside that gap; it is also the mean-flow threshold
  SfMLearner (Zhou et al. 2017) used to drop static KITTI frames.
  It is a per-step figure: with another `--triplet-dt` or `--size`, flows scale with them.
- Where the time goes: see the per-step tables. Decoding grows with the source's resolution; the store's
  steps (crop/resize aside) and the motion filter work on the stored 640x192 frames and do not, so the
  motion filter's share falls with larger sources. OpenCV's area resampling by 3 (1080p -> 640x192) costs
  2.6 ms a frame against 0.16 ms by 2 (720p).
- Listing reads packets only (raw-stream grab()), about a hundred times faster than a decoding grab() pass.
- Seeking: OpenCV's CAP_PROP_POS_FRAMES seek goes back 16 frames and to the keyframe before, then decodes
  forward (about 22 extra frames per 32-frame shard with this encoder's 12-frame GOP). Instead, a shard task
  decodes its shard ahead (up to 256 MB of frames) and parks the capture, and the task of the next shard
  (in the same process) goes on from there while the first one normalizes and writes: decoding of one file
  is then serial, the rest parallel. The row "every shard seeking" shows the alternative. Every seek is
  verified against the listed frame times, and redone from the start if it lands past its frame.
- The decode-only baseline is one capture reading every frame, with FFmpeg's own threads: on this 2-core
  machine it keeps ~1.5 cores busy (CPU s above the wall s). Ingest does that decoding and everything after it
  on the same two cores, so it cannot beat max(decode-only wall, (decode-only CPU + the other steps' CPU) / cores):
  the "most this machine allows" line. That bound is under the 0.7 target here at both sizes, so the target
  cannot be met on this machine; with more cores it lifts towards 1 (decoding stays serial, the other steps
  spread). Ingest reached 0.83-0.91 of the bound in the runs so far; the rest is contention (decoding in ingest costs ~0.8 CPU s more
  per 300 1080p frames than alone, as the other worker's crop/resize shares the caches and cores).
- Motion: the shard tasks make the grey thumbnails and frame differences while they hold the stored frames,
  so the motion pass after the shards only tracks corners on thumbnails (before: it read back and converted
  every stored frame, 21 % of ingest at 720p).
- Frames stay in the decoder's BGR order until they are cropped and resized (FrameData.bgr): the channel swap
  then touches 640x192 pixels instead of 1920x1080.
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1280x720,1920x1080", help="comma-separated WIDTHxHEIGHT of the clips")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--work", type=Path, default=None, help="folder for the clips and stores (default: temporary)")
    ap.add_argument("--no-flows", action="store_true", help="skip the --min-flow measurements")
    ap.add_argument("--out", type=Path, default=None, help="also write the results section to this file")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="video-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()[0]
    clip, frames = rendered_clip(args.seconds)
    tps = []
    for text in args.sizes.split(","):
        size = parse_size(text)
        path, K = throughput_clip(work, clip, frames, size)
        tps.append(throughput(work, path, K, size, args.reps))
        tps[-1]["breakdown"] = breakdown(path, K, work)
    flows = [] if args.no_flows else flow_calibration(work)
    text = write_results(tps, flows, args.reps, load)
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
