"""Dataset archives mounted as folders and read as they are published, never unpacked to disk.

Zip (also zips inside a zip, as 7-Scenes ships them), .tgz / .tar.gz and .tar, local or as fsspec URLs (s3://…,
https://… with range requests).

An archive given as an input is mounted as a folder whose name is the archive's with a colon after it:
`~/dl/2011_09_26_drive_0001_sync.zip` becomes the folder `~/dl/2011_09_26_drive_0001_sync.zip:`, so
`…_sync.zip:/2011_09_26/2011_09_26_drive_0001_sync/image_02/data/0000000042.png` is a member, every adapter's
path arithmetic works unchanged and every error names the archive and the member. A member that is itself an
archive is a folder the same way (`chess.zip:/chess/seq-01.zip:/frame-000000.color.png`).

Each process opens an archive once, on first use (Dask workers open their own); adapters/archive_formats.py
opens one and checks it.
"""
from __future__ import annotations

import atexit
import os
import re
import threading
from pathlib import Path

from ..core.errors import InputError
from .archive_formats import Archive, open_archive

SUFFIXES = (".zip", ".tgz", ".tar.gz", ".tar")
REMOTE_BLOCK, REMOTE_BLOCKS = 4 << 20, 16  # a remote archive's reads: 4 MiB ranges, at most 64 MiB kept
_MARK = re.compile(r"(?:\.zip|\.tgz|\.tar\.gz|\.tar):(?=/|$)", re.IGNORECASE)
_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]+):/+")  # pathlib folds `s3://b` to `s3:/b`


def is_archive_name(name: str) -> bool:
    return name.lower().endswith(SUFFIXES)


def mount(path: str | os.PathLike) -> Path:
    """An input path as a folder: an archive file (or URL) becomes its mount point (`x.zip:`), anything else
    is returned as it is."""
    text = str(path)
    if text.endswith(":") or not is_archive_name(text):
        return Path(path)
    if _SCHEME.match(text) or os.path.isfile(text):
        return Path(text + ":")
    return Path(path)


def split(path: str | os.PathLike) -> tuple[str, list[str]] | None:
    """(outermost archive's location, [member path in it, member path in the nested one, …]) of a path inside
    a mounted archive, the last entry "" for an archive's own top; None for a plain path."""
    text = str(path)
    if ":" not in text:  # the fast path: every plain file read passes here
        return None
    cuts = [m.end() for m in _MARK.finditer(text)]
    if not cuts:
        return None
    outer = text[:cuts[0] - 1]
    scheme = _SCHEME.match(outer)
    if scheme:
        outer = f"{scheme.group(1)}://{outer[scheme.end():]}"
    bounds = [*cuts, len(text) + 1]
    members = [text[a:b - 1].strip("/") for a, b in zip(bounds[:-1], bounds[1:])]
    return outer, members


def shown(path: str | os.PathLike) -> str:
    """A member path as messages print it: URLs with their `//` back."""
    parts = split(path)
    if parts is None:
        return str(path)
    return ":/".join([parts[0], *parts[1]]).rstrip("/")


# --- every process's open archives ---------------------------------------------------------------------

_OPEN: dict[str, Archive] = {}
_OPEN_LOCK = threading.Lock()
_OPEN_PID = os.getpid()  # a forked child opens its own: a file offset shared with the parent would race


def _outer(location: str) -> Archive:
    if _SCHEME.match(location) and not location.startswith("file://"):
        import fsspec

        fs, path = fsspec.core.url_to_fs(location)
        try:
            size = int(fs.size(path))
        except FileNotFoundError:
            raise InputError(location, "no such archive") from None
        except OSError as exc:
            raise InputError(location, f"cannot read the archive: {exc}") from None
        # fsspec's default cache keeps one range (s3fs: 50 MiB read ahead) and refetches on every backward seek,
        # and ingest reads members in frame order, not the archive's: an LRU of blocks fetches each block once
        return open_archive(location, lambda: fs.open(path, "rb", block_size=REMOTE_BLOCK, cache_type="blockcache",
                                                      cache_options={"maxblocks": REMOTE_BLOCKS}), size)
    if not os.path.isfile(location):
        raise InputError(location, "no such archive")
    return open_archive(location, lambda: open(location, "rb"), os.path.getsize(location))


def archive(location: str, members: list[str] = ()) -> Archive:
    """The archive at `location` (or the one nested in it at `members`), opened once per process."""
    global _OPEN_PID
    key = ":/".join([location, *members])
    with _OPEN_LOCK:
        if _OPEN_PID != os.getpid():
            _OPEN.clear()
            _OPEN_PID = os.getpid()
        found = _OPEN.get(key)
    if found is not None:
        return found
    opened = _outer(location) if not members else archive(location, list(members[:-1])).nested(members[-1])
    with _OPEN_LOCK:
        return _OPEN.setdefault(key, opened)


@atexit.register
def _close_all() -> None:
    """The open archives' handles, closed at exit (each process keeps its archives open while it runs)."""
    with _OPEN_LOCK:
        for arch in _OPEN.values():
            for handle in (getattr(arch, "zip", None), getattr(arch, "file", None), getattr(arch, "stream", None)):
                if handle is not None:
                    handle.close()
        _OPEN.clear()


def opened() -> dict[str, str]:
    """Location -> fingerprint of every archive this process opened (the outermost ones)."""
    with _OPEN_LOCK:
        return {k: a.fingerprint for k, a in _OPEN.items() if ":/" not in k.split("://", 1)[-1]}


def _resolve(path: str | os.PathLike) -> tuple[Archive, str] | None:
    """(innermost archive, member name) of a path inside mounted archives; None for a plain path."""
    parts = split(path)
    if parts is None:
        return None
    location, members = parts
    return archive(location, members[:-1]), members[-1]


def kind(path: str | os.PathLike) -> str | None:
    """"file", "folder" or None (nothing there) for a path inside a mounted archive; raises KeyError for a
    plain path."""
    found = _resolve(path)
    if found is None:
        raise KeyError(path)
    arch, name = found
    if name in arch.members:
        return "file"
    return "folder" if name in arch.folders else None


def children(path: str | os.PathLike) -> list[str]:
    """The names in a folder inside a mounted archive (a nested archive's mount point lists its top)."""
    found = _resolve(path)
    assert found is not None
    arch, name = found
    return sorted(arch.folders.get(name, ()))


def read(path: str | os.PathLike, limit: int) -> bytes:
    """A member's bytes, its size checked against `limit` first; a missing member reads as a missing file."""
    found = _resolve(path)
    assert found is not None
    arch, name = found
    if name not in arch.members:
        if name in arch.folders:
            raise InputError(shown(path), "is a folder, not a file")
        raise InputError(shown(path), "file is missing")
    return arch.read(name, limit)


def size(path: str | os.PathLike) -> int:
    found = _resolve(path)
    assert found is not None
    arch, name = found
    if name not in arch.members:
        raise InputError(shown(path), "file is missing")
    return arch.members[name].size
