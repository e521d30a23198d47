"""Planning a mix, a Dask dataframe job: every source's triplets.parquet is read, filtered to the split, checked
against frames.parquet, weighted by the recipe and put in the seeded order (pipeline/mix/order.py); the leakage
guard (pipeline/mix/guard.py) refuses any plan that would hold a frame of a test scene."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ..storage import location
from ...core.errors import InputError, MissingInput, UsageError
from . import guard, order
from ..storage.mix_folder import MAX_TRIPLETS
from .sources import SPLIT_CODES, SourceArray, SourceInfo, layout_of, read_source_info, sequence_metas
from ..ingest.normalize import make_plan, transform_K
from .recipes import RECIPES, Recipe, load_recipe, target_counts, variant

MIX_SPLITS = ("train", "val")  # the splits a mix draws from (`mix --split`); test frames never go in
VAL_HINT = ("; val frames are those a split list in manifests/splits/ names val (KITTI's eigen_zhou, SimVODIS's TUM "
            "RGB-D and Malaga lists) or those of an ingest with --split val (for sequences no list names: "
            "`simvodis-data ingest tum SEQUENCE --split val --out DATA`)")
COLUMNS = ["sequence", "prev", "center", "next", "split", "environment"]
CHECKED_META = pd.DataFrame({"entry": pd.Series(dtype="int64"), "dataset": pd.Series(dtype="object"),
                             "sequence": pd.Series(dtype="object"), "prev": pd.Series(dtype="int64"),
                             "center": pd.Series(dtype="int64"), "next": pd.Series(dtype="int64"),
                             "environment": pd.Series(dtype="object"), "ident": pd.Series(dtype="uint64"),
                             "sel": pd.Series(dtype="uint64")})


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


def as_recipe(recipe: str | Path | Recipe) -> Recipe:
    """A Recipe, a shipped variant's name, or a recipe file."""
    if isinstance(recipe, Recipe):
        return recipe
    if (RECIPES / f"{recipe}.toml").is_file() and not Path(recipe).exists():
        return variant(str(recipe))
    return load_recipe(recipe)


def plan_mix(recipe: str | Path | Recipe, data: str | Path, seed: int = 0, split: str = "train",
             size: tuple[int, int] | None = None, storage_options: dict | None = None) -> MixPlan:
    """Select, check, weight and order the triplets of a mix (runs on the current Dask scheduler)."""
    recipe = as_recipe(recipe)
    storage_options = storage_options or {}
    data = str(data)
    if split not in MIX_SPLITS:
        raise UsageError(f"--split must be one of {', '.join(MIX_SPLITS)}")
    label = f"{recipe.kind} {recipe.name}"
    infos = _read_source_infos(recipe, data, storage_options, label)
    names = _select(recipe, infos)
    leaks = guard.held_out_scenes(recipe, infos, names)
    dropped = []
    if recipe.drop_test_scenes and leaks:
        dropped = sorted(f"{ds}/{q}" for ds, q in leaks)
        names = [[q for q in seqs if (s.dataset, q) not in leaks] for s, seqs in zip(recipe.sources, names)]
    sel_salt, order_salt = order.salt(seed, "select"), order.salt(seed, "order")
    parts = [_read_entry(i, infos[s.dataset], seqs, split, storage_options, sel_salt)
             for i, (s, seqs) in enumerate(zip(recipe.sources, names)) if seqs]
    if not parts:
        raise UsageError(f"{label} selects no sequences")
    import dask.dataframe as dd  # here, not at the top: shard tasks in worker processes need none of it

    checked = dd.concat(parts).persist()
    per_seq = checked.groupby(["entry", "dataset", "sequence"]).size().compute()
    counts = {(ds, q): int(c) for (_, ds, q), c in per_seq.items()}
    live = {k: why for k, why in leaks.items() if counts.get(k, 0) > 0}
    if live and not recipe.drop_test_scenes:
        raise guard.refuse(label, live, counts)
    ordered = _weighted_order(recipe, checked, per_seq, order_salt)
    if len(ordered) == 0:
        raise UsageError(f"{label} selects no {split} triplets" + (VAL_HINT if split == "val" else ""))
    return _finish_plan(ordered, infos, size, storage_options, dropped)


def _read_source_infos(recipe: Recipe, data: str, storage_options: dict, label: str) -> dict[str, SourceInfo]:
    infos, missing = {}, []
    for ds in dict.fromkeys(s.dataset for s in recipe.sources):
        try:
            infos[ds] = read_source_info(data, ds, storage_options, label)
        except MissingInput as exc:  # name every dataset still to ingest, not only the first
            missing.append(exc.message)
    if missing:
        raise MissingInput(data, "\n".join(missing))
    return infos


def _weighted_order(recipe: Recipe, checked, per_seq: pd.Series, order_salt: np.uint64) -> pd.DataFrame:
    """Every triplet as many times as its source's weight asks, in the seeded order."""
    available = [int(per_seq[per_seq.index.get_level_values(0) == i].sum()) for i in range(len(recipe.sources))]
    targets = target_counts(list(recipe.sources), available)
    if sum(targets) > MAX_TRIPLETS:  # before a row of it is allocated (8 bytes a triplet and more)
        raise UsageError(f"{recipe.kind} {recipe.name} asks for {sum(targets):,} triplets (from {sum(available):,} "
                         f"available), more than a mix may hold ({MAX_TRIPLETS:,}); lower its weights")
    base = {i: (t // n if n else 0) for i, (t, n) in enumerate(zip(targets, available))}
    extra = {i: t - base[i] * n for i, (t, n) in enumerate(zip(targets, available)) if n and t - base[i] * n}
    threshold = order.thresholds(checked, extra)
    meta = CHECKED_META.drop(columns=["sel"]).assign(copy=pd.Series(dtype="int64"), key=pd.Series(dtype="int64"))
    ordered = checked.map_partitions(order.expand, base, threshold, order_salt, meta=meta).sort_values("key").compute()
    if len(ordered) != sum(targets):
        raise RuntimeError(f"planned {len(ordered)} triplets, the recipe asks for {sum(targets)}")
    if ordered["key"].duplicated().any():  # a 64-bit collision: break the tie by identity, still seed-pure
        ordered = ordered.sort_values(["key", "dataset", "sequence", "center", "copy"], kind="stable")
    return ordered.reset_index(drop=True)


def _select(recipe: Recipe, infos: dict[str, SourceInfo]) -> list[list[str]]:
    """Sequence names of each recipe source; two sources may not both take a sequence."""
    names = [s.matches(infos[s.dataset].sequences) for s in recipe.sources]
    seen: dict[tuple[str, str], int] = {}
    for i, (s, seqs) in enumerate(zip(recipe.sources, names)):
        for q in seqs:
            if (s.dataset, q) in seen:
                raise UsageError(f"recipe sources #{seen[(s.dataset, q)] + 1} and #{i + 1} both take {s.dataset}/{q}; "
                                 "a triplet's weight must come from one source")
            seen[(s.dataset, q)] = i
    return names


def _read_entry(entry: int, info: SourceInfo, sequences: list[str], split: str, storage_options: dict, sel_salt: np.uint64):
    import dask.dataframe as dd

    url = location.join(info.url, "triplets.parquet")
    try:
        df = dd.read_parquet(url, columns=COLUMNS, filters=[("split", "==", split), ("sequence", "in", sequences)],
                             storage_options=storage_options or None)
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(url, f"cannot read triplets: {exc}") from None
    return df.map_partitions(_checked, entry, info.url, info.dataset, info.offsets, info.lengths, info.splits, split,
                             sel_salt, meta=CHECKED_META)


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
    h = order.identity(dataset, seq, idx)
    return pd.DataFrame({"entry": np.full(len(df), entry, np.int64), "dataset": dataset, "sequence": seq.to_numpy(object),
                         "prev": idx[:, 0], "center": idx[:, 1], "next": idx[:, 2],
                         "environment": df["environment"].astype(str).to_numpy(object), "ident": h,
                         "sel": order.mix64(h ^ sel_salt)}, index=df.index)


def _finish_plan(ordered: pd.DataFrame, infos: dict[str, SourceInfo], size: tuple[int, int] | None, storage_options: dict,
                 dropped: list[str]) -> MixPlan:
    """Sizes, K per triplet and the source checksums of the sequences the mix uses."""
    pairs = ordered[["dataset", "sequence"]].drop_duplicates().sort_values(["dataset", "sequence"])
    groups = [location.join(infos[ds].url, "store.zarr", q) for ds, q in pairs.itertuples(index=False)]
    lengths = [infos[ds].lengths[q] for ds, q in pairs.itertuples(index=False)]
    metas, rgbs = sequence_metas(groups, storage_options, lengths)
    Ks = [np.array(attrs["K"], np.float64) for attrs in metas]
    sizes = [tuple(attrs["size"]) for attrs in metas]
    arrays = [SourceArray(location.join(g, "rgb"), infos[ds].url, f"{q}/rgb", n, size, layout_of(rgb, g))
              for g, (ds, q), n, size, rgb in zip(groups, pairs.itertuples(index=False), lengths, sizes, rgbs)]
    sources: dict = {}
    for (ds, q), attrs in zip(pairs.itertuples(index=False), metas):
        entry = sources.setdefault(ds, {"ingest_json": infos[ds].ingest_sha, "sequences": {}, "triplet_dt": {}})
        entry["sequences"][q] = attrs.get("checksums", {}).get("rgb")
        entry["triplet_dt"][q] = attrs.get("triplet_dt")  # infer's default step for a run trained on this mix
    if size is None and len(set(sizes)) > 1:
        found = sorted({f"{w}x{h}" for w, h in sizes})
        raise UsageError(f"the sources have different sizes ({', '.join(found)}); ingest them at one size "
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
