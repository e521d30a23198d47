"""The files a store or a mix consists of, and the one record of them (docs/FORMAT.md, "Files").

ingest.json and mix.json hold `files`: the size and sha256 of every file of the store or mix (each Parquet
table, each zarr.json, every shard or chunk file), keyed by its path in the folder. This module is the only
place that says which files those are, records them and checks a folder against the record: `verify` checks
every byte; the mix (its sources) and the stream (its mix) check the small files when they open them (tables
and metadata: a flipped bit there changes what is trained, and no CRC covers them), the shards' own CRC32C
covering the rest as they are read.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Iterable, Iterator

from . import location
from ...core.errors import InputError
from .location import Folder


@dataclass(frozen=True)
class Kind:
    """A kind of folder: its record, its arrays' Zarr group and tables, and the names it may hold besides."""
    name: str  # "store" | "mix"
    record: str
    arrays: str
    tables: tuple[str, ...]
    besides: frozenset[str]  # not part of it, not extra either (written by `inspect`)


STORE = Kind("store", "ingest.json", "store.zarr", ("frames.parquet", "triplets.parquet"),
             frozenset({"preview.png", "motion.png"}))
MIX = Kind("mix", "mix.json", "triplets.zarr", ("manifest.parquet",), frozenset())


def entry(data: bytes) -> dict:
    """What the record holds of one file."""
    return {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}


class Hashed:
    """The buffers of a file as they are written (location.write_whole takes them one after another), hashed on
    the way: a shard's record costs no second read."""

    def __init__(self, parts: Iterable[bytes]):
        self.parts, self.sha, self.size = parts, hashlib.sha256(), 0

    def __iter__(self) -> Iterator[bytes]:
        for part in self.parts:
            self.sha.update(part)
            self.size += memoryview(part).nbytes
            yield part

    def entry(self) -> dict:
        return {"size": self.size, "sha256": self.sha.hexdigest()}


def metadata(kind: Kind, groups: dict[str, list[str]]) -> list[str]:
    """The zarr.json documents of `kind`'s arrays folder holding `groups` (group path "" for the root -> names
    of its arrays), paths in the folder."""
    docs = [f"{kind.arrays}/zarr.json"]
    for group, arrays in sorted(groups.items()):
        base = f"{kind.arrays}/{group}" if group else kind.arrays
        docs += [f"{base}/zarr.json"] if group else []
        docs += [f"{base}/{a}/zarr.json" for a in sorted(arrays)]
    return docs


def record(folder: Folder, kind: Kind, groups: dict[str, list[str]], written: dict[str, dict]) -> dict[str, dict]:
    """The `files` record: `written` (the shard files, hashed as they were written; any table already hashed)
    and the tables and zarr.json documents not in it, read back here (small files, one batch of reads)."""
    todo = [p for p in [*kind.tables, *metadata(kind, groups)] if p not in written]
    blobs = _cat(folder, todo)
    out = dict(written)
    for rel in todo:
        if not isinstance(blobs.get(rel), bytes):
            raise InputError(folder.url_of(rel), "cannot be read back to record its checksum")
        out[rel] = entry(blobs[rel])
    return dict(sorted(out.items()))


def _cat(folder: Folder, rels: list[str]) -> dict[str, object]:
    """rel -> bytes (or the exception) for each file, in one fsspec `cat` (concurrent on object stores)."""
    if not rels:
        return {}
    paths = {folder.fs._strip_protocol(folder.path_of(r)): r for r in rels}
    blobs = folder.fs.cat(list(paths), on_error="return")
    return {r: blobs.get(p) for p, r in paths.items()}


def small(rel: str) -> bool:
    """A table or a metadata document: checked whenever the folder is opened."""
    return "/" not in rel or rel.endswith("zarr.json")


@dataclass
class Findings:
    problems: list[str] = field(default_factory=list)  # damaged, missing, changed, or extra inside the arrays
    notes: list[str] = field(default_factory=list)  # extra files beside the arrays: named, not fatal
    files: int = 0
    bytes: int = 0


def recorded(info: dict, where: str) -> dict[str, dict] | None:
    """The `files` record of an ingest.json / mix.json; None for one written before files were recorded."""
    files = info.get("files")
    if files is None:
        return None
    ok = isinstance(files, dict) and all(
        isinstance(k, str) and isinstance(v, dict) and type(v.get("size")) is int and isinstance(v.get("sha256"), str)
        and ".." not in k.split("/") and not k.startswith("/") for k, v in files.items())
    if not ok:
        raise InputError(where, "files is not a record of {path: {size, sha256}} within the folder")
    return files


def check(folder: Folder, kind: Kind, files: dict[str, dict], deep: bool, named: Iterable[str] = (),
          progress=None) -> Findings:
    """Each recorded file (deep: every one; else the small ones) against its size and sha256, and the folder's
    files against the record. Files in `named` (already reported by the caller) are not reported again."""
    out, skip = Findings(), tuple(named)
    rels = [r for r in files if (deep or small(r))]
    smalls = _cat(folder, [r for r in rels if small(r)])
    for rel in rels:
        url = folder.url_of(rel)
        if any(url == n or url.startswith(n + "/") for n in skip):
            continue
        data = smalls.get(rel) if small(rel) else _read(folder, rel)
        if isinstance(data, FileNotFoundError) or data is None:
            out.problems.append(f"{url}: missing ({kind.record} records it)")
            continue
        if not isinstance(data, bytes):
            out.problems.append(f"{url}: cannot be read ({type(data).__name__}: {' '.join(str(data).split())})")
            continue
        out.files, out.bytes = out.files + 1, out.bytes + len(data)
        if progress is not None:
            progress(len(data))
        got, want = entry(data), files[rel]
        if got != {"size": want["size"], "sha256": want["sha256"]}:
            out.problems.append(f"{url}: changed: {got['size']} bytes, sha256 {got['sha256'][:16]}..., where "
                                f"{kind.record} records {want['size']} bytes, sha256 {want['sha256'][:16]}...")
    if deep:
        _extras(folder, kind, files, out)
    return out


def _read(folder: Folder, rel: str):
    try:
        return folder.read(rel)
    except (OSError, ValueError) as exc:
        return exc


def _extras(folder: Folder, kind: Kind, files: dict[str, dict], out: Findings) -> None:
    """Extra files: inside the arrays a problem (a reader may take them for data); beside them a note."""
    root = folder.fs._strip_protocol(folder.path_of(kind.arrays)).rstrip("/")
    found = folder.fs.find(root) if folder.exists(kind.arrays) else []
    strip = len(root) + 1
    for path in sorted(found):
        rel = f"{kind.arrays}/{path[strip:]}"
        if rel not in files:
            out.problems.append(f"{folder.url_of(rel)}: extra file ({kind.record} does not record it)")
    top = {r.split("/", 1)[0] for r in files}
    for name in folder.names():
        if name not in top and name != kind.record and name not in kind.besides:
            out.notes.append(f"{folder.url_of(name)}: extra file (not part of the {kind.name}; left as it is)")


def require(folder: Folder, kind: Kind, info: dict) -> None:
    """At open (the mix for each source, the stream for its mix): the small files as recorded, else InputError
    naming the first that is not. A folder written before files were recorded is not checked."""
    files = recorded(info, folder.url_of(kind.record))
    if files is None:
        return
    found = check(folder, kind, files, deep=False)
    if found.problems:
        more = f" (and {len(found.problems) - 1} more)" if len(found.problems) > 1 else ""
        url, why = found.problems[0].split(": ", 1)
        raise InputError(url, f"{why}{more}; `simvodis-data verify {folder.url}` lists every damaged file")
