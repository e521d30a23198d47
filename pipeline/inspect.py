"""`inspect`: what an ingested dataset folder holds, as a table and a preview PNG."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq

from pipeline.store import open_store, read_depth, read_ingest_json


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


def depth_colour(depth: np.ndarray) -> np.ndarray:
    """Inverse depth, colour-mapped (RGB); unknown depth is black."""
    valid = depth > 0
    inv = np.zeros_like(depth)
    inv[valid] = 1.0 / depth[valid]
    top = np.percentile(inv[valid], 95) if valid.any() else 1.0
    img = cv2.applyColorMap(np.clip(inv / top * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    img[~valid] = 0
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def preview(path: str | Path, count: int = 3, out: str | Path | None = None) -> Path:
    """A PNG of `count` triplets (prev | centre | next), with the centre's depth under each where stored."""
    path = Path(path).expanduser()
    root = open_store(path)
    trips = pq.read_table(path / "triplets.parquet").to_pandas()
    if len(trips) == 0:
        trips = pq.read_table(path / "frames.parquet").to_pandas().assign(prev=lambda d: d.frame, center=lambda d: d.frame,
                                                                           next=lambda d: d.frame)
    picks = trips.iloc[np.linspace(0, len(trips) - 1, min(count, len(trips))).astype(int)]
    rows = []
    for r in picks.itertuples():
        g = root[r.sequence]
        strip = np.concatenate([g["rgb"][i] for i in (r.prev, r.center, r.next)], axis=1)
        if "depth" in g:
            d = depth_colour(read_depth(g, int(r.center)))
            pad = np.zeros_like(d)
            strip = np.concatenate([strip, np.concatenate([pad, d, pad], axis=1)], axis=0)
        rows.append(strip)
    width = max(r.shape[1] for r in rows)
    sheet = np.concatenate([np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0))) for r in rows], axis=0)
    out = Path(out) if out else path / "preview.png"
    cv2.imwrite(str(out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return out


def inspect_dataset(path: str | Path) -> str:
    """The text `simvodis-data inspect` prints for a dataset folder (and the preview it writes)."""
    info = read_ingest_json(path)
    c = info["counts"]
    head = (f"{info['dataset']}: {c['sequences']} sequences, {c['frames']} frames, {c['triplets']} triplets "
            f"(dropped: {c['dropped_static']} static, {c['skipped_frames']} unreadable frames skipped)")
    return "\n".join([head, format_table(describe_dataset(path)), f"preview: {preview(path)}"])
