"""`simvodis-data inspect PATH --html`: one self-contained HTML page that says whether a store or a mix is fit to
train on; this module writes the page and a store's part of it (a mix's is qa_mix.py, the HTML kit html_kit.py).
Pictures are inline PNGs, charts inline SVG: the page needs no network and opens from disk; it may be read from
and written to an fsspec URL.

A store's page: the dataset card (adapter, version, licence, citation, sources and their listing fingerprints,
split counts, the test-scene facts the leakage guard uses), then per sequence its camera and steps, thumbnails
with depth and a colour bar in metres, the depth's valid fraction and histogram, timestamp gaps, pose jumps
(speed and rotation outliers flagged), the triplets' motion, a geometric self-check (each triplet's centre
warped into its neighbours with the stored depth, pose and K) and the frames skipped.

Only a few frames are read per sequence (thumbnails, depth samples, self-check triplets); timestamps and poses
are read whole. benchmarks/RESULTS.md has its cost against the ingest's.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import zarr
from tqdm import tqdm

from ... import adapters
from ..storage import checked, location
from ...core import durable, pictures
from ...core.errors import InputError, MissingInput, UsageError
from ..storage.store import read_depth
from . import html_kit
from .html_kit import MARK

PAGE = "qa.html"
PAGE_HEAD = 1 << 16  # the mark sits within this many bytes of a page's start (after the title and style)
OWNERS = ("ingest.json", "mix.json", "run.json")  # a folder holding one is a store's, a mix's or a run's
OWNED = {"ingest.json", "mix.json", "run.json", "frames.parquet", "triplets.parquet", "manifest.parquet",
         "metrics.jsonl", "val.jsonl", "preview.png", "motion.png", "store.zarr", "triplets.zarr", "partial",
         "checkpoints"}
THUMBNAILS = 6  # frames shown per sequence
DEPTH_SAMPLES = 24  # frames whose depth is read for the valid fraction and histogram
CHECKS = 3  # triplets of the geometric self-check per sequence
GAP = 1.5  # a step longer than this many times the median step is a gap
OUTLIER_MADS = 6.0  # a speed or rotation rate this many robust deviations above the median is flagged


def write_page(path: str | Path, page: str | None = None, storage_options: dict | None = None,
               progress: bool = True) -> str:
    """Write the QA page of a store (DATA/<dataset>) or a mix folder; returns where it went (default
    PATH/qa.html). Both may be fsspec URLs."""
    storage_options = storage_options or {}
    url = str(path)
    fs, root = location.fs_of(url, storage_options)
    start = time.perf_counter()
    target = page or location.join(url, PAGE)
    tfs, tpath = _writable(target, storage_options, lambda tfs, tpath: check_page(tfs, tpath, target))
    if fs.exists(location.join(root, "mix.json")):
        from .qa_mix import mix_page

        title, body = mix_page(url, fs, root, storage_options, progress)
    elif fs.exists(location.join(root, "ingest.json")):
        title, body = _store_page(url, fs, root, storage_options, progress)
    else:
        raise MissingInput(url, "neither a store (ingest.json) nor a mix (mix.json)")
    text = html_kit.document(title, body, time.perf_counter() - start)
    _writable(target, storage_options, lambda tfs, tpath: location.write_whole(tfs, tpath, text.encode()))
    return target


def _writable(target: str, storage_options: dict, act):
    """act(fs, path) at the page's place, its failure one line: (fs, path)."""
    try:
        tfs, tpath = location.fs_of(target, storage_options)
        act(tfs, tpath)
        return tfs, tpath
    except InputError:
        raise
    except Exception as exc:  # OSError, an object store's or a web server's own: the page cannot go there
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise location.fault_of(exc, target) or InputError(target, f"cannot write the page here ({why})") from None


def check_page(fs, path: str, shown: str) -> None:
    """The page replaces only a page written earlier, and never lands among a store's, a mix's or a run's own
    files: not on one (ingest.json, a checkpoint), and not inside their folders (store.zarr/, checkpoints/)."""
    if fs.isdir(path):
        raise UsageError(f"--page {shown}: is a folder; give the page's file name")
    if fs.exists(path):
        with fs.open(path, "rb") as f:
            head = f.read(PAGE_HEAD)
        if MARK.encode() not in head:
            raise UsageError(f"--page {shown}: exists and is not a QA page that inspect --html wrote; give another "
                             "file name, or move it away")
    if not location.is_local(fs):
        return  # an object store's listing costs a request per level: the existing-file check above stands
    here = Path(path).resolve()
    probe = durable.temp_name(here)  # a place that cannot take the page fails now, not after the page is made
    probe.write_bytes(b"")
    probe.unlink()
    for folder in here.parents:
        owner = next((m for m in OWNERS if (folder / m).is_file()), None)
        if owner is not None and (folder != here.parent or here.name in OWNED or here.name.endswith(".lock")):
            raise UsageError(f"--page {shown}: lies among the files of the folder {folder} ({owner}); write the "
                             f"page beside them, e.g. {folder / PAGE}")


# --- a store ----------------------------------------------------------------------------------------------


def _store_page(url: str, fs, root: str, storage_options: dict, progress: bool) -> tuple[str, str]:
    info = json.loads(fs.cat_file(location.join(root, "ingest.json")))
    group = zarr.open_group(location.join(url, "store.zarr"), mode="r", **location.zarr_options(url, storage_options))
    frames = pq.read_table(fs.open(location.join(root, "frames.parquet"), "rb"),
                           columns=["sequence", "frame", "split"]).to_pandas()
    trips = pq.read_table(fs.open(location.join(root, "triplets.parquet"), "rb")).to_pandas()
    names = sorted(group.group_keys())
    parts = [_card(info, {n: dict(group[n].attrs) for n in names}, frames, trips)]
    for name in tqdm(names, desc="qa page", unit="sequence", disable=not progress, dynamic_ncols=True):
        parts.append(_sequence(name, group[name], trips[trips["sequence"] == name],
                               info.get("sequences", {}).get(name, {})))
    return f"{info.get('dataset')}: store QA", "\n".join(parts)


def _card(info: dict, attrs: dict[str, dict], frames, trips) -> str:
    name = info.get("adapter", "")
    adapter = adapters.get(name) if name in adapters.names() else None
    c = info.get("counts", {})
    facts = [("dataset", info.get("dataset")), ("adapter", f"{name} version {info.get('adapter_version')}"),
             ("licence", getattr(adapter, "LICENCE", "not recorded by the adapter")),
             ("citation", getattr(adapter, "CITATION", "not recorded by the adapter")),
             ("ingest options", json.dumps(info.get("options", {}))),
             ("counts", ", ".join(f"{k} {v}" for k, v in c.items()))]
    split_rows = []
    for split in sorted(set(frames["split"]) | set(trips["split"] if len(trips) else [])):
        split_rows.append({"split": split, "frames": int((frames["split"] == split).sum()),
                           "triplets": int((trips["split"] == split).sum()) if len(trips) else 0})
    seq_rows = [{"sequence": n, "source": a.get("source"), "listing fingerprint": a.get("fingerprint"),
                 "test scene (the guard's fact)": "yes: " + str(a.get("test_scene_reason")) if a.get("test_scene")
                 else "no", "derived from": ", ".join(map(str, a.get("derived_from") or [])) or "-"}
                for n, a in attrs.items()]
    return (f"<h2>Dataset card</h2>{html_kit.facts(facts)}<h3>Splits</h3>{html_kit.table(split_rows)}"
            f"<h3>Sources</h3>{html_kit.table(seq_rows)}")


def _sequence(name: str, g, trips, record: dict) -> str:
    a = dict(g.attrs)
    arrays = set(g.array_keys())  # once: each membership test is a store request
    n = int(a.get("frames", g["timestamp"].shape[0]))
    K = np.asarray(a["K"], float)
    t = np.asarray(checked.read(g, "timestamp", slice(None)), float)
    pose = np.asarray(checked.read(g, "pose", slice(None)), float) if "pose" in arrays else None
    has_depth = "depth" in arrays
    facts = [("frames", n), ("triplets", len(trips)), ("stored size", "x".join(map(str, a.get("size", [])))),
             ("K (fx fy cx cy)", f"{K[0, 0]:.2f} {K[1, 1]:.2f} {K[0, 2]:.2f} {K[1, 2]:.2f}"),
             ("frame rate", f"{a.get('fps')} fps"), ("triplet step", f"{a.get('triplet_dt')} s"),
             ("environment", a.get("environment")), ("depth", "yes" if has_depth else "no"),
             ("pose", "yes" if pose is not None else "no")]
    parts = [f"<section><h2>{html_kit.escape(name)}</h2>{html_kit.facts(facts)}", _thumbnails(g, n, has_depth)]
    if has_depth:
        parts.append(_depth_stats(g, n))
    parts.append(_timestamps(t))
    if pose is not None:
        parts.append(_pose_jumps(t, pose))
    parts.append(_motion(trips, pose))
    if has_depth and pose is not None and len(trips):
        parts.append(_self_check(g, trips, pose, K))
    skipped = record.get("skipped") or []
    parts.append(f"<h3>Frames skipped: {len(skipped)}</h3>"
                 + (html_kit.table([{"why": s} for s in skipped[:50]]) if skipped else "<p>none</p>") + "</section>")
    return "\n".join(parts)


def _thumbnails(g, n: int, has_depth: bool) -> str:
    picks = np.unique(np.linspace(0, n - 1, min(THUMBNAILS, n)).round().astype(int))
    rgb = checked.read(g, "rgb", picks)
    depth = read_depth(g, picks) if has_depth else None
    cells = []
    for k, frame in enumerate(rgb):
        cell = pictures.titled(html_kit.fit(frame[..., ::-1]), f"frame {picks[k]}")
        if depth is not None:
            coloured, top = pictures.inverse_depth_colours(depth[k])
            bar = pictures.colour_bar(cell.shape[0] - pictures.TEXT_HEIGHT, 1e-6, top, "depth m", inverse=True)
            below = pictures.titled(pictures.with_bar(html_kit.fit(coloured), bar), "depth (black: unknown)")
            cell = np.concatenate([pictures.pad_to(cell, below.shape[1]), below], 0)
        cells.append(cell)
    imgs = "".join(html_kit.image(c, f"frame {p}") for c, p in zip(cells, picks))
    return f"<h3>Frames{' and depth' if depth is not None else ''}</h3><div class=strip>{imgs}</div>"


def _depth_stats(g, n: int) -> str:
    picks = np.unique(np.linspace(0, n - 1, min(DEPTH_SAMPLES, n)).round().astype(int))
    depth = read_depth(g, picks)
    valid = (depth > 0).reshape(len(picks), -1).mean(1)
    values = depth[depth > 0]
    top = float(np.percentile(values, 99.5)) if values.size else 1.0
    counts, edges = np.histogram(np.clip(values, 0, top), bins=40, range=(0, top))
    low = [int(p) for p, v in zip(picks, valid) if v < 0.5]
    return (f"<h3>Depth</h3><p>valid fraction over {len(picks)} sampled frames: mean {valid.mean():.1%}, lowest "
            f"{valid.min():.1%}{html_kit.flag(f' ({len(low)} frames under 50 %: {low[:10]})') if low else ''}</p>"
            + html_kit.svg_histogram(counts, edges, "depth (m)", "pixels"))


def _timestamps(t: np.ndarray) -> str:
    if len(t) < 2:
        return "<h3>Timestamps</h3><p>one frame</p>"
    dt = np.diff(t)
    med = float(np.median(dt))
    gaps = np.flatnonzero(dt > GAP * med)
    rows = [{"after frame": int(i), "step (s)": f"{dt[i]:.4f}", "x median": f"{dt[i] / med:.1f}"} for i in gaps[:20]]
    head = (f"<h3>Timestamps</h3><p>median step {med:.4f} s ({1 / med:.2f} fps), {len(gaps)} gaps over {GAP}x the "
            f"median{'' if not len(gaps) else html_kit.flag(' (flagged below)')}</p>")
    return head + html_kit.svg_series(dt, gaps, "step between frames (s)") + (html_kit.table(rows) if rows else "")


def _robust_outliers(x: np.ndarray) -> np.ndarray:
    good = np.isfinite(x)
    if good.sum() < 3:
        return np.zeros(0, int)
    med = np.median(x[good])
    mad = 1.4826 * np.median(np.abs(x[good] - med))
    return np.flatnonzero(good & (x > med + OUTLIER_MADS * max(mad, 1e-9)))


def _steps(pose: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (degrees) between poses a and b (camera-to-world)."""
    trans = np.linalg.norm(pose[b, :3, 3] - pose[a, :3, 3], axis=1)
    rel = np.einsum("nji,njk->nik", pose[a, :3, :3], pose[b, :3, :3])
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return trans, np.degrees(np.arccos(cos))


def _pose_jumps(t: np.ndarray, pose: np.ndarray) -> str:
    idx = np.arange(len(t) - 1)
    trans, rot = _steps(pose, idx, idx + 1)
    dt = np.maximum(np.diff(t), 1e-9)
    speed, rate = trans / dt, rot / dt
    fast, turn = _robust_outliers(speed), _robust_outliers(rate)
    rows = [{"after frame": int(i), "speed (m/s)": f"{speed[i]:.3f}", "rotation (deg/s)": f"{rate[i]:.2f}",
             "flag": ("speed " if i in fast else "") + ("rotation" if i in turn else "")}
            for i in sorted(set(fast) | set(turn))[:20]]
    head = (f"<h3>Pose jumps</h3><p>median speed {np.nanmedian(speed):.3f} m/s, rotation {np.nanmedian(rate):.2f} "
            f"deg/s; {len(fast)} speed and {len(turn)} rotation outliers (over {OUTLIER_MADS:g} robust deviations "
            f"above the median){html_kit.flag(' flagged below') if rows else ''}</p>")
    return (head + html_kit.svg_series(speed, fast, "speed (m/s)") + html_kit.svg_series(rate, turn, "rotation (deg/s)")
            + (html_kit.table(rows) if rows else ""))


def _motion(trips, pose: np.ndarray | None) -> str:
    if not len(trips):
        return "<h3>Triplet motion</h3><p>no triplets</p>"
    if pose is not None:
        c = trips["center"].to_numpy()
        tp, rp = _steps(pose, trips["prev"].to_numpy(), c)
        tn, rn = _steps(pose, c, trips["next"].to_numpy())
        trans, rot = np.minimum(tp, tn), np.minimum(rp, rn)
        return ("<h3>Triplet motion</h3><p>the smaller of each triplet's two camera motions (centre to a neighbour)"
                f": median {np.median(trans):.3f} m and {np.median(rot):.2f} deg</p>"
                + html_kit.svg_histogram(*np.histogram(trans, 30), "translation (m)", "triplets")
                + html_kit.svg_histogram(*np.histogram(rot, 30), "rotation (deg)", "triplets"))
    if "flow_prev" in trips:
        flow = np.fmin(trips["flow_prev"].to_numpy(), trips["flow_next"].to_numpy())
        flow = flow[np.isfinite(flow)]
        return ("<h3>Triplet motion</h3><p>the smaller flow to a neighbour (stored pixels), median "
                f"{np.median(flow):.2f}</p>" + html_kit.svg_histogram(*np.histogram(flow, 30), "flow (px)", "triplets"))
    return "<h3>Triplet motion</h3><p>no poses and no flow recorded</p>"


def warp_frame(source: np.ndarray, depth: np.ndarray, K: np.ndarray,
               T_source_centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`source` (H, W) or (H, W, C) resampled onto the centre view by model/geometry.py's inverse warp, the one
    the trainer's loss uses, with the centre's depth and the relative pose (centre camera -> source camera);
    and the mask of centre pixels that have depth and land inside `source`."""
    import torch  # here: a page of a store without depth and poses loads no torch

    from ...model import geometry

    H, W = depth.shape
    d = torch.from_numpy(np.ascontiguousarray(depth, np.float32))[None, None]
    K_t = torch.from_numpy(np.asarray(K, np.float32))[None]
    inv_K = torch.linalg.inv(K_t)
    T = torch.from_numpy(np.asarray(T_source_centre, np.float32))[None]
    image = torch.from_numpy(np.ascontiguousarray(source, np.float32))
    image = image[None, None] if image.ndim == 2 else image.permute(2, 0, 1)[None]
    with torch.no_grad():
        warped = geometry.warp(image, d, T, K_t, inv_K)[0]
        points = T[:, :3, :3] @ geometry.backproject(d, inv_K) + T[:, :3, 3:]
        x, y = geometry.project(points, K_t)[0].reshape(2, H, W)
    z = points[0, 2].reshape(H, W)
    valid = (d[0, 0] > 0) & (z > 1e-3) & (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    return (warped[0] if source.ndim == 2 else warped.permute(1, 2, 0)).numpy(), valid.numpy()


def warp_error(centre: np.ndarray, other: np.ndarray, depth: np.ndarray, K: np.ndarray,
               T_other_centre: np.ndarray) -> float:
    """Mean absolute grey-level difference (0-255) between `centre` and `other` sampled where the centre's pixels
    land in it, with the centre's depth and the relative pose (centre camera -> other camera); NaN when no pixel
    lands inside."""
    grey = lambda img: cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    if np.array_equal(T_other_centre, np.eye(4)):  # no motion: every pixel with depth lands on itself
        ok = depth > 0
        return float(np.abs(grey(other) - grey(centre))[ok].mean()) if ok.any() else float("nan")
    warped, ok = warp_frame(grey(other), depth, K, T_other_centre)
    return float(np.abs(warped - grey(centre))[ok].mean()) if ok.any() else float("nan")


def _self_check(g, trips, pose: np.ndarray, K: np.ndarray) -> str:
    picks = trips.iloc[np.unique(np.linspace(0, len(trips) - 1, min(CHECKS, len(trips))).round().astype(int))]
    rows, bad = [], 0
    for r in picks.itertuples():
        frames = checked.read(g, "rgb", np.array([r.prev, r.center, r.next]))
        depth = read_depth(g, int(r.center))
        for other, frame in ((int(r.prev), frames[0]), (int(r.next), frames[2])):
            T = np.linalg.inv(pose[other]) @ pose[int(r.center)]
            moved, still = warp_error(frames[1], frame, depth, K, T), warp_error(frames[1], frame, depth, K, np.eye(4))
            worse = not moved < still
            bad += worse
            rows.append({"triplet centre": int(r.center), "neighbour": other, "warp error (grey levels)": f"{moved:.2f}",
                         "without the motion": f"{still:.2f}", "ratio": f"{moved / still:.2f}" if still else "-",
                         "flag": "depth, pose or K disagree with the frames" if worse else ""})
    head = ("<h3>Geometric self-check</h3><p>each triplet's centre warped into its neighbours with the stored depth, "
            "pose and K: the error should be well below the error of assuming no motion"
            + (html_kit.flag(f"; {bad} of {len(rows)} are not") if bad else "; all are") + "</p>")
    return head + html_kit.table(rows)
