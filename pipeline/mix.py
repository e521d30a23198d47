"""Mix: ingested DATA/<dataset>/ stores -> one shuffled, sharded training set MIX/ (docs/FORMAT.md, "Mix folder").

Planning is a Dask dataframe job: every source's triplets.parquet is read, filtered to the split, checked
against frames.parquet, weighted by the recipe and put in an order that is a pure function of the seed (a
hash of each triplet's identity and copy number, so neither the partitioning nor the scheduler can change
it). The leakage guard refuses any mix that would hold a frame of a test scene. Then one task per output
shard reads its triplets' frames from the source stores and writes one shard file; a done marker with the
shard's checksum lets an interrupted mix keep what it finished. mix.json is written last.

Paths may be fsspec URLs (s3://...), opened with `storage_options`.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import dask
import dask.dataframe as dd
import fsspec
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec

from pipeline.errors import InputError
from manifests import split_file
from pipeline.cluster import dask_client, run_tasks
from pipeline.normalize import make_plan, transform_K
from pipeline.recipes import RECIPES, Recipe, load_recipe, target_counts, variant

FORMAT_VERSION = 1
SHARD_TRIPLETS = 32
# Lossless: Blosc zstd level 1 on bit planes stores real frames ~20 % smaller than plain zstd 1 at about the same
# write and read speed, and crc32c lets a reader tell a damaged chunk. See benchmarks/RESULTS.md (Mix, codec).
CODEC = [BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle", typesize=1), Crc32cCodec()]
CODEC_NAME = "blosc zstd level 1 bitshuffle + crc32c (lossless)"
SPLITS = ("train", "val")
MANIFEST_COLUMNS = ["index", "dataset", "sequence", "prev", "center", "next", "environment", "shard"]
OUR_NAMES = {"triplets.zarr", "manifest.parquet", "mix.json", "partial"}
# KITTI odometry 09 and 10 are these raw drives (odometry devkit readme): the same scenes under other names.
ODOMETRY_TEST_DRIVES = {"2011_09_30_drive_0033": "09", "2011_09_30_drive_0034": "10"}
GOLDEN = np.uint64(0x9E3779B97F4A7C15)


class LeakageError(ValueError):
    """The mix would hold frames of test scenes."""


# --- paths: local folders and fsspec URLs alike -------------------------------------------------------


def _join(url: str, *parts: str) -> str:
    return "/".join([str(url).rstrip("/"), *parts])


def _fs(url: str, so: dict):
    return fsspec.core.url_to_fs(str(url), **so)


def _zarr_kw(url: str, so: dict) -> dict:
    # zarr refuses storage_options for a plain local path
    return {"storage_options": so} if "://" in str(url) else {}


def _put(url: str, data: bytes, so: dict) -> None:
    """Write a small file whole: rename into place locally, one PUT on object stores (atomic either way)."""
    fs, path = _fs(url, so)
    if "://" not in str(url):
        tmp = f"{path}.tmp"
        with open(tmp, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    else:
        fs.pipe_file(path, data)


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# --- the seeded order: 64-bit mixing of each triplet's identity ---------------------------------------


def _mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64's finalizer on uint64 arrays (wrapping arithmetic): a fast, well-spread bijection."""
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def _salt(seed: int, purpose: str) -> np.uint64:
    return np.uint64(int.from_bytes(hashlib.sha256(f"simvodis-mix/{seed}/{purpose}".encode()).digest()[:8], "little"))


def _name_hash(dataset: str, sequence: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{dataset}/{sequence}".encode()).digest()[:8], "little")


# --- sources -------------------------------------------------------------------------------------------


@dataclass
class SourceInfo:
    """What planning needs of one DATA/<dataset>/ folder, read once at the client."""

    dataset: str
    url: str
    ingest: dict
    ingest_sha: str
    offsets: dict[str, int]  # sequence -> start in `splits`
    lengths: dict[str, int]  # sequence -> frames
    splits: np.ndarray  # int8 split code per frame, sequences concatenated
    test_sequences: set[str]
    raw_drives: dict[str, str] = field(default_factory=dict)  # sequence -> KITTI raw drive it was cut from

    @property
    def sequences(self) -> list[str]:
        return sorted(self.lengths)


SPLIT_CODES = {"train": 0, "val": 1, "test": 2}


def open_source(data: str, dataset: str, so: dict, needed_by: str) -> SourceInfo:
    """DATA/<dataset>/ of a complete ingest, with its per-frame splits; a clear error naming what to ingest."""
    url = _join(data, dataset)
    fs, path = _fs(url, so)
    hint = f"run `simvodis-data ingest {dataset} ... --out {data}`"
    if not fs.exists(_join(path, "ingest.json")):
        state = "holds an unfinished ingest (no ingest.json)" if fs.exists(path) else "does not exist"
        raise FileNotFoundError(f"{needed_by} needs {url}, which {state}: {hint}")
    raw = fs.cat_file(_join(path, "ingest.json"))
    try:
        ingest = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(_join(url, "ingest.json"), f"not valid JSON: {exc}") from None
    frames_url = _join(url, "frames.parquet")
    try:
        frames = pq.read_table(_join(path, "frames.parquet"), columns=["sequence", "frame", "split"], filesystem=fs).to_pandas()
    except (OSError, pa.ArrowInvalid, KeyError) as exc:
        raise InputError(frames_url, f"cannot read sequence/frame/split: {exc}") from None
    bad = ~frames["split"].isin(list(SPLIT_CODES))
    if bad.any():
        raise InputError(frames_url, f"unknown split {frames['split'][bad].iloc[0]!r} (row {int(np.argmax(bad))})")
    frames = frames.sort_values(["sequence", "frame"], kind="stable")
    lengths = frames.groupby("sequence", sort=True).size()
    offsets = np.concatenate([[0], np.cumsum(lengths.to_numpy())[:-1]]).astype(np.int64)
    expected = np.arange(len(frames)) - np.repeat(offsets, lengths.to_numpy())
    if not np.array_equal(frames["frame"].to_numpy(), expected):
        raise InputError(frames_url, "frame column is not 0..N-1 in every sequence")
    test = set(frames.loc[frames["split"] == "test", "sequence"].unique())
    return SourceInfo(dataset, url, ingest, "sha256:" + _sha(raw), dict(zip(lengths.index, offsets.tolist())),
                      {k: int(v) for k, v in lengths.items()}, frames["split"].map(SPLIT_CODES).to_numpy(np.int8), test,
                      _raw_drives(fs, path, ingest, list(lengths.index)))


def _raw_drives(fs, path: str, ingest: dict, sequences: list[str]) -> dict[str, str]:
    """KITTI odometry sequences are cut from raw drives (00, 04, 05, 07 from Eigen test drives): which one each."""
    if ingest.get("adapter") != "kitti-odometry":
        return {}
    out = {}
    for seq in sequences:
        attrs = json.loads(fs.cat_file(_join(path, "store.zarr", seq, "zarr.json"))).get("attributes", {})
        if attrs.get("kitti_raw_drive"):
            out[seq] = attrs["kitti_raw_drive"]
    return out


# --- the leakage guard ---------------------------------------------------------------------------------


def _eigen_test_drives() -> set[str]:
    names = set()
    for line in split_file("eigen", "test_files.txt").read_text().splitlines():
        if line.strip():
            names.add(line.split()[0].split("/")[-1].removesuffix("_sync"))
    return names


def test_scene_reason(info: SourceInfo, sequence: str, eigen: set[str]) -> str | None:
    """Why `sequence` is a test scene, or None. Scene level: one test frame taints the whole sequence."""
    if sequence in info.test_sequences:
        return "has test frames in frames.parquet"
    for drive in eigen:
        if drive in sequence:
            return f"Eigen test drive {drive}"
        if drive in info.raw_drives.get(sequence, ""):
            return f"cut from Eigen test drive {drive}"
    for drive, odo in ODOMETRY_TEST_DRIVES.items():
        if drive in sequence:
            return f"raw drive of KITTI odometry test sequence {odo}"
    if "odom" in info.dataset and any(len(t) <= 2 and int(t) in (9, 10) for t in re.findall(r"\d+", sequence)):
        return "KITTI odometry test sequence 09/10"
    return None


def _leak_message(label: str, leaks: dict[tuple[str, str], str], counts: dict[tuple[str, str], int]) -> str:
    lines = [f"{label} would put {len(leaks)} test scene(s) into the mix; refused. Offending scenes:"]
    lines += [f"  {ds}/{seq}: {why} ({counts.get((ds, seq), 0)} triplets)" for (ds, seq), why in sorted(leaks.items())]
    lines.append("Leave them out with `sequences = [...]` in the recipe, or set drop_test_scenes = true.")
    return "\n".join(lines)


# --- planning --------------------------------------------------------------------------------------------


@dataclass
class MixPlan:
    manifest: pd.DataFrame  # MANIFEST_COLUMNS, in stored order
    K: np.ndarray  # (M, 3, 3) float32, for `size`
    size: tuple[int, int]  # (W, H) of the mix
    groups: list[str]  # url of each source sequence group; manifest row -> groups[seq_id[row]]
    seq_id: np.ndarray  # (M,) int32
    sources: dict  # per dataset: ingest.json checksum and the used sequences' rgb checksums
    dropped: list[str]  # test scenes left out (drop_test_scenes)
    resized: bool


COLUMNS = ["sequence", "prev", "center", "next", "split", "environment"]
CHECKED_META = pd.DataFrame({"entry": pd.Series(dtype="int64"), "dataset": pd.Series(dtype="object"),
                             "sequence": pd.Series(dtype="object"), "prev": pd.Series(dtype="int64"),
                             "center": pd.Series(dtype="int64"), "next": pd.Series(dtype="int64"),
                             "environment": pd.Series(dtype="object"), "ident": pd.Series(dtype="uint64"),
                             "sel": pd.Series(dtype="uint64")})


def _as_recipe(recipe: str | Path | Recipe) -> Recipe:
    """A Recipe, a shipped variant's name, or a recipe file."""
    if isinstance(recipe, Recipe):
        return recipe
    if (RECIPES / f"{recipe}.toml").is_file() and not Path(recipe).exists():
        return variant(str(recipe))
    return load_recipe(recipe)


def _checked(df: pd.DataFrame, entry: int, info_url: str, dataset: str, offsets: dict, lengths: dict,
             splits: np.ndarray, split: str, sel_salt: np.uint64) -> pd.DataFrame:
    """Triplets of one partition, checked against frames.parquet, with their identity and selection hashes."""
    if df.empty:
        return CHECKED_META.copy()
    where = _join(info_url, "triplets.parquet")
    seq = df["sequence"].astype(str)
    unknown = ~seq.isin(list(lengths))
    if unknown.any():
        raise InputError(where, f"triplet of sequence {seq[unknown].iloc[0]!r}, which frames.parquet does not list")
    off = seq.map(offsets).to_numpy(np.int64)
    n = seq.map(lengths).to_numpy(np.int64)
    idx = df[["prev", "center", "next"]].to_numpy(np.int64)
    if ((idx < 0) | (idx >= n[:, None])).any():
        r = int(np.argmax(((idx < 0) | (idx >= n[:, None])).any(axis=1)))
        raise InputError(where, f"triplet {seq.iloc[r]} {idx[r].tolist()} points past the sequence's {n[r]} frames")
    if not ((idx[:, 0] < idx[:, 1]) & (idx[:, 1] < idx[:, 2])).all():
        r = int(np.argmin((idx[:, 0] < idx[:, 1]) & (idx[:, 1] < idx[:, 2])))
        raise InputError(where, f"triplet {seq.iloc[r]} {idx[r].tolist()} is not in time order")
    # Only triplets whose three frames are all in the split: the split column says so, frames.parquet decides.
    keep = (splits[off[:, None] + idx] == SPLIT_CODES[split]).all(axis=1)
    df, seq, idx = df[keep], seq[keep], idx[keep]
    names = np.array([_name_hash(dataset, s) for s in seq.unique()], np.uint64)
    h = pd.Series(names, index=seq.unique()).reindex(seq.to_numpy()).to_numpy(np.uint64)
    for col in range(3):
        h = _mix64(h + idx[:, col].astype(np.uint64) * GOLDEN)
    return pd.DataFrame({"entry": np.full(len(df), entry, np.int64), "dataset": dataset, "sequence": seq.to_numpy(object),
                         "prev": idx[:, 0], "center": idx[:, 1], "next": idx[:, 2],
                         "environment": df["environment"].astype(str).to_numpy(object), "ident": h,
                         "sel": _mix64(h ^ sel_salt)}, index=df.index)


def _expand(df: pd.DataFrame, base: dict[int, int], threshold: dict[int, int], order_salt: np.uint64) -> pd.DataFrame:
    """Each triplet repeated by its weight (the seeded lowest-`sel` ones get the one extra copy), with its order key."""
    entry = df["entry"].to_numpy()
    copies = np.array([base[e] for e in entry], np.int64) if len(df) else np.zeros(0, np.int64)
    has = np.array([e in threshold for e in entry], bool)
    thr = np.array([threshold.get(e, 0) for e in entry], np.uint64)
    copies += has & (df["sel"].to_numpy(np.uint64) <= thr)
    rows = np.repeat(np.arange(len(df)), copies)
    out = df.iloc[rows].drop(columns=["sel"]).reset_index(drop=True)
    copy = np.arange(len(rows)) - np.repeat(np.cumsum(copies) - copies, copies)
    key = _mix64(_mix64(out["ident"].to_numpy(np.uint64) ^ order_salt) + copy.astype(np.uint64))
    return out.assign(copy=copy.astype(np.int64), key=key.view(np.int64))


def plan_mix(recipe: str | Path | Recipe, data: str | Path, seed: int = 0, split: str = "train",
             size: tuple[int, int] | None = None, storage_options: dict | None = None) -> MixPlan:
    """Select, check, weight and order the triplets of a mix (runs on the current Dask scheduler)."""
    recipe = _as_recipe(recipe)
    so = storage_options or {}
    data = str(data)
    if split not in SPLITS:
        raise ValueError(f"--split must be one of {', '.join(SPLITS)}")
    label = f"{recipe.kind} {recipe.name}"
    infos, missing = {}, []
    for ds in dict.fromkeys(s.dataset for s in recipe.sources):
        try:
            infos[ds] = open_source(data, ds, so, label)
        except FileNotFoundError as exc:  # name every dataset still to ingest, not only the first
            missing.append(str(exc))
    if missing:
        raise FileNotFoundError("\n".join(missing))
    names = _select(recipe, infos)
    eigen = _eigen_test_drives()
    leaks = {(s.dataset, q): why for s, seqs in zip(recipe.sources, names) for q in seqs
             if (why := test_scene_reason(infos[s.dataset], q, eigen))}
    dropped = []
    if recipe.drop_test_scenes and leaks:
        dropped = sorted(f"{ds}/{q}" for ds, q in leaks)
        names = [[q for q in seqs if (s.dataset, q) not in leaks] for s, seqs in zip(recipe.sources, names)]
    sel_salt, order_salt = _salt(seed, "select"), _salt(seed, "order")
    parts = [_read_entry(i, infos[s.dataset], seqs, split, so, sel_salt)
             for i, (s, seqs) in enumerate(zip(recipe.sources, names)) if seqs]
    if not parts:
        raise ValueError(f"{label} selects no sequences")
    checked = dd.concat(parts).persist()
    per_seq = checked.groupby(["entry", "dataset", "sequence"]).size().compute()
    counts = {(ds, q): int(c) for (_, ds, q), c in per_seq.items()}
    live = {k: why for k, why in leaks.items() if counts.get(k, 0) > 0}
    if live and not recipe.drop_test_scenes:
        raise LeakageError(_leak_message(label, live, counts))
    available = [int(per_seq[per_seq.index.get_level_values(0) == i].sum()) for i in range(len(recipe.sources))]
    targets = target_counts(list(recipe.sources), available)
    base = {i: (t // n if n else 0) for i, (t, n) in enumerate(zip(targets, available))}
    extra = {i: t - base[i] * n for i, (t, n) in enumerate(zip(targets, available)) if n and t - base[i] * n}
    threshold = _thresholds(checked, extra)
    expanded = checked.map_partitions(_expand, base, threshold, order_salt,
                                      meta=CHECKED_META.drop(columns=["sel"]).assign(copy=pd.Series(dtype="int64"),
                                                                                      key=pd.Series(dtype="int64")))
    ordered = expanded.sort_values("key").compute()
    if len(ordered) != sum(targets):
        raise RuntimeError(f"planned {len(ordered)} triplets, the recipe asks for {sum(targets)}")
    if len(ordered) == 0:
        raise ValueError(f"{label} selects no {split} triplets")
    if ordered["key"].duplicated().any():  # a 64-bit collision: break the tie by identity, still seed-pure
        ordered = ordered.sort_values(["key", "dataset", "sequence", "center", "copy"], kind="stable")
    return _finish_plan(ordered.reset_index(drop=True), infos, size, so, dropped)


def _select(recipe: Recipe, infos: dict[str, SourceInfo]) -> list[list[str]]:
    """Sequence names of each recipe source; two sources may not both take a sequence."""
    names = [s.matches(infos[s.dataset].sequences) for s in recipe.sources]
    seen: dict[tuple[str, str], int] = {}
    for i, (s, seqs) in enumerate(zip(recipe.sources, names)):
        for q in seqs:
            if (s.dataset, q) in seen:
                raise ValueError(f"recipe sources #{seen[(s.dataset, q)] + 1} and #{i + 1} both take {s.dataset}/{q}; "
                                 "a triplet's weight must come from one source")
            seen[(s.dataset, q)] = i
    return names


def _read_entry(entry: int, info: SourceInfo, sequences: list[str], split: str, so: dict,
                sel_salt: np.uint64) -> dd.DataFrame:
    url = _join(info.url, "triplets.parquet")
    try:
        df = dd.read_parquet(url, columns=COLUMNS, filters=[("split", "==", split), ("sequence", "in", sequences)],
                             storage_options=so or None)
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(url, f"cannot read triplets: {exc}") from None
    return df.map_partitions(_checked, entry, info.url, info.dataset, info.offsets, info.lengths, info.splits, split,
                             sel_salt, meta=CHECKED_META)


def _thresholds(checked: dd.DataFrame, extra: dict[int, int]) -> dict[int, int]:
    """Per source, the largest `sel` among its `extra` lowest: those triplets get one copy more."""
    if not extra:
        return {}
    keys = list(extra)
    lows = dask.compute(*[checked["sel"][checked["entry"] == e].nsmallest(extra[e]) for e in keys])
    return {e: int(low.max()) for e, low in zip(keys, lows)}


def _finish_plan(ordered: pd.DataFrame, infos: dict[str, SourceInfo], size: tuple[int, int] | None, so: dict,
                 dropped: list[str]) -> MixPlan:
    """Sizes, K per triplet and the source checksums of the sequences the mix uses."""
    pairs = ordered[["dataset", "sequence"]].drop_duplicates().sort_values(["dataset", "sequence"])
    groups = [_join(infos[ds].url, "store.zarr", q) for ds, q in pairs.itertuples(index=False)]
    metas = _sequence_metas(groups, so, [infos[ds].lengths[q] for ds, q in pairs.itertuples(index=False)])
    Ks = [np.array(attrs["K"], np.float64) for attrs in metas]
    sizes = [tuple(attrs["size"]) for attrs in metas]
    sources: dict = {}
    for (ds, q), attrs in zip(pairs.itertuples(index=False), metas):
        entry = sources.setdefault(ds, {"ingest_json": infos[ds].ingest_sha, "sequences": {}})
        entry["sequences"][q] = attrs.get("checksums", {}).get("rgb")
    if size is None and len(set(sizes)) > 1:
        found = sorted({f"{w}x{h}" for w, h in sizes})
        raise ValueError(f"the sources have different sizes ({', '.join(found)}); ingest them at one size "
                         "or pass --size WxH to resize them (K follows)")
    target = tuple(size) if size is not None else sizes[0]
    Kt = np.stack([transform_K(K, make_plan(s, target, "resize")) if s != target else K for K, s in zip(Ks, sizes)])
    seq_id = pd.MultiIndex.from_frame(pairs).get_indexer(pd.MultiIndex.from_frame(ordered[["dataset", "sequence"]]))
    M = len(ordered)
    manifest = pd.DataFrame({"index": np.arange(M, dtype=np.int64), "dataset": ordered["dataset"].astype(str),
                             "sequence": ordered["sequence"].astype(str), "prev": ordered["prev"].astype(np.int64),
                             "center": ordered["center"].astype(np.int64), "next": ordered["next"].astype(np.int64),
                             "environment": ordered["environment"].astype(str), "shard": np.zeros(M, np.int64)})
    return MixPlan(manifest, Kt[seq_id].astype(np.float32), target, groups, seq_id.astype(np.int32), sources,
                   dropped, any(s != target for s in sizes))


def _sequence_metas(urls: list[str], so: dict, frames: list[int]) -> list[dict]:
    """Attributes of source sequences, checked against their rgb arrays before anything is allocated.

    Reads the Zarr v3 metadata documents (zarr.json) themselves, all in one fsspec `cat`: thousands of
    sequences (ScanNet) cost one batch of small reads, concurrent on object stores.
    """
    if not urls:
        return []
    fs, _ = _fs(urls[0], so)
    paths = [fsspec.core.strip_protocol(p) for u in urls for p in (_join(u, "zarr.json"), _join(u, "rgb", "zarr.json"))]
    blobs = fs.cat(paths, on_error="return")
    out = []
    for url, n, i in zip(urls, frames, range(0, len(paths), 2)):
        group, rgb = (_metadata(url, blobs.get(paths[i + k])) for k in (0, 1))
        attrs = group.get("attributes") or {}
        size = attrs.get("size")
        if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and 16 <= v <= 8192 for v in size)):
            raise InputError(url, f"attribute size {size!r} is not [W, H] within 16..8192")
        try:
            K = np.array(attrs.get("K"), dtype=np.float64)
        except (TypeError, ValueError):
            K = np.zeros(0)
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise InputError(url, "attribute K is not a finite 3x3 matrix")
        want = [n, size[1], size[0], 3]
        if rgb.get("data_type") != "uint8" or rgb.get("shape") != want:
            raise InputError(_join(url, "rgb"), f"is {rgb.get('data_type')} {rgb.get('shape')}, expected uint8 {want} "
                                                "(frames.parquet and attribute size)")
        out.append(attrs)
    return out


def _metadata(url: str, blob) -> dict:
    if not isinstance(blob, bytes):
        raise InputError(url, f"not a readable Zarr v3 node ({blob!r})")
    try:
        doc = json.loads(blob)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise InputError(url, "zarr.json is not valid JSON") from None
    if not isinstance(doc, dict) or doc.get("zarr_format") != 3:
        raise InputError(url, "not a Zarr v3 node")
    return doc


# --- materializing: one task per output shard -------------------------------------------------------------


def _fingerprint(plan: MixPlan, S: int) -> str:
    """Everything the stored shards depend on: a rerun with the same fingerprint may keep finished shards."""
    m = plan.manifest
    h = hashlib.sha256()
    for col in ("prev", "center", "next"):
        h.update(m[col].to_numpy(np.int64).tobytes())
    h.update("\n".join(plan.groups).encode())
    h.update(plan.seq_id.tobytes())
    h.update(plan.K.tobytes())
    h.update(json.dumps([list(plan.size), S, CODEC_NAME, plan.sources, FORMAT_VERSION], sort_keys=True).encode())
    return h.hexdigest()


def _prepare_out(out: str, so: dict, plan: MixPlan, S: int, fp: str, overwrite: bool) -> bool:
    """Create (or, resuming the same plan, keep) the output arrays. True when resuming."""
    fs, root = _fs(out, so)
    if fs.exists(_join(root, "mix.json")):
        if not overwrite:
            raise FileExistsError(f"{out}: already holds a complete mix; pass --overwrite to replace it")
        fs.rm(_join(root, "mix.json"))  # first, so an interrupted overwrite never looks complete
        fs.rm(root, recursive=True)
    if fs.exists(root):
        others = {p.rstrip("/").rsplit("/", 1)[-1] for p in fs.ls(root, detail=False)} - OUR_NAMES
        if others:
            raise FileExistsError(f"{out}: holds other files ({', '.join(sorted(others)[:5])}); a mix needs its own folder")
    plan_url = _join(out, "partial", "plan.json")
    M, (W, H) = len(plan.manifest), plan.size
    if fs.exists(_join(root, "partial", "plan.json")) and json.loads(fs.cat_file(_join(root, "partial", "plan.json"))).get("fingerprint") == fp:
        try:
            rgb = zarr.open_array(_join(out, "triplets.zarr", "rgb"), mode="r", **_zarr_kw(out, so))
            if tuple(rgb.shape) == (M, 3, H, W, 3):
                return True
        except (FileNotFoundError, KeyError, ValueError):
            pass
    for name in ("partial", "triplets.zarr", "manifest.parquet"):
        if fs.exists(_join(root, name)):
            fs.rm(_join(root, name), recursive=True)
    fs.makedirs(_join(root, "partial", "done"), exist_ok=True)
    group = zarr.open_group(_join(out, "triplets.zarr"), mode="w", **_zarr_kw(out, so))
    group.create_array("rgb", shape=(M, 3, H, W, 3), dtype="uint8", chunks=(1, 3, H, W, 3), shards=(S, 3, H, W, 3),
                       compressors=CODEC, fill_value=0, attributes={"shard_triplets": S})
    group.create_array("K", shape=(M, 3, 3), dtype="float32", chunks=(S, 3, 3), fill_value=0)
    _put(plan_url, json.dumps({"fingerprint": fp}).encode(), so)
    return False


def _shard_task(out: str, so: dict, shard: int, start: int, refs: np.ndarray, K: np.ndarray, groups: dict[int, str],
                size: tuple[int, int], fp: str) -> dict:
    """Build (or verify and keep) output shard `shard`: rows start .. start + len(refs).

    refs: (n, 4) int64 of (sequence id, prev, center, next). Returns the sha256 of the shard's rgb and K bytes.
    """
    marker = _join(out, "partial", "done", f"{shard:07d}.json")
    fs, mpath = _fs(marker, so)
    kw = _zarr_kw(out, so)
    rgb_out = zarr.open_array(_join(out, "triplets.zarr", "rgb"), mode="r+", **kw)
    K_out = zarr.open_array(_join(out, "triplets.zarr", "K"), mode="r+", **kw)
    stop = start + len(refs)
    if fs.exists(mpath) and _verified(json.loads(fs.cat_file(mpath)), fp, rgb_out, K_out, start, stop):
        done = json.loads(fs.cat_file(mpath))
        return {"rgb": done["rgb"], "K": done["K"], "kept": True}
    W, H = size
    block = np.empty((len(refs), 3, H, W, 3), np.uint8)
    for sid in np.unique(refs[:, 0]):
        rows = np.flatnonzero(refs[:, 0] == sid)
        want = np.unique(refs[rows, 1:])
        src = zarr.open_array(_join(groups[int(sid)], "rgb"), mode="r", **_zarr_kw(groups[int(sid)], so))
        frames = src.get_orthogonal_selection((want,))
        if frames.shape[1:3] != (H, W):
            frames = np.stack([_resize(f, size) for f in frames])
        for j in range(3):
            block[rows, j] = frames[np.searchsorted(want, refs[rows, 1 + j])]
    K = np.ascontiguousarray(K, np.float32)
    for key in (("rgb", "c", str(shard), "0", "0", "0", "0"), ("K", "c", str(shard), "0", "0")):
        # A left-over file (damaged, or cut off mid-write) would be read and merged by zarr: start clean.
        path = _fs(_join(out, "triplets.zarr", *key), so)[1]
        if fs.exists(path):
            fs.rm(path)
    rgb_out[start:stop] = block
    K_out[start:stop] = K
    result = {"fingerprint": fp, "rgb": _sha(block.tobytes()), "K": _sha(K.tobytes())}
    _put(marker, json.dumps(result).encode(), so)
    return {"rgb": result["rgb"], "K": result["K"], "kept": False}


def _verified(done: dict, fp: str, rgb: zarr.Array, K: zarr.Array, start: int, stop: int) -> bool:
    """A finished shard is kept only if it reads back whole and hashes to what its marker says."""
    if done.get("fingerprint") != fp:
        return False
    try:
        return done.get("rgb") == _sha(np.ascontiguousarray(rgb[start:stop]).tobytes()) \
            and done.get("K") == _sha(np.ascontiguousarray(K[start:stop]).tobytes())
    except Exception:  # whatever a damaged shard raises on decode (checksum, truncation): rebuild it
        return False


def _resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    shrink = img.shape[1] > size[0]
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def mix(recipe: str | Path | Recipe, data: str | Path, out: str | Path, seed: int = 0, split: str = "train",
        workers: int = 2, scheduler: str | None = None, size: tuple[int, int] | None = None,
        storage_options: dict | None = None, shard_triplets: int = SHARD_TRIPLETS, overwrite: bool = False,
        progress: bool = True) -> dict:
    """Build the mix of `recipe` (a variant name, a recipe file or a Recipe) from DATA into OUT; returns mix.json.

    scheduler: None = a local Dask cluster of `workers` processes; "threads"; or a scheduler address.
    """
    so = storage_options or {}
    out = str(out)
    if not 1 <= shard_triplets <= 4096:
        raise ValueError("--shard-triplets must be within 1..4096")
    t0 = time.time()
    resolved = _as_recipe(recipe)
    with dask_client(scheduler or "processes", workers) as client, \
            dask.config.set(scheduler="threads", num_workers=workers) if client is None else contextlib.nullcontext():
        plan = plan_mix(resolved, data, seed, split, size, so)
        S, M = shard_triplets, len(plan.manifest)
        plan.manifest["shard"] = plan.manifest["index"] // S
        fp = _fingerprint(plan, S)
        resumed = _prepare_out(out, so, plan, S, fp, overwrite)
        refs = np.column_stack([plan.seq_id, plan.manifest[["prev", "center", "next"]].to_numpy(np.int64)]).astype(np.int64)
        args = []
        for s in range(math.ceil(M / S)):
            r = refs[s * S:(s + 1) * S]
            args.append((out, so, s, s * S, r, plan.K[s * S:(s + 1) * S], {int(i): plan.groups[i] for i in np.unique(r[:, 0])},
                         plan.size, fp))
        results = run_tasks(client, _shard_task, args, weights=[1] * len(args), total=len(args),
                            desc=f"mix {resolved.name}", progress=progress, workers=workers, unit="shard")
    buf = pa.BufferOutputStream()
    pq.write_table(pa.Table.from_pandas(plan.manifest[MANIFEST_COLUMNS], preserve_index=False), buf)
    _put(_join(out, "manifest.parquet"), buf.getvalue().to_pybytes(), so)
    summary = _summary(resolved, plan, seed, split, S, results, time.time() - t0, resumed)
    fs, root = _fs(out, so)
    fs.rm(_join(root, "partial"), recursive=True)
    _put(_join(out, "mix.json"), json.dumps(summary, indent=1).encode(), so)
    return summary


def _summary(recipe: Recipe, plan: MixPlan, seed: int, split: str, S: int, results: list[dict], seconds: float,
             resumed: bool) -> dict:
    m = plan.manifest
    joined = {k: "sha256:" + _sha("".join(r[k] for r in results).encode()) for k in ("rgb", "K")}
    return {
        "format_version": FORMAT_VERSION, "recipe": recipe.to_dict(), "seed": seed, "split": split,
        "sources": plan.sources,
        "counts": {"datasets": {k: int(v) for k, v in m["dataset"].value_counts().sort_index().items()},
                   "environments": {k: int(v) for k, v in m["environment"].value_counts().sort_index().items()},
                   "sequences": int(len(plan.groups))},
        "triplets": int(len(m)), "shard_triplets": S, "shards": len(results), "size": list(plan.size),
        "resized": plan.resized, "codec": CODEC_NAME, "checksums": joined,
        "dropped_test_scenes": plan.dropped, "kept_shards": sum(r["kept"] for r in results),
        "resumed": resumed, "seconds": round(seconds, 2),
    }


# --- inspect ---------------------------------------------------------------------------------------------------


def inspect_mix(path: str | Path, storage_options: dict | None = None) -> str:
    """What `simvodis-data inspect` prints for a mix folder."""
    so = storage_options or {}
    fs, root = _fs(str(path), so)
    if not fs.exists(_join(root, "mix.json")):
        raise FileNotFoundError(f"{path}: no mix.json, so not a (complete) mix")
    info = json.loads(fs.cat_file(_join(root, "mix.json")))
    M = info["triplets"]
    rgb_bytes = fs.du(_join(root, "triplets.zarr", "rgb"))
    W, H = info["size"]
    lines = [f"{path}: {info['recipe']['name']} mix of {M} {info['split']} triplets, seed {info['seed']}, "
             f"{info['shards']} shards of {info['shard_triplets']}, {W}x{H}, {info['codec']}",
             f"bytes/triplet: {rgb_bytes / max(M, 1):,.0f} stored ({3 * W * H * 3:,} raw)"]
    for kind in ("datasets", "environments"):
        counts = info["counts"][kind]
        lines.append(f"{kind}: " + ", ".join(f"{k} {v} ({v / max(M, 1):.1%})" for k, v in counts.items()))
    if info.get("dropped_test_scenes"):
        lines.append(f"test scenes left out: {len(info['dropped_test_scenes'])} ({', '.join(info['dropped_test_scenes'][:5])}"
                     f"{', ...' if len(info['dropped_test_scenes']) > 5 else ''})")
    return "\n".join(lines)
