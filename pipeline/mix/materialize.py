"""Materializing a planned mix: the output folder prepared (or a killed run's resumed), one task per output
shard (shard.py) run where the scheduler says, then manifest.parquet and, last, mix.json."""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
import time
from pathlib import Path

import dask
import dask.threaded
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import zarr
from tqdm import tqdm

from ..storage import contents, location, lock, shards, swap, verify
from ...core import durable
from ..cluster import dask_client_soon, run_tasks
from ...core.errors import ExistingOutput, UsageError
from ..storage.location import Folder
from ..storage.mix_folder import FORMAT_VERSION, MANIFEST_COLUMNS, OUR_NAMES
from .plan import MixPlan, as_recipe, plan_mix
from .shard import MixShardTask, build_mix_shard
from .sources import sha
from .recipes import Recipe


@lock.exclusive("mix", lambda a: Folder(a["out"], a["storage_options"]))
def mix(recipe: str | Path | Recipe, data: str | Path, out: str | Path, seed: int = 0, split: str = "train",
        workers: int = 2, scheduler: str | None = None, size: tuple[int, int] | None = None,
        storage_options: dict | None = None, shard_triplets: int = shards.MIX_SHARD, overwrite: bool = False,
        progress: bool = True, verify_sources: bool = False) -> dict:
    """Build the mix of `recipe` (a variant name, a recipe file or a Recipe) from DATA into OUT; returns mix.json.

    scheduler: pipeline/cluster.py's rule (None: a local Dask cluster of `workers` processes when workers > 1);
    "threads"; "processes"; or a scheduler address.
    """
    storage_options = storage_options or {}
    folder = Folder(out, storage_options)
    if not 1 <= shard_triplets <= 4096:
        raise UsageError("--shard-triplets must be within 1..4096")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise UsageError(f"--workers must be at least 1, got {workers!r}")
    t0 = time.time()
    resolved = as_recipe(recipe)
    if verify_sources:  # `mix --verify`: every source file checked against its ingest.json before any is read
        verify.check_sources(str(data), [s.dataset for s in resolved.sources], storage_options, progress)
    if folder.local:
        swap.recover(folder, "mix.json")
    _refuse_others(folder)
    if folder.exists("mix.json") and not overwrite:
        raise ExistingOutput(folder, "already holds a complete mix; pass --overwrite to replace it")
    with swap.building(folder, "mix.json", overwrite) as work:  # a complete local mix stays until the new one is whole
        return _build(work, resolved, data, seed, split, workers, scheduler, size, storage_options, shard_triplets, overwrite,
                      progress, t0)


def _build(folder: Folder, resolved: Recipe, data: str | Path, seed: int, split: str, workers: int,
           scheduler: str | None, size: tuple[int, int] | None, storage_options: dict, S: int, overwrite: bool, progress: bool,
           t0: float) -> dict:
    # The cluster starts while the plan is made here, on threads (a Dask dataframe job of seconds). The threaded
    # scheduler given as its function, not as "threads": Dask then does not import distributed to look for a
    # default client (0.3 s); and a function, unlike an executor, pickles into the config workers are given.
    with dask_client_soon(scheduler, workers, many=True, preload=[build_mix_shard.__module__]) as client, \
            dask.config.set(scheduler=dask.threaded.get, num_workers=workers):
        with planning_bar(f"plan {resolved.name}", progress):
            plan = plan_mix(resolved, data, seed, split, size, storage_options)
        plan.manifest["shard"] = plan.manifest["index"] // S
        fp = _fingerprint(plan, S)
        needs = _space_needed(folder, plan, storage_options)
        resumed, lays = _prepare_out(folder, plan, S, fp, overwrite)
        lock.stamp(folder, "partial", "plan.json")  # this run's id: checked before mix.json
        tasks = _tasks(folder, plan, S, lays, fp)
        try:
            results = run_tasks(client(), build_mix_shard, [(t,) for t in tasks], weights=[1] * len(tasks),
                                total=len(tasks), desc=f"mix {resolved.name}", progress=progress, workers=workers,
                                unit="shard")
        except OSError as exc:
            raise location.fault_of(exc, folder.url, needs) or exc from None
    buf = pa.BufferOutputStream()
    pq.write_table(pa.Table.from_pandas(plan.manifest[MANIFEST_COLUMNS], preserve_index=False), buf)
    manifest = buf.getvalue().to_pybytes()
    folder.write(manifest, "manifest.parquet")
    summary = _summary(resolved, plan, seed, split, S, results, time.time() - t0, resumed)
    written = {k: v for r in results for k, v in r["files"].items()}
    summary["files"] = contents.record(folder, contents.MIX, {"": ["K", "rgb"]},
                                       {**written, "manifest.parquet": contents.entry(manifest)})
    lock.confirm(folder, "partial", "plan.json")  # still this run's folder: else no mix.json
    folder.remove("partial")
    location.remove_temps(folder.fs, folder.path_of("triplets.zarr"))  # a killed earlier run's
    location.sync_tree(folder.fs, folder.path_of("triplets.zarr"))  # every shard durable before mix.json says so
    folder.write(json.dumps(summary, indent=1).encode(), "mix.json")
    return summary


def _space_needed(folder: Folder, plan: MixPlan, storage_options: dict) -> int:
    """The bytes the mix will write (each source frame's stored size scaled to the mix's pixels, three a row:
    the codecs differ by a few %), refused at once where the disk has less free (a local --out)."""
    per_frame = []
    for arr in plan.arrays:
        fs, root = location.fs_of(arr.url, storage_options)
        W, H = arr.size
        per_frame.append(fs.du(root) / max(arr.frames, 1) * plan.size[0] * plan.size[1] / (W * H))
    counts = np.bincount(plan.seq_id, minlength=len(plan.arrays))
    needs = int(3 * float(np.dot(counts, per_frame)))
    free = location.free_bytes(folder)
    if free is not None:
        have = folder.fs.du(folder.path_of("triplets.zarr")) if folder.exists("triplets.zarr") else 0
        if needs - have > free:
            raise location.MachineFault(folder.url, f"{location.FULL} for this mix: it needs about "
                                                    f"{needs / 1e6:.0f} MB, {free / 1e6:.1f} MB are free")
    return needs


def _tasks(folder: Folder, plan: MixPlan, S: int, lays: tuple[shards.Layout, shards.Layout], fp: str) -> list[MixShardTask]:
    refs = np.column_stack([plan.seq_id, plan.manifest[["prev", "center", "next"]].to_numpy(np.int64)]).astype(np.int64)
    tasks = []
    for s in range(math.ceil(len(plan.manifest) / S)):
        r = refs[s * S:(s + 1) * S]
        tasks.append(MixShardTask(folder.url, folder.options, s, s * S, r, plan.K[s * S:(s + 1) * S],
                               {int(i): plan.arrays[i] for i in np.unique(r[:, 0])}, plan.size, *lays, fp))
    return tasks


@contextlib.contextmanager
def planning_bar(desc: str, enabled: bool):
    """One progress bar over the tasks of every Dask computation the planning runs (it runs on the threaded
    scheduler, whose callbacks see each task): reading and checking big sources' tables takes a while."""
    from dask.callbacks import Callback

    with tqdm(total=0, desc=desc, unit="task", disable=not enabled, dynamic_ncols=True) as bar:
        class Tasks(Callback):
            def _start(self, dsk):
                bar.total += len(dsk)
                bar.refresh()

            def _posttask(self, key, result, dsk, state, worker_id):
                bar.update()

        with Tasks():
            yield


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


def _refuse_others(out: Folder) -> None:
    """Only a mix's own files at OUT; half a manifest.parquet or mix.json of a killed run is removed (the lock:
    no live writer's)."""
    for name in out.names():
        if durable.temp_of(name) in OUR_NAMES:
            out.remove(name)
    others = [name for name in out.names() if name not in OUR_NAMES]
    if others:
        raise ExistingOutput(out, f"holds other files ({', '.join(others[:5])}); a mix needs its own folder")


def _prepare_out(out: Folder, plan: MixPlan, S: int, fp: str, overwrite: bool
                 ) -> tuple[bool, tuple[shards.Layout, shards.Layout]]:
    """Create (or, resuming the same plan, keep) the output arrays. True when resuming; the rgb and K layouts."""
    _refuse_others(out)
    if out.exists("mix.json"):  # --overwrite on an object store (a local mix is replaced whole: swap.building)
        out.remove("mix.json")  # first, so an interrupted overwrite never looks complete
    M, (W, H) = len(plan.manifest), plan.size
    zkw = location.zarr_options(out.url, out.options)
    if out.exists("partial", "plan.json") and json.loads(out.read("partial", "plan.json")).get("fingerprint") == fp:
        try:
            group = zarr.open_group(out.url_of("triplets.zarr"), mode="r", **zkw)
            if tuple(group["rgb"].shape) == (M, 3, H, W, 3) and tuple(group["K"].shape) == (M, 3, 3):
                return True, (shards.layout(group["rgb"]), shards.chunk_layout(group["K"]))
        except (FileNotFoundError, KeyError, ValueError):
            pass
    for name in ("partial", "triplets.zarr", "manifest.parquet"):
        out.remove(name)
    out.makedirs("partial", "done")
    group = zarr.open_group(out.url_of("triplets.zarr"), mode="w", **zkw)
    rgb = group.create_array("rgb", shape=(M, 3, H, W, 3), dtype="uint8", chunks=(1, 3, H, W, 3),
                             shards=(S, 3, H, W, 3), compressors=shards.MIX_CODEC, fill_value=0,
                             attributes={"shard_triplets": S})
    K = group.create_array("K", shape=(M, 3, 3), dtype="float32", chunks=(S, 3, 3), fill_value=0,
                           compressors=shards.MIX_K_CODEC)
    out.write(json.dumps({"fingerprint": fp}).encode(), "partial", "plan.json")
    return False, (shards.layout(rgb), shards.chunk_layout(K))


def _summary(recipe: Recipe, plan: MixPlan, seed: int, split: str, S: int, results: list[dict], seconds: float,
             resumed: bool) -> dict:
    m = plan.manifest
    joined = {k: "sha256:" + sha("".join(r[k] for r in results).encode()) for k in ("rgb", "K")}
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
