"""The seeded order of a mix: a pure function of the seed and each triplet's identity (dataset, sequence, frames)
and copy number, so neither the partitioning nor the scheduler can change it."""
from __future__ import annotations

import hashlib

import dask
import numpy as np
import pandas as pd

GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64's finalizer on uint64 arrays (wrapping arithmetic): a fast, well-spread bijection."""
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def salt(seed: int, purpose: str) -> np.uint64:
    return np.uint64(int.from_bytes(hashlib.sha256(f"simvodis-mix/{seed}/{purpose}".encode()).digest()[:8], "little"))


def _name_hash(dataset: str, sequence: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{dataset}/{sequence}".encode()).digest()[:8], "little")


def identity(dataset: str, sequences: pd.Series, frames: np.ndarray) -> np.ndarray:
    """A 64-bit hash of each triplet's (dataset, sequence, prev, center, next); frames is (n, 3)."""
    names = np.array([_name_hash(dataset, s) for s in sequences.unique()], np.uint64)
    h = pd.Series(names, index=sequences.unique()).reindex(sequences.to_numpy()).to_numpy(np.uint64)
    for col in range(3):
        h = mix64(h + frames[:, col].astype(np.uint64) * GOLDEN)
    return h


def expand(df: pd.DataFrame, base: dict[int, int], threshold: dict[int, int], order_salt: np.uint64) -> pd.DataFrame:
    """Each triplet repeated by its weight (the seeded lowest-`sel` ones get the one extra copy), with its order key."""
    entry = df["entry"].to_numpy()
    copies = np.array([base[e] for e in entry], np.int64) if len(df) else np.zeros(0, np.int64)
    has = np.array([e in threshold for e in entry], bool)
    thr = np.array([threshold.get(e, 0) for e in entry], np.uint64)
    copies += has & (df["sel"].to_numpy(np.uint64) <= thr)
    rows = np.repeat(np.arange(len(df)), copies)
    out = df.iloc[rows].drop(columns=["sel"]).reset_index(drop=True)
    copy = np.arange(len(rows)) - np.repeat(np.cumsum(copies) - copies, copies)
    key = mix64(mix64(out["ident"].to_numpy(np.uint64) ^ order_salt) + copy.astype(np.uint64))
    return out.assign(copy=copy.astype(np.int64), key=key.view(np.int64))


def thresholds(checked, extra: dict[int, int]) -> dict[int, int]:
    """Per source, the largest `sel` among its `extra` lowest: those triplets get one copy more."""
    if not extra:
        return {}
    keys = list(extra)
    lows = dask.compute(*[checked["sel"][checked["entry"] == e].nsmallest(extra[e]) for e in keys])
    return {e: int(low.max()) for e, low in zip(keys, lows)}
