"""DataLoader workers that live across epochs (docs/STREAM.md, "Workers that live across epochs").

A persistent DataLoader worker keeps the copy of the dataset it was started with, so it cannot see the trainer's
`set_epoch` / `load_state_dict`. The handshake is two integers in shared memory, (epoch, start), that the
trainer's copy writes and every worker copy reads when it begins an iteration: the DataLoader's own resume
message (sent on each new `iter(loader)`, after the trainer's calls) orders the two, so a worker always starts
the epoch the trainer set, from the position the trainer loaded, and keeps its open store, its imports and its
K cache.

The workers are forked from a forkserver (`worker_context`): a worker starts without importing anything and
shares the server's pages. Where the caller can promise that nothing it did so far must not reach a worker (one
thread, no store opened, no cv2 call: `simvodis-data train` right after its imports), the server is a fork of
the caller itself, so torch's memory is shared with the trainer as with the DataLoader's own fork, and nothing is
imported twice; otherwise it is a fresh interpreter that imports torch, cv2, zarr and the stream once, never
opens a store and never runs cv2, so it is safe where `fork` from the trainer is not (this module imports no
torch, so that the caller can start such a server before its own imports and overlap the two).
"""
from __future__ import annotations

import importlib
import multiprocessing
import os
import signal
import socket
import sys
import threading
from typing import TYPE_CHECKING, Any

from .. import forkserver as process_forkserver

if TYPE_CHECKING:
    import torch

# what the forkserver imports before it forks the first worker
PRELOAD = ["torch", "cv2", "zarr", "simvodis_data.pipeline.stream.loader"]


def worker_context(fork_here: bool = False) -> multiprocessing.context.BaseContext:
    """The context `TripletStream.loader()` starts its workers with: multiprocessing's forkserver, started now if it
    is not running yet; spawn where the platform has none.

    fork_here: the server is a fork of this process (its modules and their memory shared with the workers),
    which the caller may ask for only while nothing it did must reach a worker: no store opened, no cv2 call, no
    event loop or pool started. It is refused (a fresh interpreter preloading PRELOAD instead) when another
    Python thread runs or this Python's forkserver is not the one `_fork_server` knows."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    return process_forkserver.start(PRELOAD, _fork_server if fork_here else None)


def cpython_forkserver() -> object | None:
    """CPython's own ForkServer object, whose private fields `_fork_server` reads and sets, where this Python's
    layout is the one known here (3.11-3.12); None elsewhere, and then the server is a fresh interpreter. The one
    place that looks at CPython's forkserver internals (docs/STREAM.md says what the next releases change)."""
    from multiprocessing import forkserver as cpython

    server = getattr(cpython, "_forkserver", None)
    fields = ("_lock", "_forkserver_pid", "_forkserver_address", "_forkserver_alive_fd")
    known = sys.version_info[:2] in ((3, 11), (3, 12)) and all(hasattr(server, a) for a in fields)
    return server if known and callable(getattr(cpython, "main", None)) else None


def _fork_server() -> bool:
    """Start multiprocessing's forkserver as a fork of this process; False where it cannot be done safely.

    CPython starts its forkserver by executing a fresh interpreter and has no option to fork it instead, so this
    sets up the same listener and "alive" pipe as `ForkServer.ensure_running` (on the layout `cpython_forkserver`
    checks) and runs the server's own loop (`forkserver.main`) in the forked child."""
    from multiprocessing import connection, resource_tracker

    server: Any = cpython_forkserver()
    if server is None:
        return False
    for name in PRELOAD:  # what the workers use, imported once, here, for both sides of the fork
        importlib.import_module(name)
    if threading.active_count() != 1:
        return False
    with server._lock:
        if server._forkserver_pid is not None:
            return False  # one runs already: keep it
        resource_tracker.ensure_running()  # before the fork, so that the workers share the caller's tracker
        address = connection.arbitrary_address("AF_UNIX")
        with socket.socket(socket.AF_UNIX) as listener:
            listener.bind(address)
            os.chmod(address, 0o600)
            listener.listen()
            alive_r, alive_w = os.pipe()
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                _serve(listener.fileno(), alive_r, alive_w)
            os.close(alive_r)
        server._forkserver_address, server._forkserver_alive_fd, server._forkserver_pid = address, alive_w, pid
    return True


def _serve(listener_fd: int, alive_r: int, alive_w: int) -> None:
    """The forked server's life: the caller's Python signal handlers off (a worker must not run the trainer's
    SIGTERM handler), the forkserver loop until the caller is gone, then out without the caller's atexit work."""
    from multiprocessing import forkserver

    try:
        os.close(alive_w)
        for sig in signal.valid_signals():
            if callable(signal.getsignal(sig)) and sig != signal.SIGINT:
                signal.signal(sig, signal.SIG_DFL)
        forkserver.main(listener_fd, alive_r, [])
    finally:
        os._exit(0)


class Detached:
    """A DataLoader worker's first act (then the caller's worker_init_fn): let go of the forkserver's liveness pipe.

    CPython hands every process its forkserver forks a copy of the write end of the pipe by which the server
    learns that its client died. A worker holding one keeps the server alive after a kill -9 of the trainer, and
    the worker's own watchdog waits for its parent, the server: each waits for the other, for ever, with the
    resource tracker and its semaphores. Closed here, the server sees the trainer's death, exits, and the
    workers follow within torch's status interval (5 s)."""

    def __init__(self, init=None):
        self.init = init

    def __call__(self, worker_id: int) -> None:
        from multiprocessing import forkserver

        server = getattr(forkserver, "_forkserver", None)
        fd = getattr(server, "_forkserver_alive_fd", None)
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass
            server._forkserver_alive_fd = None  # a worker never starts processes through the server itself
        if self.init is not None:
            self.init(worker_id)


class EpochHandshake:
    """(epoch, start) in a shared-memory tensor: it travels to spawned and forked workers as the same pages."""

    def __init__(self) -> None:
        import torch

        self._t = torch.zeros(2, dtype=torch.int64).share_memory_()

    def publish(self, epoch: int, start: int) -> None:
        self._t[0], self._t[1] = epoch, start

    def read(self) -> tuple[int, int]:
        epoch, start = self._t.tolist()
        return int(epoch), int(start)


def loader_key(num_workers: int, kwargs: dict) -> str:
    """Equal for equal DataLoader arguments (the same callables and contexts by identity), so that a trainer
    calling `stream.loader(...)` every epoch gets the DataLoader whose workers are already running."""
    return repr((num_workers, sorted((k, v if isinstance(v, (int, float, str, bool, type(None))) else id(v))
                                     for k, v in kwargs.items())))


def shutdown(loader: torch.utils.data.DataLoader | None) -> None:
    """Stop a DataLoader's persistent workers now rather than when the garbage collector finds them."""
    it = getattr(loader, "_iterator", None)
    if it is not None and hasattr(it, "_shutdown_workers"):
        it._shutdown_workers()
        loader._iterator = None
