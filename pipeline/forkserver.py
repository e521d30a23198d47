"""The process's one forkserver, which a local Dask cluster's workers (cluster.py) and the stream's DataLoader
workers (stream/workers.py) are both forked from: started here alone, in one environment, and what it preloads
recorded.

multiprocessing keeps one forkserver per process and fixes its preload list and its environment when it
starts; a later `set_forkserver_preload` changes nothing. So the first caller's preload is the server's, and
a later caller's workers import what it lacks themselves, on first use (correct, only slower to start):
`preloaded()` says what the running server holds. Its environment is always ONE_THREAD (what Dask's nanny sets
for a worker process, and what a DataLoader worker is: one core), whoever starts it.
"""
from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.forkserver
import os
import threading
from typing import Callable, Iterator, Sequence

# What Dask's nanny sets before it starts a worker process (its pre-spawn environ): a worker is one core.
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}

_lock = threading.Lock()
_preload: tuple[str, ...] | None = None  # what the server preloads (or will, once its first worker starts)


def start(preload: Sequence[str], fork: Callable[[], bool] | None = None) -> multiprocessing.context.BaseContext:
    """multiprocessing's forkserver context, its server running: started now if it is not, by `fork()` where
    given and it returns True (the caller forked a server of its own, stream/workers.py), else as a fresh
    interpreter that imports `preload` first, with ONE_THREAD in its environment. Workers take this process's
    working directory and sys.path at their start, but the environment the server had at its own (later
    changes to os.environ here do not reach them; storage credentials travel in storage_options)."""
    global _preload
    context = multiprocessing.get_context("forkserver")
    with _lock:
        if _preload is None:
            if fork is None or not fork():
                context.set_forkserver_preload(list(preload))
                with _environment(ONE_THREAD):
                    multiprocessing.forkserver.ensure_running()
            _preload = tuple(preload)
    return context


def context(preload: Sequence[str]) -> multiprocessing.context.BaseContext:
    """The forkserver context, the server started by the first worker (benchmarks compare that with `start`),
    preloading `preload` if no server runs or was asked for yet."""
    global _preload
    with _lock:
        if _preload is None:
            multiprocessing.get_context("forkserver").set_forkserver_preload(list(preload))
            _preload = tuple(preload)
    return multiprocessing.get_context("forkserver")


def preloaded() -> tuple[str, ...] | None:
    """The modules the process's forkserver imported before its first fork; None while none was started."""
    return _preload


@contextlib.contextmanager
def _environment(changes: dict[str, str]) -> Iterator[None]:
    """os.environ with `changes` applied inside the block, as it was after it."""
    saved = {k: os.environ.get(k) for k in changes}
    os.environ.update(changes)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
