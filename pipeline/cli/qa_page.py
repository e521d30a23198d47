"""`simvodis-data inspect PATH --html`: one self-contained HTML page that says whether a store or a mix is fit to
train on. Pictures are inline PNGs, charts inline SVG: the page needs no network and opens from disk; it may be
read from and written to an fsspec URL.

A store's page: the dataset card (adapter, version, licence, citation, sources and their listing fingerprints,
split counts, the test-scene facts the leakage guard uses), then per sequence its camera and steps, thumbnails
with depth and a colour bar in metres, the depth's valid fraction and histogram, timestamp gaps, pose jumps
(speed and rotation outliers flagged), the triplets' motion, a geometric self-check (each triplet's centre
warped into its neighbours with the stored depth, pose and K) and the frames skipped. A mix's page: the share
of each source as planned and as realised, the guard's result, the shard sizes and sample triplets as the
stream yields them, augmented (and flipped, with K).

Only a few frames are read per sequence (thumbnails, depth samples, self-check triplets); timestamps and poses
are read whole. benchmarks/RESULTS.md has its cost against the ingest's.
"""
from __future__ import annotations

import base64
import html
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

PAGE = "qa.html"
MARK = "written by simvodis-data inspect --html"  # what tells a page of ours from any other file
PAGE_HEAD = 1 << 16  # the mark sits within this many bytes of a page's start (after the title and style)
OWNERS = ("ingest.json", "mix.json", "run.json")  # a folder holding one is a store's, a mix's or a run's
OWNED = {"ingest.json", "mix.json", "run.json", "frames.parquet", "triplets.parquet", "manifest.parquet",
         "metrics.jsonl", "val.jsonl", "preview.png", "motion.png", "store.zarr", "triplets.zarr", "partial",
         "checkpoints"}
THUMBNAILS = 6  # frames shown per sequence
DEPTH_SAMPLES = 24  # frames whose depth is read for the valid fraction and histogram
CHECKS = 3  # triplets of the geometric self-check per sequence
SAMPLES = 4  # triplets of a mix shown as the stream yields them
GAP = 1.5  # a step longer than this many times the median step is a gap
OUTLIER_MADS = 6.0  # a speed or rotation rate this many robust deviations above the median is flagged
THUMB_WIDTH = 320


def write_page(path: str | Path, page: str | None = None, storage_options: dict | None = None,
               progress: bool = True) -> str:
    """Write the QA page of a store (DATA/<dataset>) or a mix folder; returns where it went (default
    PATH/qa.html). Both may be fsspec URLs."""
    so = storage_options or {}
    url = str(path)
    fs, root = location.fs_of(url, so)
    start = time.perf_counter()
    target = page or location.join(url, PAGE)
    tfs, tpath = _writable(target, so, lambda tfs, tpath: check_page(tfs, tpath, target))
    if fs.exists(location.join(root, "mix.json")):
        title, body = _mix_page(url, fs, root, so, progress)
    elif fs.exists(location.join(root, "ingest.json")):
        title, body = _store_page(url, fs, root, so, progress)
    else:
        raise MissingInput(url, "neither a store (ingest.json) nor a mix (mix.json)")
    text = _document(title, body, time.perf_counter() - start)
    _writable(target, so, lambda tfs, tpath: location.write_whole(tfs, tpath, text.encode()))
    return target


def _writable(target: str, so: dict, act):
    """act(fs, path) at the page's place, its failure one line: (fs, path)."""
    try:
        tfs, tpath = location.fs_of(target, so)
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


def _store_page(url: str, fs, root: str, so: dict, progress: bool) -> tuple[str, str]:
    info = json.loads(fs.cat_file(location.join(root, "ingest.json")))
    group = zarr.open_group(location.join(url, "store.zarr"), mode="r", **location.zarr_options(url, so))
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
    return (f"<h2>Dataset card</h2>{_facts(facts)}<h3>Splits</h3>{_table(split_rows)}"
            f"<h3>Sources</h3>{_table(seq_rows)}")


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
    parts = [f"<section><h2>{_e(name)}</h2>{_facts(facts)}", _thumbnails(g, n, has_depth)]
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
                 + (_table([{"why": s} for s in skipped[:50]]) if skipped else "<p>none</p>") + "</section>")
    return "\n".join(parts)


def _thumbnails(g, n: int, has_depth: bool) -> str:
    picks = np.unique(np.linspace(0, n - 1, min(THUMBNAILS, n)).round().astype(int))
    rgb = checked.read(g, "rgb", picks)
    depth = read_depth(g, picks) if has_depth else None
    cells = []
    for k, frame in enumerate(rgb):
        cell = pictures.titled(_fit(frame[..., ::-1]), f"frame {picks[k]}")
        if depth is not None:
            coloured, top = pictures.inverse_depth_colours(depth[k])
            bar = pictures.colour_bar(cell.shape[0] - pictures.TEXT_HEIGHT, 1e-6, top, "depth m", inverse=True)
            below = pictures.titled(pictures.with_bar(_fit(coloured), bar), "depth (black: unknown)")
            cell = np.concatenate([pictures.pad_to(cell, below.shape[1]), below], 0)
        cells.append(cell)
    imgs = "".join(_img(c, f"frame {p}") for c, p in zip(cells, picks))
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
            f"{valid.min():.1%}{_flag(f' ({len(low)} frames under 50 %: {low[:10]})') if low else ''}</p>"
            + _svg_hist(counts, edges, "depth (m)", "pixels"))


def _timestamps(t: np.ndarray) -> str:
    if len(t) < 2:
        return "<h3>Timestamps</h3><p>one frame</p>"
    dt = np.diff(t)
    med = float(np.median(dt))
    gaps = np.flatnonzero(dt > GAP * med)
    rows = [{"after frame": int(i), "step (s)": f"{dt[i]:.4f}", "x median": f"{dt[i] / med:.1f}"} for i in gaps[:20]]
    head = (f"<h3>Timestamps</h3><p>median step {med:.4f} s ({1 / med:.2f} fps), {len(gaps)} gaps over {GAP}x the "
            f"median{'' if not len(gaps) else _flag(' (flagged below)')}</p>")
    return head + _svg_series(dt, gaps, "step between frames (s)") + (_table(rows) if rows else "")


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
            f"above the median){_flag(' flagged below') if rows else ''}</p>")
    return (head + _svg_series(speed, fast, "speed (m/s)") + _svg_series(rate, turn, "rotation (deg/s)")
            + (_table(rows) if rows else ""))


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
                + _svg_hist(*np.histogram(trans, 30), "translation (m)", "triplets")
                + _svg_hist(*np.histogram(rot, 30), "rotation (deg)", "triplets"))
    if "flow_prev" in trips:
        flow = np.fmin(trips["flow_prev"].to_numpy(), trips["flow_next"].to_numpy())
        flow = flow[np.isfinite(flow)]
        return ("<h3>Triplet motion</h3><p>the smaller flow to a neighbour (stored pixels), median "
                f"{np.median(flow):.2f}</p>" + _svg_hist(*np.histogram(flow, 30), "flow (px)", "triplets"))
    return "<h3>Triplet motion</h3><p>no poses and no flow recorded</p>"


def warp_error(centre: np.ndarray, other: np.ndarray, depth: np.ndarray, K: np.ndarray,
               T_other_centre: np.ndarray) -> float:
    """Mean absolute grey-level difference (0-255) between `centre` and `other` sampled where the centre's pixels
    land in it, with the centre's depth and the relative pose (centre camera -> other camera); NaN when no pixel
    lands inside."""
    grey = lambda img: cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    if np.array_equal(T_other_centre, np.eye(4)):  # no motion: every pixel with depth lands on itself
        ok = depth > 0
        return float(np.abs(grey(other) - grey(centre))[ok].mean()) if ok.any() else float("nan")
    H, W = depth.shape
    # pixel (u, v) at depth d lands at K R K^-1 (u d, v d, d) + K t: one 3x3 map of the image planes, in float32
    # (a page's self-check is 4 warps of a whole frame: the 3xN float64 products were half the page's time)
    A = (K @ T_other_centre[:3, :3] @ np.linalg.inv(K)).astype(np.float32)
    b = (K @ T_other_centre[:3, 3]).astype(np.float32)
    d = depth.astype(np.float32, copy=False)
    u, v = np.arange(W, dtype=np.float32)[None, :] * d, np.arange(H, dtype=np.float32)[:, None] * d
    z = A[2, 0] * u + A[2, 1] * v + A[2, 2] * d + b[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        mx = (A[0, 0] * u + A[0, 1] * v + A[0, 2] * d + b[0]) / z
        my = (A[1, 0] * u + A[1, 1] * v + A[1, 2] * d + b[1]) / z
    ok = (depth > 0) & (z > 1e-6) & (mx >= 0) & (mx <= W - 1) & (my >= 0) & (my <= H - 1)
    if not ok.any():
        return float("nan")
    warped = cv2.remap(grey(other), np.nan_to_num(mx), np.nan_to_num(my), cv2.INTER_LINEAR)
    return float(np.abs(warped - grey(centre))[ok].mean())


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
            + (_flag(f"; {bad} of {len(rows)} are not") if bad else "; all are") + "</p>")
    return head + _table(rows)


# --- a mix ------------------------------------------------------------------------------------------------


def _mix_page(url: str, fs, root: str, so: dict, progress: bool) -> tuple[str, str]:
    from ..storage.mix_folder import read_mix_json

    info = read_mix_json(url, so)
    manifest = pq.read_table(fs.open(location.join(root, "manifest.parquet"), "rb"),
                             columns=["dataset", "sequence", "environment"]).to_pandas()
    M = max(int(info["triplets"]), 1)
    W, H = info["size"]
    facts = [("recipe", f"{info['recipe'].get('kind')} {info['recipe'].get('name')}: "
                        f"{info['recipe'].get('description') or ''}"), ("split", info["split"]), ("seed", info["seed"]),
             ("triplets", info["triplets"]), ("size", f"{W}x{H}"), ("codec", info.get("codec")),
             ("shards", f"{info['shards']} of {info['shard_triplets']} triplets")]
    steps = tqdm(total=3, desc="qa page", unit="part", disable=not progress, dynamic_ncols=True)
    parts = [f"<h2>Mix</h2>{_facts(facts)}", _shares(info, manifest, M)]
    steps.update()
    parts.append(_guard(info))
    parts.append(_shard_sizes(fs, root))
    steps.update()
    parts.append(_stream_samples(url, info, so))
    steps.update()
    steps.close()
    return f"{info['recipe'].get('name')}: mix QA", "\n".join(parts)


def _shares(info: dict, manifest, M: int) -> str:
    realised = manifest["dataset"].value_counts()
    rows = []
    for s in info["recipe"].get("sources", []):
        weight, value = s.get("weight"), s.get("value")
        planned = (f"{value:.1%} of the mix" if weight == "proportion" else f"{int(value)} triplets" if weight == "choose"
                   else f"every triplet x{value:g}")
        n = int(realised.get(s["dataset"], 0))
        rows.append({"dataset": s["dataset"], "sequences": ", ".join(s.get("sequences") or []) or "all",
                     "weight": f"{weight} = {value:g}", "planned": planned, "realised (dataset)": f"{n} ({n / M:.1%})"})
    env = ", ".join(f"{k} {v} ({v / M:.1%})" for k, v in manifest["environment"].value_counts().items())
    return f"<h3>Share of each source</h3>{_table(rows)}<p>environments: {_e(env)}</p>"


def _guard(info: dict) -> str:
    dropped = info.get("dropped_test_scenes") or []
    rule = "left out" if info["recipe"].get("drop_test_scenes") else "refused (drop_test_scenes = false)"
    text = (f"passed: no triplet of a test scene is in the mix; test scenes are {rule}; "
            f"{len(dropped)} were left out")
    return f"<h3>Leakage guard</h3><p>{_e(text)}</p>" + (_table([{"left out": d} for d in dropped[:50]]) if dropped else "")


def _shard_sizes(fs, root: str) -> str:
    found = fs.find(location.join(root, "triplets.zarr", "rgb"), detail=True)
    sizes = np.array([d["size"] for p, d in found.items() if not p.endswith("zarr.json")], float) / 2 ** 20
    if not len(sizes):
        return "<h3>Shard sizes</h3><p>no shard files</p>"
    return (f"<h3>Shard sizes</h3><p>{len(sizes)} shard files: min {sizes.min():.2f}, median {np.median(sizes):.2f}, "
            f"max {sizes.max():.2f} MiB</p>" + _svg_hist(*np.histogram(sizes, 20), "shard file (MiB)", "files"))


def _stream_samples(url: str, info: dict, so: dict) -> str:
    from ..stream import augment as augmentation
    from ..stream.loader import TripletStream

    seed = int(info["seed"])
    stream = TripletStream(url, shuffle=True, seed=seed, augment=True, storage_options=so)
    stored = TripletStream(url, shuffle=True, seed=seed, augment=False, storage_options=so)
    cells = []
    for (sample, plain), _ in zip(zip(stream, stored), range(SAMPLES)):
        row = int(sample["index"])
        flip = augmentation.draw(seed, 0, row).flip
        K = sample["K"].numpy()
        strip = lambda s: np.concatenate([s["frames"][i].permute(1, 2, 0).numpy()[..., ::-1] for i in range(3)], 1)
        both = np.concatenate([pictures.titled(np.ascontiguousarray(strip(plain)), "as stored (t-k, t, t+k)"),
                               pictures.titled(np.ascontiguousarray(strip(sample)),
                                               f"as streamed: augmented{', flipped' if flip else ''}")], 0)
        label = f"row {row}: K fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} cx {K[0, 2]:.1f} cy {K[1, 2]:.1f}"
        caption = f"{label}; top: as stored, bottom: as streamed: augmented{', flipped' if flip else ''}"
        cells.append(f"<figure>{_img(pictures.titled(both, label, (60, 60, 60)), label)}"
                     f"<figcaption>{_e(caption)}</figcaption></figure>")
    return ("<h3>Sample triplets as the stream yields them</h3><p>epoch 0 of TripletStream(shuffle=True, "
            f"augment=True, seed={seed}); a flip mirrors K (cx' = W - 1 - cx)</p>" + "".join(cells))


# --- HTML -------------------------------------------------------------------------------------------------


STYLE = ("body{font-family:sans-serif;margin:24px;color:#222}table{border-collapse:collapse;margin:6px 0}"
         "td,th{border:1px solid #ccc;padding:3px 8px;text-align:left;font-size:13px}th{background:#eee}"
         ".strip{display:flex;flex-wrap:wrap;gap:6px}.flag{color:#b00;font-weight:bold}section{margin-top:28px}"
         "svg{background:#fafafa;border:1px solid #ddd;margin:4px 8px 4px 0}figure{margin:8px 0}")


def _document(title: str, body: str, seconds: float) -> str:
    return (f"<!DOCTYPE html><html><head><meta charset=utf-8><meta name=generator content='{MARK}'>"
            f"<title>{_e(title)}</title><style>{STYLE}</style>"
            f"</head><body><h1>{_e(title)}</h1><p>{MARK} in {seconds:.2f} s</p>"
            f"{body}</body></html>\n")


def _e(value) -> str:
    return html.escape(str(value))


def _flag(text: str) -> str:
    return f"<span class=flag>{_e(text)}</span>"


def _facts(pairs: list[tuple[str, object]]) -> str:
    return "<table>" + "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in pairs) + "</table>"


def _table(rows: list[dict]) -> str:
    if not rows:
        return ""
    cols = list(rows[0])
    return ("<table><tr>" + "".join(f"<th>{_e(c)}</th>" for c in cols) + "</tr>"
            + "".join("<tr>" + "".join(f"<td>{_e(r[c])}</td>" for c in cols) + "</tr>" for r in rows) + "</table>")


def _fit(bgr: np.ndarray, width: int = THUMB_WIDTH) -> np.ndarray:
    h = max(1, round(bgr.shape[0] * width / bgr.shape[1]))
    return cv2.resize(np.ascontiguousarray(bgr), (width, h), interpolation=cv2.INTER_AREA)


def _img(bgr: np.ndarray, alt: str) -> str:
    ok, data = cv2.imencode(".png", bgr)
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{base64.b64encode(data.tobytes()).decode()}">'


def _svg_hist(counts: np.ndarray, edges: np.ndarray, xlabel: str, ylabel: str, W: int = 420, H: int = 160) -> str:
    left, bottom = 46, 30
    tall = max(int(np.max(counts)) if len(counts) else 1, 1)
    bw = (W - left - 8) / max(len(counts), 1)
    bars = "".join(f'<rect x="{left + i * bw:.1f}" y="{H - bottom - (H - bottom - 10) * c / tall:.1f}" '
                   f'width="{max(bw - 1, 1):.1f}" height="{(H - bottom - 10) * c / tall:.1f}" fill="#4a78b5"/>'
                   for i, c in enumerate(counts))
    lo, hi = float(edges[0]), float(edges[-1])
    ticks = "".join(f'<text x="{left + (v - lo) / max(hi - lo, 1e-12) * (W - left - 8):.1f}" y="{H - bottom + 14}" '
                    f'font-size="10" text-anchor="middle">{v:.3g}</text>'
                    for v in pictures.nice_ticks(lo, hi, 5))
    return (f'<svg width="{W}" height="{H}" viewBox="0 0 {W} {H}">{bars}'
            f'<line x1="{left}" y1="{H - bottom}" x2="{W - 8}" y2="{H - bottom}" stroke="#000"/>{ticks}'
            f'<text x="{W / 2}" y="{H - 4}" font-size="11" text-anchor="middle">{_e(xlabel)}</text>'
            f'<text x="4" y="12" font-size="10">{_e(ylabel)} (max {tall})</text></svg>')


def _svg_series(y: np.ndarray, flagged: np.ndarray, ylabel: str, W: int = 640, H: int = 150) -> str:
    left, bottom = 46, 24
    y = np.nan_to_num(np.asarray(y, float))
    hi = max(float(y.max()) if len(y) else 1.0, 1e-12)
    xs = left + np.arange(len(y)) / max(len(y) - 1, 1) * (W - left - 8)
    ys = H - bottom - y / hi * (H - bottom - 10)
    line = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(xs, ys))
    dots = "".join(f'<circle cx="{xs[i]:.1f}" cy="{ys[i]:.1f}" r="3" fill="#c00"/>' for i in flagged[:200])
    return (f'<svg width="{W}" height="{H}" viewBox="0 0 {W} {H}"><polyline points="{line}" fill="none" '
            f'stroke="#4a78b5"/>{dots}<line x1="{left}" y1="{H - bottom}" x2="{W - 8}" y2="{H - bottom}" stroke="#000"/>'
            f'<text x="4" y="12" font-size="10">{_e(ylabel)} (max {hi:.3g}; red: flagged)</text>'
            f'<text x="{W / 2}" y="{H - 6}" font-size="11" text-anchor="middle">frame</text></svg>')
