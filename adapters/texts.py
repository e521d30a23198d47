"""A dataset's text files (listings, timestamps, poses, calibration): read within a size limit and recorded for
the fingerprint (`recording_texts`), split into rows of numbers, and their rows checked (times in order, repeats,
rotations), every error naming the file and line; `nearest` pairs the times of two listings."""
from __future__ import annotations

import contextlib
import hashlib
import math
import os
import threading
from array import array
from pathlib import Path
from typing import Iterator

import numpy as np

from ..core.errors import InputError
from .files import read_bytes

MAX_TEXT_BYTES = 32 << 20  # a listing, pose or calibration text file (the longest real one is ~2 MB)
_READ_TEXTS: list[dict[str, str]] = []  # the open `recording_texts` blocks (any thread's reads count)
_READ_LOCK = threading.Lock()
_SHIPPED = Path(__file__).resolve().parents[1] / "manifests"  # lists the project ships: versioned with the adapters


@contextlib.contextmanager
def recording_texts() -> Iterator[dict[str, str]]:
    """Within the block, every text file read through `read_text` (listings, poses, timestamps, calibration),
    as absolute path -> sha256 of its bytes: what a sequence is made of besides its images."""
    record: dict[str, str] = {}
    with _READ_LOCK:
        _READ_TEXTS.append(record)
    try:
        yield record
    finally:
        with _READ_LOCK:
            _READ_TEXTS.remove(record)


def read_text(path: str | os.PathLike) -> str:
    """A UTF-8 text file of at most MAX_TEXT_BYTES (a BOM is dropped)."""
    data = read_bytes(str(path), MAX_TEXT_BYTES)
    if _READ_TEXTS:
        where = Path(path).resolve()
        if not where.is_relative_to(_SHIPPED):
            with _READ_LOCK:
                for record in _READ_TEXTS:
                    record[str(where)] = hashlib.sha256(data).hexdigest()
    try:
        return data.decode("utf-8-sig", errors="strict")
    except UnicodeDecodeError:
        raise InputError(path, "not a text file") from None


def text_lines(path: str | os.PathLike) -> Iterator[tuple[int, str]]:
    """(line number, line) of a text file, counting lines as editors do (at \\n; a trailing \\r dropped)."""
    for n, line in enumerate(read_text(path).split("\n"), start=1):
        yield n, line.removesuffix("\r")


def number_rows(path: str | os.PathLike, width: int | tuple[int, ...],
                commas: bool = False) -> Iterator[tuple[int, list[str]]]:
    """Rows of whitespace-separated fields, skipping blank and `#` lines; each row must have `width` fields.

    Yields (line number, fields). Handles CRLF and tabs, as real dataset files have them; with `commas`, a comma
    separates fields too (the TUM tools read their files so)."""
    widths = (width,) if isinstance(width, int) else width
    for n, line in text_lines(path):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = (line.replace(",", " ") if commas else line).split()
        if len(fields) not in widths:
            want = " or ".join(str(w) for w in widths)
            raise InputError(path, f"expected {want} fields, found {len(fields)}", line=n)
        yield n, fields


def read_number_rows(path: str | os.PathLike, width: int | tuple[int, ...]) -> list[tuple[int, list[str]]]:
    """All of `number_rows` as a list (for short files: calibration, one pose)."""
    return list(number_rows(path, width))


def read_table(path: str | os.PathLike, width: int, commas: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A file of rows of `width` finite numbers: (line numbers (N,), values (N, width) float64).

    Kept in flat arrays while parsing: a long file is its numbers (8 bytes each), not a list per row."""
    lines, values = array("q"), array("d")
    for n, fields in number_rows(path, width, commas):
        lines.append(n)
        values.extend(parse_float(path, n, v) for v in fields)
    return np.frombuffer(lines, np.int64), np.frombuffer(values, np.float64).reshape(-1, width)


def read_split_list(path: str | os.PathLike) -> list[tuple[str, int, str]]:
    """A standard split list (`folder frame side`, e.g. `2011_09_26/..._sync 0000000069 l`) as
    (folder, frame index, side) rows."""
    rows = []
    for n, (folder, frame, side) in number_rows(path, 3):
        if not (frame.isascii() and frame.isdigit()):
            raise InputError(path, f"frame {frame!r} is not a frame number", line=n)
        if side not in ("l", "r"):
            raise InputError(path, f"side {side!r} is neither l nor r", line=n)
        rows.append((folder, int(frame), side))
    return rows


def parse_float(path: str | os.PathLike, line: int, text: str) -> float:
    """float(text), or an InputError naming the file and line."""
    try:
        value = float(text)
    except ValueError:
        raise InputError(path, f"not a number: {text!r}", line=line) from None
    if not math.isfinite(value):
        raise InputError(path, f"not a finite number: {text!r}", line=line)
    return value


def check_increasing(path: str | os.PathLike, lines, stamps) -> None:
    """Timestamps must be strictly increasing; the error names the first offending line."""
    stamps = np.asarray(stamps, np.float64)
    bad = np.flatnonzero(np.diff(stamps) <= 0)
    if len(bad):
        i = int(bad[0]) + 1
        what = "repeats the previous timestamp" if stamps[i] == stamps[i - 1] else "timestamps out of order"
        raise InputError(path, f"{what} ({stamps[i]:.6f} after {stamps[i - 1]:.6f})", line=int(lines[i]))


def nearest(stamps: np.ndarray, queries: np.ndarray, max_dt: float) -> np.ndarray:
    """Index into sorted `stamps` of the one nearest each query time, -1 where none lies within max_dt."""
    stamps, queries = np.asarray(stamps, np.float64), np.asarray(queries, np.float64)
    if len(stamps) == 0:
        return np.full(len(queries), -1)
    j = np.clip(np.searchsorted(stamps, queries), 1, max(len(stamps) - 1, 1))
    cand = np.stack([j - 1, np.minimum(j, len(stamps) - 1)])
    best = cand[np.argmin(np.abs(stamps[cand] - queries), axis=0), np.arange(len(queries))]
    return np.where(np.abs(stamps[best] - queries) <= max_dt, best, -1)
