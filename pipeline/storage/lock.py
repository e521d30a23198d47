"""One writer per output: an exclusive lock beside each folder a run writes (ingest's DATA/<dataset>, mix's --out).

The lock is a JSON file `<folder>.lock` (docs/FORMAT.md, "Lock file"): pid, host, start time, run id. It sits
beside the folder, not in it, so the folder's own "only what we wrote" checks never see it and it can exist
before the folder does. A second run stops at once naming the holder; the lock of a dead process on this host
is taken over with a one-line warning; the lock is removed when the run ends, also on an error or Ctrl-C
(SIGTERM is turned into SystemExit meanwhile, so it unwinds the same way). Before a run declares its output
complete (ingest.json, mix.json) it calls `confirm`: the lock (and the plan's run id) must still be its own.
"""
from __future__ import annotations

import datetime
import functools
import inspect
import json
import os
import signal
import socket
import sys
import threading
import time
import uuid
from contextlib import contextmanager
from typing import Callable, Iterator

from ...core import durable
from . import location
from ...core.errors import InputError
from .location import Folder

_HELD: dict[str, "Held"] = {}  # folder url -> this process's lock on it
LEASE_SETTLE_S = 0.5  # object stores: wait this long before reading a new lease back (see _take_lease)


class Locked(InputError):
    """Another run holds the output's lock (or took it over while this run was writing)."""


class Held:
    """This process's lock on one folder."""

    def __init__(self, folder: Folder, path: str, run_id: str, record: dict):
        self.folder, self.path, self.run_id, self.record = folder, path, run_id, record


def lock_path(folder: Folder) -> str:
    """`<folder>.lock`, on the folder's file system."""
    return folder.path.rstrip("/") + ".lock"


def _process_start(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (Linux): tells a live holder from a reused pid."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[19].decode()
    except (OSError, IndexError):
        return None


def _record(run_id: str, what: str) -> dict:
    now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    return {"pid": os.getpid(), "host": socket.gethostname(), "since": now, "run_id": run_id, "command": what,
            "pid_start": _process_start(os.getpid())}


def _holder(record: dict) -> str:
    return (f"held by {record.get('command', 'a run')} pid {record.get('pid')} on {record.get('host')} "
            f"since {record.get('since')} (run {record.get('run_id')})")


def _alive(record: dict) -> bool:
    """False only when the holder surely is gone: same host, and its pid is dead or now another process."""
    if record.get("host") != socket.gethostname() or not isinstance(record.get("pid"), int):
        return True
    if not durable.pid_alive(record["pid"]):
        return False
    started = _process_start(record["pid"])
    return record.get("pid_start") is None or started is None or started == record["pid_start"]


def _read(folder: Folder, path: str) -> dict | None:
    """The lock record at `path`; None when there is none; {} when it cannot be read (treated as held)."""
    try:
        raw = folder.fs.cat_file(path)
    except FileNotFoundError:
        return None
    except IsADirectoryError:
        raise Locked(path, "is a folder where the lock file goes: move it away") from None
    try:
        record = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return record if isinstance(record, dict) else {}


def _create_local(path: str, data: bytes) -> bool:
    """Create `path` holding `data` if it does not exist, atomically: the record is written to a temp file and
    hard-linked into place (link fails if the name exists, as O_CREAT|O_EXCL does, and a reader never sees a
    half-written lock). File systems without hard links get O_CREAT|O_EXCL itself. False if it exists."""
    tmp = durable.temp_name(path)
    durable.write_bytes(tmp, data)
    try:
        os.link(tmp, path)
    except FileExistsError:
        return False
    except OSError:
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    finally:
        os.unlink(tmp)
    durable.fsync_dir(os.path.dirname(path))
    return True


def _take_lease(folder: Folder, path: str, data: bytes, run_id: str) -> bool:
    """Object stores: write the lease with exclusive create where the file system has it, then read it back.

    Race window: on a store without exclusive create, two runs that both find no lease both write one; the
    later write wins. Each reads the lease back after LEASE_SETTLE_S and the one that finds the other's run id
    stops, but a run that reads back before the other's write lands goes on too; `confirm` catches that run
    before it writes its ingest.json / mix.json (the lease then holds the other's id), not before."""
    try:
        with folder.fs.open(path, "xb") as f:
            f.write(data)
    except FileExistsError:
        return False
    except (ValueError, NotImplementedError, TypeError):  # no exclusive create here: plain PUT, then read back
        if folder.fs.exists(path):
            return False
        folder.fs.pipe_file(path, data)
    time.sleep(LEASE_SETTLE_S)
    folder.fs.invalidate_cache(path)
    return (_read(folder, path) or {}).get("run_id") == run_id


def acquire(folder: Folder, what: str) -> Held:
    """Take the lock of `folder` for a run of `what` (e.g. "mix"); Locked naming the holder if another run has it."""
    path = lock_path(folder)
    run_id = uuid.uuid4().hex
    record = _record(run_id, what)
    data = json.dumps(record).encode()
    if folder.local:
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    for _ in range(3):  # a stale lock taken away between our attempts: try again
        created = _create_local(path, data) if folder.local else _take_lease(folder, path, data, run_id)
        if created:
            return Held(folder, path, run_id, record)
        other = _read(folder, path)
        if other is None:
            continue
        if other and not _alive(other):
            if _take_over(folder, path, other):
                print(f"warning: {path}: took over the stale lock of {other.get('command', 'a run')} pid "
                      f"{other.get('pid')} on {other.get('host')} (since {other.get('since')}), which is no longer "
                      "running", file=sys.stderr)
            continue
        held = _holder(other) if other else "held by another run (its lock file is being written or unreadable)"
        raise Locked(path, f"{folder} is {held}; wait for it to finish, or remove this file if that run is gone")
    raise Locked(path, f"{folder}: could not take the lock (other runs keep taking it)")


def _take_over(folder: Folder, path: str, stale: dict) -> bool:
    """Remove a dead run's lock, unless another run replaced it meanwhile (moved aside, checked, put back)."""
    if not folder.local:
        folder.fs.rm(path)
        return True
    aside = str(durable.temp_name(path))
    try:
        os.rename(path, aside)
    except FileNotFoundError:
        return False  # another run took it over first
    moved = _read(folder, aside) or {}
    if moved.get("run_id") != stale.get("run_id"):  # a live run's lock, taken in between: give it back
        try:
            os.link(aside, path)
        except FileExistsError:
            pass
        os.unlink(aside)
        return False
    os.unlink(aside)
    return True


def release(held: Held) -> None:
    """Remove the lock if it is still this run's (a run that lost it leaves the new holder's alone)."""
    if (_read(held.folder, held.path) or {}).get("run_id") == held.run_id:
        held.folder.fs.rm(held.path)


def confirm(folder: Folder, *plan: str) -> None:
    """Before declaring `folder` complete: the lock still holds this run's id, and so does the JSON file at
    `plan` (relative to the folder) when given. Locked (nothing written) otherwise."""
    held = _HELD.get(folder.url)
    if held is None:
        return  # not run under `exclusive` (a library caller that locks itself)
    found = _read(folder, held.path)
    if found is None or found.get("run_id") != held.run_id:
        who = _holder(found) if found else "gone"
        raise Locked(held.path, f"this run ({held.run_id}) lost the lock of {folder} (now {who}); "
                                "its output was not declared complete")
    if plan and folder.exists(*plan):
        run = (_read(folder, folder.path_of(*plan)) or {}).get("run_id")
        if run != held.run_id:
            raise Locked(folder.url_of(*plan), f"was written by run {run}, not this run ({held.run_id}): another "
                                               "run wrote into this folder; its output was not declared complete")


def run_id(folder: Folder) -> str | None:
    """The id of this process's run on `folder` (for markers a run writes), or None when it holds no lock there."""
    held = _HELD.get(folder.url)
    return None if held is None else held.run_id


def stamp(folder: Folder, *plan: str) -> None:
    """Write this run's id into the JSON file at `plan` (the run's plan): `confirm` checks it."""
    held = _HELD.get(folder.url)
    if held is None:
        return
    doc = _read(folder, folder.path_of(*plan)) or {}
    folder.write(json.dumps({**doc, "run_id": held.run_id}).encode(), *plan)


@contextmanager
def hold(folder: Folder, what: str) -> Iterator[Held]:
    """The lock of `folder` for the duration of the block (released on any exit, Ctrl-C and SIGTERM included)."""
    held = acquire(folder, what)
    _HELD[folder.url] = held
    previous = _sigterm_as_exit()
    try:
        yield held
    finally:
        _HELD.pop(folder.url, None)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        release(held)


@contextmanager
def shared(folder: Folder, other: Folder) -> Iterator[None]:
    """For the block, this run's lock on `folder` also stands for `other` (a sibling it builds the output in,
    pipeline/storage/swap.py): `confirm`, `stamp` and `run_id` on `other` see the same lock."""
    held = _HELD.get(folder.url)
    if held is not None:
        _HELD[other.url] = held
    try:
        yield
    finally:
        if held is not None:
            _HELD.pop(other.url, None)


def _sigterm_as_exit():
    """In the main thread, make SIGTERM unwind the stack (so `finally` releases the lock); the old handler."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def unwind(signum, frame):
        raise SystemExit(128 + signum)

    return signal.signal(signal.SIGTERM, unwind)


def exclusive(what: str, target: Callable[[dict], Folder]) -> Callable:
    """Decorator: run the function holding the lock of the folder `target(arguments by name)` names. A fault of
    the machine (a full disk, a read-only folder, no credentials) is one line naming it; after a full disk a
    folder this run created is removed, so nothing of it fills the disk (a rerun starts clean)."""

    def wrap(fn: Callable) -> Callable:
        sig = inspect.signature(fn)

        @functools.wraps(fn)
        def locked(*args, **kwargs):
            bound = sig.bind(*args, **kwargs)
            bound.apply_defaults()
            folder = target(bound.arguments)
            existed = parent_existed = True  # until known: nothing is removed that may hold another's files
            try:
                existed = folder.exists()
                parent_existed = not folder.local or os.path.isdir(os.path.dirname(folder.path.rstrip("/")) or ".")
                with hold(folder, what):
                    return fn(*args, **kwargs)
            except Exception as exc:  # OSError, or an object store's own (botocore's NoCredentialsError)
                fault = exc if isinstance(exc, location.MachineFault) else \
                    None if isinstance(exc, InputError) else location.fault_of(exc, folder.url)
                if fault is None:
                    raise
                if location.FULL in fault.message and folder.local and not existed:
                    location.remove(folder.fs, folder.path)
                    parent = os.path.dirname(folder.path.rstrip("/"))
                    if parent and os.path.isdir(parent) and not os.listdir(parent) and not parent_existed:
                        os.rmdir(parent)  # the DATA folder this run made for its store
                raise fault from None

        return locked

    return wrap
