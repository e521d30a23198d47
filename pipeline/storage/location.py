"""Where files live: local folders and fsspec URLs (s3://..., gs://...) alike, opened with storage options.

Every file a later step may take for complete is written whole or not at all on both: locally through
core/durable.py (unique temp, fsync, rename), on any other file system as one `pipe_file` (one PUT on an
object store, or a multipart upload, which also appears only when complete).

Bulk files (shards) are written whole too but synced behind the writer (`sync=False`): a background thread
fsyncs each one while the workers compute, instead of each worker waiting for the disk once per shard (on the
2-core VM that wait was 40-160 ms per 25 MB shard). Whoever then declares them complete (a sequence's partial
files, mix.json) first calls `sync_tree`, which costs little once the background thread has caught up.
"""
from __future__ import annotations

import json
import os
import queue
import re
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Iterable

import fsspec
from fsspec.implementations.local import LocalFileSystem

from ...core import durable
from ...core.errors import InputError

NAME = re.compile(r"[A-Za-z0-9._-]+")  # a DATA/<dataset>/ folder or a sequence group: never a path


def is_name(text) -> bool:
    """A dataset or sequence name as a recipe may give it: [A-Za-z0-9._-]+, never `.` or `..`."""
    return isinstance(text, str) and NAME.fullmatch(text) is not None and text not in (".", "..")


def json_object(raw: bytes, where: str) -> dict:
    """A JSON file's content that must be an object (ingest.json, mix.json): InputError naming `where` otherwise."""
    try:
        doc = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(where, f"not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise InputError(where, "not a JSON object")
    return doc


def join(url: str | os.PathLike, *parts: str) -> str:
    return "/".join([str(url).rstrip("/"), *parts])


def is_url(url: str | os.PathLike) -> bool:
    return "://" in str(url)


def local_path(url: str | os.PathLike) -> Path | None:
    """The local path of a plain path or a file:// URL; None for any other URL."""
    text = str(url)
    if text.startswith("file://"):
        return Path(text[len("file://"):])
    return None if is_url(text) else Path(text).expanduser()


def fs_of(url: str | os.PathLike, options: dict | None = None):
    """(file system, path on it) of a local path or URL; an unknown protocol is a MachineFault naming it."""
    text = str(url) if is_url(url) else os.path.expanduser(str(url))
    try:
        return fsspec.core.url_to_fs(text, **(options or {}))
    except ValueError as exc:
        raise fault_of(exc, text) or exc from None
    except ImportError as exc:  # a known protocol whose package is not installed (gcsfs, adlfs...)
        raise MachineFault(text, f"storage protocol {text.split('://')[0]!r} needs a package that is not installed "
                                 f"({' '.join(str(exc).split())[:160]})") from None


FULL = "no space left on the device"


class MachineFault(InputError):
    """A fault of the machine or the storage, not of the input: no space left, a read-only folder, an unknown
    storage protocol, no credentials. One line, exit code 2, as bad input is."""


def fault_of(exc: BaseException, where: str, needs: int | None = None) -> MachineFault | None:
    """The MachineFault an exception of the file system stands for (None: not one of those, keep it as it is).
    `needs`: the bytes the work was expected to write, said with a full disk."""
    import errno

    text = " ".join(str(exc).split())
    if isinstance(exc, OSError) and exc.filename:
        exc.filename = _real_name(str(exc.filename))
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        free = _free_bytes(exc.filename or where)
        need = f"needs about {needs / 1e6:.0f} MB, " if needs else ""
        shown = f"{free / 1e6:.1f} MB free" if free is not None else "free space unknown"
        return MachineFault(exc.filename or where, f"{FULL} ({need}{shown}); free some space and run the same "
                                                   "command again")
    if isinstance(exc, OSError) and exc.errno == errno.EROFS:
        return MachineFault(exc.filename or where, "is on a read-only file system: give an --out that can be written")
    if isinstance(exc, PermissionError):
        return MachineFault(exc.filename or where, "permission denied: give an --out this user may write")
    if isinstance(exc, ValueError) and text.startswith("Protocol not known: "):
        return MachineFault(where, f"unknown storage protocol {text.split(': ', 1)[1]!r} (fsspec knows file, s3, gcs, "
                                   "az, http and others; a local path needs none)")
    if type(exc).__name__ == "NoCredentialsError" or "Unable to locate credentials" in text:
        return MachineFault(where, "no credentials for this object store: set them (environment, config file) or "
                                   "pass --storage-options")
    return None


def _real_name(path: str) -> str:
    """The file a temp name (durable.temp_name, maybe of a temp) stands for: what the user knows."""
    folder, name = os.path.split(path)
    while durable.temp_of(name) is not None:
        name = durable.temp_of(name)
    return os.path.join(folder, name)


def _free_bytes(path: str) -> int | None:
    import shutil

    for candidate in (Path(path), *Path(path).parents):
        try:
            return shutil.disk_usage(candidate).free
        except OSError:
            continue
    return None


def free_bytes(folder: "Folder") -> int | None:
    """Free bytes on a local folder's file system (the nearest existing parent's); None on an object store."""
    return _free_bytes(folder.path) if folder.local else None


def is_local(fs) -> bool:
    return isinstance(fs, LocalFileSystem)


def zarr_options(url: str | os.PathLike, options: dict | None) -> dict:
    """Keyword arguments for zarr.open_*: Zarr refuses storage_options for a plain local path."""
    return {"storage_options": options or {}} if is_url(url) else {}


def write_whole(fs, path: str, data: bytes | Iterable[bytes], sync: bool = True) -> int:
    """Write `data` (bytes, or buffers to write one after another) at `path` so that no reader ever sees part
    of it; the bytes written. Locally the buffers are written as they come (a generator's are never all held at
    once). With sync=False (local files) the data reaches the disk behind the caller: call sync_tree before
    declaring the file complete."""
    if not is_local(fs):
        whole = data if isinstance(data, bytes) else b"".join(data)
        fs.pipe_file(path, whole)
        return len(whole)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if sync:
        whole = data if isinstance(data, bytes) else b"".join(data)
        durable.write_bytes(path, whole)
        return len(whole)
    tmp, n = durable.temp_name(path), 0
    try:
        with open(tmp, "wb") as f:
            for part in [data] if isinstance(data, bytes) else data:
                n += f.write(part)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _behind().put(path)
    return n


_BEHIND: dict[int, queue.Queue] = {}  # per process (a forked child starts its own thread)
_BEHIND_LOCK = threading.Lock()


def _behind() -> queue.Queue:
    pid = os.getpid()
    with _BEHIND_LOCK:
        if pid not in _BEHIND:
            _BEHIND[pid] = queue.Queue()
            threading.Thread(target=_sync_behind, args=(_BEHIND[pid],), name="fsync-behind", daemon=True).start()
        return _BEHIND[pid]


def _sync_behind(paths: queue.Queue) -> None:
    while True:
        path = paths.get()
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError:  # removed or replaced meanwhile: sync_tree covers whatever is there in the end
            continue
        try:
            os.fsync(fd)
            # Drop-behind: once on disk the pages are handed back, so the next shard is copied into pages the
            # kernel already holds. Growing the cache into untouched memory cost a third of a mix's CPU on the
            # VM (the host backs each new page on first touch); a mix's output is not read back soon anyway.
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        except OSError:
            pass
        finally:
            os.close(fd)


def sync_tree(fs, path: str) -> None:
    """Make every file under a local folder, and the folders, durable (object stores: nothing to do)."""
    if not is_local(fs) or not os.path.isdir(path):
        return
    files, folders = [], []
    for folder, _, names in os.walk(path):
        folders.append(folder)
        files += [os.path.join(folder, n) for n in names]
    with ThreadPoolExecutor(4) as pool:  # the disk takes several flushes at once
        list(pool.map(durable.fsync_file, files))
        list(pool.map(durable.fsync_dir, folders))


def names(fs, path: str) -> list[str]:
    """Names of the entries directly under `path` (fresh: an object store's listing cache is bypassed)."""
    if is_local(fs):
        return sorted(os.listdir(path)) if os.path.isdir(path) else []
    fs.invalidate_cache(path)
    try:
        return sorted(p.rstrip("/").rsplit("/", 1)[-1] for p in fs.ls(path, detail=False))
    except FileNotFoundError:
        return []


def remove(fs, path: str) -> None:
    """Remove a file or a folder (with what it holds) if it exists."""
    if is_local(fs):
        p = Path(path)
        if p.is_dir() and not p.is_symlink():
            import shutil

            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
        return
    fs.invalidate_cache(path)
    if fs.exists(path):
        fs.rm(path, recursive=True)
        fs.invalidate_cache(path)


_ZARR_TEMP = re.compile(r"\.[0-9a-f]{32}\.partial$")  # zarr.storage.LocalStore's temp names (name.<uuid>.partial)


def is_zarr_temp(name: str) -> bool:
    """A temp name of zarr.storage.LocalStore's writes (a killed write's leftover)."""
    return bool(_ZARR_TEMP.search(name))


def remove_temps(fs, path: str) -> int:
    """Remove temp files a killed writer left under a local folder (ours from durable.temp_name, and Zarr's);
    object stores have none. How many were removed."""
    if not is_local(fs) or not os.path.isdir(path):
        return 0
    removed = 0
    for folder, _, files in os.walk(path):
        for name in files:
            if durable.temp_of(name) is not None or _ZARR_TEMP.search(name):
                os.unlink(os.path.join(folder, name))
                removed += 1
    return removed


class Folder:
    """A folder on some file system (a local path or a URL) and the whole-file operations on what it holds."""

    def __init__(self, url: str | os.PathLike, options: dict | None = None):
        self.url = str(url) if is_url(url) else os.path.expanduser(str(url))
        self.options = options or {}
        self.fs, self.path = fs_of(self.url, self.options)
        self.local = is_local(self.fs)

    def __str__(self) -> str:
        return self.url

    def url_of(self, *parts: str) -> str:
        return join(self.url, *parts)

    def path_of(self, *parts: str) -> str:
        return join(self.path, *parts)

    def exists(self, *parts: str) -> bool:
        path = self.path_of(*parts)
        if not self.local:
            self.fs.invalidate_cache(path)
        return self.fs.exists(path)

    def is_file(self, *parts: str) -> bool:
        return self.exists(*parts) and self.fs.isfile(self.path_of(*parts))

    def names(self, *parts: str) -> list[str]:
        return names(self.fs, self.path_of(*parts))

    def read(self, *parts: str) -> bytes:
        return self.fs.cat_file(self.path_of(*parts))

    def write(self, data: bytes, *parts: str) -> None:
        write_whole(self.fs, self.path_of(*parts), data)

    def remove(self, *parts: str) -> None:
        remove(self.fs, self.path_of(*parts))

    def makedirs(self, *parts: str) -> None:
        """Create a folder (object stores have none to create)."""
        if self.local:
            os.makedirs(self.path_of(*parts), exist_ok=True)
