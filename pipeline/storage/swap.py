"""--overwrite of a complete local output (a store, a mix) without losing it: the new one is built in a hidden
sibling `.<name>.new` and exchanged with the old in one step (renameat2 RENAME_EXCHANGE) once it is complete.

Until then the old output is untouched, so a bad input, a damaged frame or a kill leaves it as it was (and a rerun
with --overwrite resumes the sibling). Where the file system has no exchange, two renames via `.<name>.old`; a
kill between them is mended by `recover` at the next run. Object stores have no rename: there --overwrite still
removes the old output first (the caller's own path).
"""
from __future__ import annotations

import ctypes
import errno
import os
from contextlib import contextmanager
from typing import Iterator

from ...core import durable
from . import location, lock
from .location import Folder

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def sibling(folder: Folder, kind: str) -> Folder:
    """`.<name>.<kind>` beside `folder` (kind "new": the output being built; "old": the one moved aside)."""
    parent, name = os.path.split(folder.path.rstrip("/"))
    return Folder(os.path.join(parent, f".{name}.{kind}"), folder.options)


def recover(folder: Folder, complete: str) -> None:
    """Mend what a killed replacement left: an old output moved aside with no new one in place goes back; a
    sibling that holds `complete` (ingest.json, mix.json) is the output an exchange replaced: removed."""
    old, new = sibling(folder, "old"), sibling(folder, "new")
    if old.exists() and not folder.exists():
        os.rename(old.path, folder.path)
    for leftover in (old, new):
        if leftover.exists(complete):
            location.remove(leftover.fs, leftover.path)


def _exchange(a: str, b: str) -> bool:
    """Swap two paths atomically; False where the kernel or the file system cannot."""
    fn = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if fn is None:
        return False
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), a)


def publish(new: Folder, folder: Folder) -> None:
    """Put the complete output built at `new` in the place of `folder`'s, then remove the old one."""
    parent = os.path.dirname(folder.path.rstrip("/"))
    if _exchange(new.path, folder.path):
        durable.fsync_dir(parent)
        location.remove(new.fs, new.path)  # now the old output
        return
    old = sibling(folder, "old")
    os.rename(folder.path, old.path)
    os.rename(new.path, folder.path)
    durable.fsync_dir(parent)
    location.remove(old.fs, old.path)


@contextmanager
def building(folder: Folder, complete: str, overwrite: bool) -> Iterator[Folder]:
    """The folder a run writes into: `folder` itself, or, when --overwrite meets a complete local output, its
    `.new` sibling, which takes the place of the old output when the block ends without an error. The run's lock
    on `folder` covers the sibling (its `confirm` checks hold there too)."""
    if folder.local:
        recover(folder, complete)
    if not (overwrite and folder.local and folder.exists(complete)):
        yield folder
        return
    new = sibling(folder, "new")
    try:
        with lock.shared(folder, new):
            yield new
    except BaseException as exc:
        _drop_unless_useful(new, exc)
        raise
    publish(new, folder)


def _drop_unless_useful(new: Folder, exc: BaseException) -> None:
    """After a failed build: a sibling with nothing a rerun could keep (a refused input) goes, and after a full
    disk all of it (it must not hold the space the rerun needs); else it stays for the rerun to resume."""
    if not new.exists():
        return
    full = isinstance(exc, OSError) and exc.errno == errno.ENOSPC or \
        isinstance(exc, location.MachineFault) and location.FULL in exc.message
    kept = [p for p in new.fs.find(new.path) if not p.endswith("zarr.json")]
    if full or not kept:
        location.remove(new.fs, new.path)
