"""The dataset folder DATA/<dataset>/ as ingest owns it: what it wrote there (and only that) is removed, a
folder holding anything else is refused, and a finished run's bookkeeping is tidied away."""
from __future__ import annotations

import os
from pathlib import Path

from ...core import durable
from ..storage import location
from ...core.errors import InputError, UsageError
from ..storage.location import Folder


class StoreExistsError(UsageError, FileExistsError):
    """DATA/<dataset>/ already holds a complete store (and --overwrite was not given)."""


# What ingest writes at DATA/<dataset>/ (ingest.json.tmp and *.tmp are its temporaries): nothing else is removed.
OWNED = {"store.zarr", "frames.parquet", "triplets.parquet", "ingest.json", "ingest.json.tmp", "frames.tmp",
         "triplets.tmp", "partial", "preview.png", "motion.png"}


PARTIAL_SUFFIXES = (".frames.parquet", ".triplets.parquet", ".report.json", ".frames.tmp", ".triplets.tmp",
                    ".report.json.tmp", ".thumbs", ".shards")


def prepare_target(target: Folder, overwrite: bool, inputs: list[Path]) -> None:
    """Make `target` ready for an ingest, removing only what an ingest wrote there; refuse anything else."""
    _refuse_inputs_inside(target, inputs)
    _refuse_foreign(target)
    if target.exists("ingest.json") and not overwrite:
        tidy(target)  # what a run killed just after writing ingest.json left
        raise StoreExistsError(f"{target}: already holds a complete store; pass --overwrite to replace it")
    if overwrite and target.exists():
        if target.exists("ingest.json"):
            _refuse_foreign_inside(target)
            if target.local:
                return  # kept whole until the new store is complete, then replaced in one step (storage/swap.py)
            target.remove("ingest.json")  # an object store has no rename: first, so it never looks complete
        for name in target.names():
            if _owned(name):
                target.remove(name)
    target.makedirs()


def _owned(name: str) -> bool:
    return name in OWNED or durable.temp_of(name) in OWNED


def _owned_partial(name: str) -> bool:
    return name.endswith(PARTIAL_SUFFIXES) or (durable.temp_of(name) or "").endswith(PARTIAL_SUFFIXES)


def _refuse_inputs_inside(target: Folder, inputs: list[Path]) -> None:
    where = location.local_path(target.url)
    if where is None:  # an object store holds no input folder
        return
    where = where.resolve()
    for path in inputs:
        if path.resolve().is_relative_to(where):
            raise UsageError(f"{path}: input lies inside the output folder {target}; give another --out")


def _refuse_foreign(target: Folder) -> None:
    """A file ingest did not write, at the target or in its partial/, is the user's: stop rather than touch it."""
    if not target.exists():
        return
    if target.local and not os.path.isdir(target.path):
        raise UsageError(f"{target}: exists and is not a folder")
    foreign = [name for name in target.names() if not _owned(name)]
    foreign += [f"partial/{name}" for name in target.names("partial") if not _owned_partial(name)]
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise UsageError(f"{target}: holds {shown}, which ingest did not write; move it away or give another --out")


def _refuse_foreign_inside(target: Folder) -> None:
    """At every depth: a file under store.zarr/ that the complete store's record (ingest.json `files`) does not
    name, and that is no temp of a killed writer, is not ingest's to delete."""
    from ..storage import contents

    try:
        files = contents.recorded(location.json_object(target.read("ingest.json"), target.url_of("ingest.json")),
                                  target.url_of("ingest.json"))
    except InputError:
        files = None
    if files is None or not target.exists("store.zarr"):
        return  # a store from before the record: store.zarr as a whole is ingest's
    root = target.fs._strip_protocol(target.path_of("store.zarr")).rstrip("/")
    foreign = [p[len(root) + 1:] for p in sorted(target.fs.find(root))
               if f"store.zarr/{p[len(root) + 1:]}" not in files and durable.temp_of(p.rsplit("/", 1)[-1]) is None
               and not location.is_zarr_temp(p)]
    if foreign:
        shown = ", ".join(f"store.zarr/{f}" for f in foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise UsageError(f"{target}: holds {shown}, which ingest did not write; move it away before --overwrite")


def _remove_partial(target: Folder) -> None:
    """partial/ holds only what ingest wrote (checked at the start): remove those, and the folder once empty."""
    for name in target.names("partial"):
        if _owned_partial(name):
            target.remove("partial", name)
    if not target.names("partial"):
        target.remove("partial")


def _remove_temps(target: Folder) -> None:
    """Temp files of a killed earlier run (at the top, in store.zarr): ours or Zarr's, never a user's."""
    for name in target.names():
        if durable.temp_of(name) in OWNED or (name.endswith(".tmp") and name in OWNED):
            target.remove(name)
    location.remove_temps(target.fs, target.path_of("store.zarr"))


def tidy(target: Folder) -> None:
    """Remove ingest's bookkeeping and a killed run's temps from a complete store."""
    _remove_partial(target)
    _remove_temps(target)
    if target.local:
        durable.fsync_dir(target.path)


def sync_store_root(target: Folder) -> None:
    """store.zarr's own zarr.json (Zarr wrote it, unsynced) and the folders' entries, before ingest.json."""
    if not target.local:
        return
    durable.fsync_file(target.path_of("store.zarr", "zarr.json"))
    durable.fsync_dir(target.path_of("store.zarr"))
    durable.fsync_dir(target.path)
