"""The QA pages' HTML kit: the page around a body, escaped text, fact and row tables, inline PNGs and SVG charts,
so that a page needs no network and opens from disk."""
from __future__ import annotations

import base64
import html

import cv2
import numpy as np

from ...core import pictures

THUMB_WIDTH = 320


STYLE = ("body{font-family:sans-serif;margin:24px;color:#222}table{border-collapse:collapse;margin:6px 0}"
         "td,th{border:1px solid #ccc;padding:3px 8px;text-align:left;font-size:13px}th{background:#eee}"
         ".strip{display:flex;flex-wrap:wrap;gap:6px}.flag{color:#b00;font-weight:bold}section{margin-top:28px}"
         "svg{background:#fafafa;border:1px solid #ddd;margin:4px 8px 4px 0}figure{margin:8px 0}")


MARK = "written by simvodis-data inspect --html"  # what tells a page of ours from any other file (qa_page)


def document(title: str, body: str, seconds: float) -> str:
    """The whole page: its style, title and how long it took to write, around `body`; MARK in its head."""
    return (f"<!DOCTYPE html><html><head><meta charset=utf-8><meta name=generator content='{MARK}'>"
            f"<title>{escape(title)}</title><style>{STYLE}</style>"
            f"</head><body><h1>{escape(title)}</h1><p>{MARK} in {seconds:.2f} s</p>"
            f"{body}</body></html>\n")


def escape(value: object) -> str:
    """Any value as HTML text."""
    return html.escape(str(value))


def flag(text: str) -> str:
    """Text shown in red: what a reader should look at."""
    return f"<span class=flag>{escape(text)}</span>"


def facts(pairs: list[tuple[str, object]]) -> str:
    """A two-column table of (name, value) pairs."""
    return "<table>" + "".join(f"<tr><th>{escape(k)}</th><td>{escape(v)}</td></tr>" for k, v in pairs) + "</table>"


def table(rows: list[dict]) -> str:
    """A table with a column for each key of the first row; nothing for no rows."""
    if not rows:
        return ""
    cols = list(rows[0])
    return ("<table><tr>" + "".join(f"<th>{escape(c)}</th>" for c in cols) + "</tr>"
            + "".join("<tr>" + "".join(f"<td>{escape(r[c])}</td>" for c in cols) + "</tr>" for r in rows) + "</table>")


def fit(bgr: np.ndarray, width: int = THUMB_WIDTH) -> np.ndarray:
    """The picture resized to `width` pixels, its aspect kept."""
    h = max(1, round(bgr.shape[0] * width / bgr.shape[1]))
    return cv2.resize(np.ascontiguousarray(bgr), (width, h), interpolation=cv2.INTER_AREA)


def image(bgr: np.ndarray, alt: str) -> str:
    """An <img> holding the BGR picture as an inline PNG."""
    ok, data = cv2.imencode(".png", bgr)
    return f'<img alt="{escape(alt)}" src="data:image/png;base64,{base64.b64encode(data.tobytes()).decode()}">'


def svg_histogram(counts: np.ndarray, edges: np.ndarray, xlabel: str, ylabel: str, W: int = 420, H: int = 160) -> str:
    """An inline SVG bar chart of a histogram (numpy's counts and bin edges)."""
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
            f'<text x="{W / 2}" y="{H - 4}" font-size="11" text-anchor="middle">{escape(xlabel)}</text>'
            f'<text x="4" y="12" font-size="10">{escape(ylabel)} (max {tall})</text></svg>')


def svg_series(y: np.ndarray, flagged: np.ndarray, ylabel: str, W: int = 640, H: int = 150) -> str:
    """An inline SVG line of a series over frames, the `flagged` indices marked red."""
    left, bottom = 46, 24
    y = np.nan_to_num(np.asarray(y, float))
    hi = max(float(y.max()) if len(y) else 1.0, 1e-12)
    xs = left + np.arange(len(y)) / max(len(y) - 1, 1) * (W - left - 8)
    ys = H - bottom - y / hi * (H - bottom - 10)
    line = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(xs, ys))
    dots = "".join(f'<circle cx="{xs[i]:.1f}" cy="{ys[i]:.1f}" r="3" fill="#c00"/>' for i in flagged[:200])
    return (f'<svg width="{W}" height="{H}" viewBox="0 0 {W} {H}"><polyline points="{line}" fill="none" '
            f'stroke="#4a78b5"/>{dots}<line x1="{left}" y1="{H - bottom}" x2="{W - 8}" y2="{H - bottom}" stroke="#000"/>'
            f'<text x="4" y="12" font-size="10">{escape(ylabel)} (max {hi:.3g}; red: flagged)</text>'
            f'<text x="{W / 2}" y="{H - 6}" font-size="11" text-anchor="middle">frame</text></svg>')
