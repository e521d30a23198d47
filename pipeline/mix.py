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

import hashlib
import json
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import dask
import fsspec
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import zarr
from zarr.core.metadata import ArrayV3Metadata

from manifests import split_file
from pipeline import durable, location, lock, shards, verify
from pipeline.errors import InputError
from pipeline.location import Folder
from pipeline.cluster import dask_client_soon, run_tasks
from pipeline.normalize import make_plan, transform_K
from pipeline.recipes import RECIPES, Recipe, load_recipe, target_counts, variant

FORMAT_VERSION = 1
SPLITS = ("train", "val")
MANIFEST_COLUMNS = ["index", "dataset", "sequence", "prev", "center", "next", "environment", "shard"]
OUR_NAMES = {"triplets.zarr", "manifest.parquet", "mix.json", "partial"}
# KITTI odometry 09 and 10 are these raw drives (odometry devkit readme): the same scenes under other names.
ODOMETRY_TEST_DRIVES = {"2011_09_30_drive_0033": "09", "2011_09_30_drive_0034": "10"}
GOLDEN = np.uint64(0x9E3779B97F4A7C15)


class LeakageError(ValueError):
    """The mix would hold frames of test scenes."""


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
    url = location.join(data, dataset)
    fs, path = location.fs_of(url, so)
    hint = f"run `simvodis-data ingest {dataset} ... --out {data}`"
    if not fs.exists(location.join(path, "ingest.json")):
        state = "holds an unfinished ingest (no ingest.json)" if fs.exists(path) else "does not exist"
        raise FileNotFoundError(f"{needed_by} needs {url}, which {state}: {hint}")
    raw = fs.cat_file(location.join(path, "ingest.json"))
    try:
        ingest = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(location.join(url, "ingest.json"), f"not valid JSON: {exc}") from None
    frames_url = location.join(url, "frames.parquet")
    try:
        frames = pq.read_table(location.join(path, "frames.parquet"), columns=["sequence", "frame", "split"], filesystem=fs).to_pandas()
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
        attrs = json.loads(fs.cat_file(location.join(path, "store.zarr", seq, "zarr.json"))).get("attributes", {})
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
class SourceArray:
    """A source sequence's rgb array, as a mix task reads it."""
    url: str  # the array's folder
    store: str  # DATA/<dataset> it belongs to, and the array's name there: for messages
    name: str
    frames: int
    size: tuple[int, int]  # (W, H)
    layout: shards.Layout | None  # None: not a layout pipeline/shards.py reads (read through Zarr)


@dataclass
class MixPlan:
    manifest: pd.DataFrame  # MANIFEST_COLUMNS, in stored order
    K: np.ndarray  # (M, 3, 3) float32, for `size`
    size: tuple[int, int]  # (W, H) of the mix
    groups: list[str]  # url of each source sequence group; manifest row -> groups[seq_id[row]]
    arrays: list[SourceArray]  # the rgb array of each group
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
    where = location.join(info_url, "triplets.parquet")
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
    import dask.dataframe as dd  # here, not at the top: shard tasks in worker processes need none of it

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
    import dask.dataframe as dd

    url = location.join(info.url, "triplets.parquet")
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
    groups = [location.join(infos[ds].url, "store.zarr", q) for ds, q in pairs.itertuples(index=False)]
    lengths = [infos[ds].lengths[q] for ds, q in pairs.itertuples(index=False)]
    metas, rgbs = _sequence_metas(groups, so, lengths)
    Ks = [np.array(attrs["K"], np.float64) for attrs in metas]
    sizes = [tuple(attrs["size"]) for attrs in metas]
    arrays = [SourceArray(location.join(g, "rgb"), infos[ds].url, f"{q}/rgb", n, size, _layout(rgb, g))
              for g, (ds, q), n, size, rgb in zip(groups, pairs.itertuples(index=False), lengths, sizes, rgbs)]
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
    return MixPlan(manifest, Kt[seq_id].astype(np.float32), target, groups, arrays, seq_id.astype(np.int32), sources,
                   dropped, any(s != target for s in sizes))


def _layout(rgb: dict, group_url: str) -> shards.Layout | None:
    """The shard layout of a source rgb array from its zarr.json; None for one pipeline/shards.py does not read."""
    try:
        return shards.layout(ArrayV3Metadata.from_dict(rgb), location.join(group_url, "rgb"))
    except shards.NotNative:
        return None
    except (TypeError, ValueError, KeyError) as exc:
        raise InputError(location.join(group_url, "rgb", "zarr.json"), f"not valid Zarr v3 array metadata ({exc})") from None


def _sequence_metas(urls: list[str], so: dict, frames: list[int]) -> tuple[list[dict], list[dict]]:
    """Attributes of source sequences and the metadata of their rgb arrays, checked against each other before
    anything is allocated.

    Reads the Zarr v3 metadata documents (zarr.json) themselves, all in one fsspec `cat`: thousands of
    sequences (ScanNet) cost one batch of small reads, concurrent on object stores.
    """
    if not urls:
        return [], []
    fs, _ = location.fs_of(urls[0], so)
    paths = [fsspec.core.strip_protocol(p) for u in urls for p in (location.join(u, "zarr.json"), location.join(u, "rgb", "zarr.json"))]
    blobs = fs.cat(paths, on_error="return")
    out, rgbs = [], []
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
            raise InputError(location.join(url, "rgb"), f"is {rgb.get('data_type')} {rgb.get('shape')}, expected uint8 {want} "
                                                        "(frames.parquet and attribute size)")
        out.append(attrs)
        rgbs.append(rgb)
    return out, rgbs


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
    h.update(json.dumps([list(plan.size), S, shards.MIX_CODEC_NAME, plan.sources, FORMAT_VERSION],
                        sort_keys=True).encode())
    return h.hexdigest()


def _prepare_out(out: Folder, plan: MixPlan, S: int, fp: str, overwrite: bool) -> tuple[bool, shards.Layout]:
    """Create (or, resuming the same plan, keep) the output arrays. True when resuming; the rgb shard layout."""
    for name in out.names():  # half a manifest.parquet or mix.json of a killed run (the lock: no live writer's)
        if durable.temp_of(name) in OUR_NAMES:
            out.remove(name)
    others = [name for name in out.names() if name not in OUR_NAMES]
    if others:
        raise FileExistsError(f"{out}: holds other files ({', '.join(others[:5])}); a mix needs its own folder")
    if out.exists("mix.json"):
        if not overwrite:
            raise FileExistsError(f"{out}: already holds a complete mix; pass --overwrite to replace it")
        out.remove("mix.json")  # first, so an interrupted overwrite never looks complete
    M, (W, H) = len(plan.manifest), plan.size
    zkw = location.zarr_options(out.url, out.options)
    if out.exists("partial", "plan.json") and json.loads(out.read("partial", "plan.json")).get("fingerprint") == fp:
        try:
            rgb = zarr.open_array(out.url_of("triplets.zarr", "rgb"), mode="r", **zkw)
            if tuple(rgb.shape) == (M, 3, H, W, 3):
                return True, shards.layout(rgb)
        except (FileNotFoundError, KeyError, ValueError):
            pass
    for name in ("partial", "triplets.zarr", "manifest.parquet"):
        out.remove(name)
    out.makedirs("partial", "done")
    group = zarr.open_group(out.url_of("triplets.zarr"), mode="w", **zkw)
    rgb = group.create_array("rgb", shape=(M, 3, H, W, 3), dtype="uint8", chunks=(1, 3, H, W, 3),
                             shards=(S, 3, H, W, 3), compressors=shards.MIX_CODEC, fill_value=0,
                             attributes={"shard_triplets": S})
    group.create_array("K", shape=(M, 3, 3), dtype="float32", chunks=(S, 3, 3), fill_value=0,
                       compressors=shards.MIX_K_CODEC)
    out.write(json.dumps({"fingerprint": fp}).encode(), "partial", "plan.json")
    return False, shards.layout(rgb)


def _shard_task(out: str, so: dict, shard: int, start: int, refs: np.ndarray, K: np.ndarray,
                arrays: dict[int, SourceArray], size: tuple[int, int], lay: shards.Layout, fp: str) -> dict:
    """Build (or verify and keep) output shard `shard`: rows start .. start + len(refs).

    refs: (n, 4) int64 of (sequence id, prev, center, next). Returns the sha256 of the shard's rgb and K bytes.
    """
    folder = Folder(out, so)
    marker = ("partial", "done", f"{shard:07d}.json")
    rgb_root = folder.path_of("triplets.zarr", "rgb")
    K_out = zarr.open_array(folder.url_of("triplets.zarr", "K"), mode="r+", **location.zarr_options(out, so))
    stop = start + len(refs)
    if folder.exists(*marker):
        done = _marker(folder, marker)
        if _verified(done, fp, shards.ShardReader(folder.fs, rgb_root, lay, K_out.shape[0]), K_out, start, stop):
            return {"rgb": done["rgb"], "K": done["K"], "kept": True}
    W, H = size
    frames = {int(sid): _source_frames(arrays[int(sid)], np.unique(refs[refs[:, 0] == sid, 1:]), size, so)
              for sid in np.unique(refs[:, 0])}
    digest = hashlib.sha256()

    def triplets():  # assembled one at a time as the encoder takes them: the raw shard is never whole
        triplet = np.empty((3, H, W, 3), np.uint8)
        for sid, *positions in refs:
            want, decoded = frames[int(sid)]
            for j, k in enumerate(np.searchsorted(want, positions)):
                triplet[j] = decoded[k]  # a frame at a time: 4x cheaper than np.take's fancy copy
            digest.update(triplet)
            yield triplet

    shards.write_shard(folder.fs, rgb_root, lay, shard, triplets())
    K = np.ascontiguousarray(K, np.float32)
    # A left-over chunk (damaged, or cut off mid-write) would be read and merged by Zarr for a partial chunk.
    folder.remove("triplets.zarr", "K", K_out.metadata.encode_chunk_key((shard, 0, 0)))
    K_out[start:stop] = K
    result = {"fingerprint": fp, "rgb": digest.hexdigest(), "K": _sha(K.tobytes())}
    # Synced behind, as the shard: a marker lost or emptied by a power loss only means the shard is rebuilt.
    location.write_whole(folder.fs, folder.path_of(*marker), json.dumps(result).encode(), sync=False)
    return {"rgb": result["rgb"], "K": result["K"], "kept": False}


def _source_frames(src: SourceArray, want: np.ndarray, size: tuple[int, int], so: dict) -> tuple[np.ndarray, list]:
    """(want, frames): the source frames at positions `want` (sorted, unique), resized to `size` if needed.

    Read with ranged chunk reads (pipeline/shards.py: each shard's index once, the reads grouped by shard, every
    chunk checked for presence, size and CRC), or through Zarr for a layout it does not read. A damaged chunk is
    an InputError naming the store, array, shard and frame."""
    W, H = src.size
    # A buffer a frame: one for all (~35 MB) would be a fresh mmap, faulted in page by page, every task.
    frames = [np.empty((H, W, 3), np.uint8) for _ in want]
    if src.layout is None:
        _zarr_frames(src, want, frames, so)
    else:
        fs, root = location.fs_of(src.url, so)
        reader = shards.ShardReader(fs, root, src.layout, src.frames)
        try:
            reader.read_many(want, frames)
        except shards.Damaged as e:
            raise _damaged(src, e, reader.path(e.shard)) from None
    if src.size != tuple(size):
        frames = [_resize(f, size) for f in frames]
    return want, frames


def _damaged(src: SourceArray, e: shards.Damaged, path: str) -> InputError:
    S = src.layout.chunks
    lo, hi = e.shard * S, min((e.shard + 1) * S, src.frames) - 1
    return InputError(path, f"store {src.store}, array {src.name}, shard {e.shard} (frames {lo}-{hi}): frame {e.item} "
                            f"cannot be read: the shard {e.why}")


def _zarr_frames(src: SourceArray, want: np.ndarray, out: list[np.ndarray], so: dict) -> None:
    """Frames of a layout pipeline/shards.py does not read, through Zarr, refusing the shard or chunk files that
    are missing (Zarr would read them as zeros)."""
    arr = zarr.open_array(src.url, mode="r", **location.zarr_options(src.url, so))
    fs, root = location.fs_of(src.url, so)
    step = (arr.shards or arr.chunks)[0]
    for first in np.unique(want // step) * step:
        key = arr.metadata.encode_chunk_key((int(first) // step,) + (0,) * (arr.ndim - 1))
        if not fs.exists(location.join(root, key)):
            raise InputError(location.join(src.url, key), f"store {src.store}, array {src.name}: the file holding "
                                                          f"frame {int(want[want >= first][0])} is missing")
    try:
        for frame, value in zip(out, arr.get_orthogonal_selection((want,))):
            frame[...] = value
    except Exception as exc:  # whatever Zarr's codecs raise on damaged bytes
        raise InputError(src.url, f"store {src.store}, array {src.name}: frames cannot be read "
                                  f"({type(exc).__name__}: {' '.join(str(exc).split())})") from None


def _marker(folder: Folder, marker: tuple[str, ...]) -> dict:
    try:
        done = json.loads(folder.read(*marker))
    except (OSError, ValueError):  # unreadable (a crash while it was written): the shard is redone
        return {}
    return done if isinstance(done, dict) else {}


def _verified(done: dict, fp: str, rgb: shards.ShardReader, K: zarr.Array, start: int, stop: int) -> bool:
    """A finished shard is kept only if it reads back whole and hashes to what its marker says."""
    if done.get("fingerprint") != fp:
        return False
    digest = hashlib.sha256()
    triplet = np.empty(rgb.lay.chunk_shape, np.uint8)
    try:
        for row in range(start, stop):
            digest.update(rgb.read(row, triplet))
        return done.get("rgb") == digest.hexdigest() and done.get("K") == _sha(np.ascontiguousarray(K[start:stop]).tobytes())
    except Exception:  # whatever a damaged shard raises on decode (checksum, truncation): rebuild it
        return False


def _resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    shrink = img.shape[1] > size[0]
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


@lock.exclusive("mix", lambda a: Folder(a["out"], a["storage_options"]))
def mix(recipe: str | Path | Recipe, data: str | Path, out: str | Path, seed: int = 0, split: str = "train",
        workers: int = 2, scheduler: str | None = None, size: tuple[int, int] | None = None,
        storage_options: dict | None = None, shard_triplets: int = shards.MIX_SHARD, overwrite: bool = False,
        progress: bool = True, verify_sources: bool = False) -> dict:
    """Build the mix of `recipe` (a variant name, a recipe file or a Recipe) from DATA into OUT; returns mix.json.

    scheduler: None = a local Dask cluster of `workers` processes; "threads"; or a scheduler address.
    """
    so = storage_options or {}
    folder = Folder(out, so)
    if not 1 <= shard_triplets <= 4096:
        raise ValueError("--shard-triplets must be within 1..4096")
    t0 = time.time()
    resolved = _as_recipe(recipe)
    if verify_sources:  # `mix --verify`: every source file checked against its ingest.json before any is read
        verify.check_sources(str(data), [s.dataset for s in resolved.sources], so, progress)
    # The cluster starts while the plan is made here, on threads (a Dask dataframe job of seconds).
    with dask_client_soon(scheduler or "processes", workers) as client, \
            dask.config.set(scheduler="threads", num_workers=workers):
        plan = plan_mix(resolved, data, seed, split, size, so)
        S, M = shard_triplets, len(plan.manifest)
        plan.manifest["shard"] = plan.manifest["index"] // S
        fp = _fingerprint(plan, S)
        resumed, lay = _prepare_out(folder, plan, S, fp, overwrite)
        lock.stamp(folder, "partial", "plan.json")  # this run's id: checked before mix.json
        refs = np.column_stack([plan.seq_id, plan.manifest[["prev", "center", "next"]].to_numpy(np.int64)]).astype(np.int64)
        args = []
        for s in range(math.ceil(M / S)):
            r = refs[s * S:(s + 1) * S]
            args.append((folder.url, so, s, s * S, r, plan.K[s * S:(s + 1) * S],
                         {int(i): plan.arrays[i] for i in np.unique(r[:, 0])}, plan.size, lay, fp))
        results = run_tasks(client(), _shard_task, args, weights=[1] * len(args), total=len(args),
                            desc=f"mix {resolved.name}", progress=progress, workers=workers, unit="shard")
    buf = pa.BufferOutputStream()
    pq.write_table(pa.Table.from_pandas(plan.manifest[MANIFEST_COLUMNS], preserve_index=False), buf)
    folder.write(buf.getvalue().to_pybytes(), "manifest.parquet")
    summary = _summary(resolved, plan, seed, split, S, results, time.time() - t0, resumed)
    lock.confirm(folder, "partial", "plan.json")  # still this run's folder: else no mix.json
    folder.remove("partial")
    location.remove_temps(folder.fs, folder.path_of("triplets.zarr"))  # a killed earlier run's
    location.sync_tree(folder.fs, folder.path_of("triplets.zarr"))  # every shard durable before mix.json says so
    folder.write(json.dumps(summary, indent=1).encode(), "mix.json")
    return summary


def _summary(recipe: Recipe, plan: MixPlan, seed: int, split: str, S: int, results: list[dict], seconds: float,
             resumed: bool) -> dict:
    m = plan.manifest
    joined = {k: "sha256:" + _sha("".join(r[k] for r in results).encode()) for k in ("rgb", "K")}
    return {
        "format_version": FORMAT_VERSION, "recipe": recipe.to_dict(), "seed": seed, "split": split,
        "sources": _sources_with_K(plan),
        "counts": {"datasets": {k: int(v) for k, v in m["dataset"].value_counts().sort_index().items()},
                   "environments": {k: int(v) for k, v in m["environment"].value_counts().sort_index().items()},
                   "sequences": int(len(plan.groups))},
        "triplets": int(len(m)), "shard_triplets": S, "shards": len(results), "size": list(plan.size),
        "resized": plan.resized, "codec": shards.MIX_CODEC_NAME, "checksums": joined,
        "dropped_test_scenes": plan.dropped, "kept_shards": sum(r["kept"] for r in results),
        "resumed": resumed, "seconds": round(seconds, 2),
    }


def _sources_with_K(plan: MixPlan) -> dict:
    """mix.json's sources with each used sequence's K as its rows hold it (float32 values): the stream checks
    every row's K against it, so a damaged K is refused even where the source store cannot be reached."""
    sources = json.loads(json.dumps(plan.sources))
    m = plan.manifest
    first = pd.Series(np.arange(len(m))).groupby(plan.seq_id).first()
    for row in first.to_numpy():
        entry = sources[m["dataset"].iat[row]].setdefault("K", {})
        entry[m["sequence"].iat[row]] = plan.K[row].astype(np.float64).tolist()
    return sources


# --- inspect ---------------------------------------------------------------------------------------------------


def inspect_mix(path: str | Path, storage_options: dict | None = None) -> str:
    """What `simvodis-data inspect` prints for a mix folder."""
    so = storage_options or {}
    fs, root = location.fs_of(str(path), so)
    if not fs.exists(location.join(root, "mix.json")):
        raise FileNotFoundError(f"{path}: no mix.json, so not a (complete) mix")
    info = json.loads(fs.cat_file(location.join(root, "mix.json")))
    M = info["triplets"]
    rgb_bytes = fs.du(location.join(root, "triplets.zarr", "rgb"))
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
