"""`inspect`: what an ingested dataset folder holds, as a table and a preview PNG."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq

from ..storage import checked, location
from ..ingest import motion
from ...core import pictures
from ..storage.store import open_store, read_depth, read_ingest_json


def folder_bytes(path: Path) -> int:
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)


def describe_dataset(path: str | Path) -> list[dict]:
    """One row per sequence: frames, triplets, size, K, stored bytes per frame."""
    path = Path(path).expanduser()
    root = open_store(path)
    trips = pq.read_table(path / "triplets.parquet", columns=["sequence"]).column("sequence").to_pylist()
    rows = []
    for name in sorted(root.group_keys()):
        g = root[name]
        n = g.attrs["frames"]
        K = np.array(g.attrs["K"])
        rows.append({"sequence": name, "frames": n, "triplets": trips.count(name),
                     "size": "x".join(map(str, g.attrs["size"])),
                     "K (fx fy cx cy)": f"{K[0, 0]:.2f} {K[1, 1]:.2f} {K[0, 2]:.2f} {K[1, 2]:.2f}",
                     "bytes/frame": folder_bytes(path / "store.zarr" / name) // max(n, 1),
                     "depth": "yes" if "depth" in g else "no", "pose": "yes" if "pose" in g else "no"})
    return rows


def format_table(rows: list[dict]) -> str:
    if not rows:
        return "(empty)"
    cols = list(rows[0])
    widths = [max(len(c), *(len(str(r[c])) for r in rows)) for c in cols]
    line = lambda vals: "  ".join(str(v).ljust(w) for v, w in zip(vals, widths))
    return "\n".join([line(cols), line("-" * w for w in widths)] + [line(r[c] for c in cols) for r in rows])


def preview(path: str | Path, count: int = 3, out: str | Path | None = None) -> Path:
    """A PNG of `count` triplets (columns prev | centre | next, each titled with its frame), with the centre's
    depth under each where stored, its colour bar in metres."""
    path = Path(path).expanduser()
    root = open_store(path)
    trips = pq.read_table(path / "triplets.parquet").to_pandas()
    if len(trips) == 0:
        trips = pq.read_table(path / "frames.parquet").to_pandas().assign(prev=lambda d: d.frame, center=lambda d: d.frame,
                                                                           next=lambda d: d.frame)
    picks = trips.iloc[np.linspace(0, len(trips) - 1, min(count, len(trips))).astype(int)]
    rows = [triplet_sheet(root[r.sequence], r.sequence, int(r.prev), int(r.center), int(r.next))
            for r in picks.itertuples()]
    width = max(r.shape[1] for r in rows)
    sheet = np.concatenate([np.pad(pictures.pad_to(r, width), ((0, 6), (0, 0), (0, 0)), constant_values=255)
                            for r in rows], axis=0)
    out = Path(out) if out else path / "preview.png"
    cv2.imwrite(str(out), sheet)
    return out


def triplet_sheet(g, sequence: str, prev: int, center: int, nxt: int) -> np.ndarray:
    """One triplet as a titled BGR picture: its three frames in a row, the centre's depth under them."""
    # titles and the bar sit beside the frames, not on them: the frames stay at their stored size
    cells = [pictures.titled(checked.read(g, "rgb", i)[..., ::-1], f"{name} frame {i}")
             for name, i in (("t-k", prev), ("t", center), ("t+k", nxt))]
    sheet = np.concatenate(cells, axis=1)
    if "depth" in g:
        d, top = pictures.inverse_depth_colours(read_depth(g, center))
        bar = pictures.colour_bar(d.shape[0], 1e-6, top, "depth m", inverse=True)
        d = pictures.titled(pictures.with_bar(d, bar), "depth of t (black: unknown)")
        row = np.concatenate([np.full((d.shape[0], cells[0].shape[1], 3), 255, np.uint8), d], 1)
        width = max(sheet.shape[1], row.shape[1])
        sheet = np.concatenate([pictures.pad_to(sheet, width), pictures.pad_to(row, width)], 0)
    return pictures.titled(sheet, f"{sequence}: triplet ({prev}, {center}, {nxt})", background=(60, 60, 60))


def motion_histogram(path: str | Path, out: str | Path | None = None) -> Path | None:
    """A PNG histogram of each triplet's smaller flow to a neighbour (log axis, stored pixels), with the
    --min-flow threshold as a red line; None when triplets.parquet has no flow columns (datasets with poses)."""
    path = Path(path).expanduser()
    if "flow_prev" not in pq.read_schema(path / "triplets.parquet").names:
        return None
    root = open_store(path)
    groups = [root[n] for n in sorted(root.group_keys()) if "flow_histogram" in root[n].attrs]
    if groups:  # every candidate triplet, the dropped ones too, as ingest counted them
        counts = np.sum([g.attrs["flow_histogram"]["counts"] for g in groups], axis=0)
        edges = np.array(groups[0].attrs["flow_histogram"]["edges"])
        threshold = float(groups[0].attrs["min_flow"])
    else:  # kept triplets only
        t = pq.read_table(path / "triplets.parquet", columns=["flow_prev", "flow_next"])
        smaller = np.fmin(t.column("flow_prev").to_numpy(), t.column("flow_next").to_numpy())
        edges, threshold = motion.FLOW_EDGES, float("nan")
        counts = np.histogram(np.clip(smaller[np.isfinite(smaller)], 0, edges[-1]), edges)[0]
    W, H, left, bottom, top = 720, 300, 40, 40, 30
    img = np.full((H, W, 3), 255, np.uint8)
    bin_w = (W - left - 10) / len(counts)
    tall = max(int(counts.max()), 1)

    def x_of(value: float) -> int:  # bins are equal widths on screen: the first is [0, e1), the rest log-spaced
        if value < edges[1]:
            return int(left + bin_w * value / edges[1])
        i = 1 + np.log(value / edges[1]) / np.log(edges[2] / edges[1])
        return int(left + bin_w * min(i, len(counts)))

    for i, c in enumerate(counts):
        x0, y0 = int(left + i * bin_w), int(H - bottom - (H - bottom - top) * c / tall)
        colour = (170, 170, 170) if edges[i + 1] <= threshold else (200, 120, 40)  # BGR: grey dropped, blue kept
        cv2.rectangle(img, (x0 + 1, y0), (int(x0 + bin_w) - 1, H - bottom), colour, -1)
    cv2.line(img, (left, H - bottom), (W - 10, H - bottom), (0, 0, 0), 1)
    for tick in (0.1, 1, 10, 100):
        cv2.line(img, (x_of(tick), H - bottom), (x_of(tick), H - bottom + 5), (0, 0, 0), 1)
        cv2.putText(img, f"{tick:g}", (x_of(tick) - 8, H - bottom + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    if np.isfinite(threshold):
        cv2.line(img, (x_of(threshold), top - 10), (x_of(threshold), H - bottom), (0, 0, 255), 2)
    title = (f"smaller flow to a neighbour (stored px), {int(counts.sum())} triplets; max bar {tall}; "
             + (f"--min-flow {threshold:g} (red)" if np.isfinite(threshold) else "kept triplets only"))
    cv2.putText(img, title, (left, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1)
    out = Path(out) if out else path / "motion.png"
    cv2.imwrite(str(out), img)
    return out


def plural(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def counts_line(c: dict) -> str:
    """ingest.json's counts in the one wording `ingest` and `inspect` both print."""
    return (f"{plural(c['sequences'], 'sequence')}, {plural(c['frames'], 'frame')}, {plural(c['triplets'], 'triplet')}; "
            f"dropped {c['dropped_static']} static and {c.get('dropped_duplicate', 0)} repeated-frame triplets, "
            f"skipped {plural(c['skipped_frames'], 'unreadable frame')}")


def inspect_dataset(path: str | Path) -> str:
    """The text `simvodis-data inspect` prints for a dataset folder (and the preview it writes)."""
    info = read_ingest_json(path)
    c = info["counts"]
    lines = [f"{info['dataset']}: {counts_line(c)}", format_table(describe_dataset(path)), f"preview: {preview(path)}"]
    hist = motion_histogram(path)
    if hist is not None:
        lines.append(f"motion histogram: {hist} (the {c.get('dropped_duplicate', 0)} repeated-frame triplets are "
                     f"not in it)")
    return "\n".join(lines)


def inspect_mix(path: str | Path, storage_options: dict | None = None) -> str:
    """What `simvodis-data inspect` prints for a mix folder."""
    from ..storage.mix_folder import mix_url, read_mix_json

    info = read_mix_json(path, storage_options)
    fs, root = location.fs_of(mix_url(path), storage_options)
    M = info["triplets"]
    rgb_bytes = fs.du(location.join(root, "triplets.zarr", "rgb"))
    W, H = info["size"]
    lines = [f"{path}: {info['recipe']['name']} mix of {M} {info['split']} triplets, seed {info['seed']}, "
             f"{info['shards']} shards of {info['shard_triplets']}, {W}x{H}, {info['codec']}",
             f"bytes/triplet: {rgb_bytes / max(M, 1):,.0f} stored ({3 * W * H * 3:,} raw)"]
    for kind in ("datasets", "environments"):
        counts = info["counts"][kind]
        lines.append(f"{kind}: " + ", ".join(f"{k} {v} ({v / max(M, 1):.1%})" for k, v in counts.items()))
    dropped = info.get("dropped_test_scenes")
    if dropped:
        lines.append(f"test scenes left out: {len(dropped)} ({', '.join(dropped[:5])}{', ...' if len(dropped) > 5 else ''})")
    return "\n".join(lines)
