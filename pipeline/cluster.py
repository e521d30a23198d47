"""Where work runs: threads in this process, a local Dask cluster, or an existing Dask scheduler.

The same task functions run unchanged on all three; `run_tasks` drives them with one progress bar.
"""
from __future__ import annotations

import contextlib
import ctypes
import logging
import threading
from concurrent.futures import ThreadPoolExecutor, as_completed
from . import forkserver
from typing import Callable, Iterator, Sequence

from tqdm import tqdm


def scheduler_mode(scheduler: str | None, workers: int, many: bool) -> str:
    """The one default rule (README, "Where work runs"): without --scheduler, a job of many independent tasks
    (an ingest of several sequences, every mix) runs on a local cluster of `workers` processes when workers > 1;
    anything else on threads in this process. A given scheduler is used as given."""
    return scheduler or ("processes" if many and workers > 1 else "threads")


@contextlib.contextmanager
def dask_client(scheduler: str | None, workers: int, many: bool = False,
                preload: Sequence[str] = ()) -> Iterator[object]:
    """The scheduler_mode's client: a distributed.Client, or None for the in-process thread pool.

    preload: the modules the tasks need, imported once for all of a local cluster's worker processes."""
    mode = scheduler_mode(scheduler, workers, many)
    if mode == "threads":
        yield None
        return
    if mode == "processes":
        # the server the workers fork from, importing the tasks' modules (and Dask) once, before this process
        # imports distributed and starts the scheduler, so that those overlap its imports
        forkserver.start(["distributed", *preload])
    import dask
    from distributed import Client, LocalCluster

    # Not the default scheduler: only the tasks handed to run_tasks go to the cluster (planning stays local).
    if mode == "processes":
        # Worker processes are forked from one server that imported the tasks' modules once (pipeline/forkserver.py),
        # and keep freed frame buffers as this process does (keep_freed_memory). Dask's own housekeeping runs
        # less often: at its defaults it costs an idle cluster a tenth of a core (benchmarks/RESULTS.md,
        # "Figures behind the code's settings"). Nor do the workers sample their own stacks
        # for the dashboard's profile, which no one reads. No dashboard; the scheduler's HTTP server (health
        # routes) listens on a free local port, not Dask's 8787, which a second cluster finds taken (3 lines).
        with dask.config.set({"distributed.worker.multiprocessing-method": "forkserver",
                              "distributed.admin.tick.interval": "1s",
                              "distributed.admin.system-monitor.interval": "5s",
                              "distributed.worker.memory.monitor-interval": "1s",
                              "distributed.worker.profile.enabled": False}), \
                LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                             scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                             silence_logs=logging.CRITICAL) as cluster, Client(cluster, set_as_default=False) as client:
            client.run(_one_core)
            yield client
    else:
        with Client(mode, set_as_default=False) as client:
            yield client


@contextlib.contextmanager
def dask_client_soon(scheduler: str | None, workers: int, many: bool = False,
                     preload: Sequence[str] = ()) -> Iterator[Callable[[], object]]:
    """dask_client, started in a background thread while the caller goes on: yields a function that waits for
    the client (None for threads) and returns it. A local cluster's start (seconds: benchmarks/RESULTS.md) then
    overlaps the caller's own work (the mix's planning) instead of preceding it."""
    if scheduler_mode(scheduler, workers, many) == "threads":
        yield lambda: None
        return
    box, ready, done = {}, threading.Event(), threading.Event()

    def hold() -> None:
        try:
            with dask_client(scheduler, workers, many, preload) as client:
                box["client"] = client
                ready.set()
                done.wait()
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            box.setdefault("error", exc)
            ready.set()

    thread = threading.Thread(target=hold, name="dask-client", daemon=True)
    thread.start()

    def client():
        ready.wait()
        if "error" in box:
            raise box["error"]
        return box["client"]

    try:
        yield client
    finally:
        done.set()
        thread.join()


def run_tasks(client, fn: Callable, args: Sequence[tuple], weights: Sequence[int], total: int, desc: str,
              progress: bool = True, workers: int = 2, unit: str = "frame",
              done: Callable[[int, object], None] | None = None) -> list:
    """fn(*a) for every a in args, results in input order; the bar advances by each task's weight. `done(i,
    result)` runs in this thread as each task lands (the others go on meanwhile).

    The first failure (of a task or of `done`) cancels what has not started and is raised as it was raised.
    """
    results = [None] * len(args)
    keep_freed_memory()
    bar = tqdm(total=total, desc=desc, unit=unit, disable=not progress, dynamic_ncols=True)
    try:
        if client is None:
            with _opencv_threads(1 if workers > 1 else None), ThreadPoolExecutor(max_workers=workers) as pool:
                futures = {pool.submit(fn, *a): i for i, a in enumerate(args)}
                try:
                    for fut in as_completed(futures):
                        i = futures[fut]
                        results[i] = fut.result()
                        if done is not None:
                            done(i, results[i])
                        bar.update(weights[i])
                except BaseException:
                    for fut in futures:
                        fut.cancel()
                    raise
        else:
            from distributed import as_completed as dask_completed

            futures = [client.submit(fn, *a, pure=False) for a in args]
            index = {f.key: i for i, f in enumerate(futures)}
            try:
                for fut in dask_completed(futures, loop=client.loop):  # the client is not the default one
                    i = index[fut.key]
                    results[i] = fut.result()
                    if done is not None:
                        done(i, results[i])
                    bar.update(weights[i])
            except BaseException:
                client.cancel(futures)
                raise
    finally:
        bar.close()
    return results


def _one_core() -> None:
    """A local worker process is one core of parallelism: keep OpenCV and Zarr from adding threads of their own;
    and its freed frame buffers, as this process does."""
    import cv2
    import zarr

    cv2.setNumThreads(1)
    zarr.config.set({"threading.max_workers": 1})
    keep_freed_memory()


@contextlib.contextmanager
def _opencv_threads(n: int | None) -> Iterator[None]:
    """OpenCV's own thread count while worker threads run (None: as it is). With two worker threads on two
    cores, OpenCV splitting each resize across its pool only adds contention."""
    if n is None:
        yield
        return
    import cv2

    before = cv2.getNumThreads()
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def keep_freed_memory() -> None:
    """Let glibc keep freed frame buffers for the next frame instead of handing them back to the kernel.

    glibc's default raises its mmap threshold to the largest buffer freed so far and trims the heap once more
    than twice that lies free at its top; a frame's decode output and its scratch copy, freed together, pass
    that bound, so each frame's buffers went back and were faulted in again page by page. Fixed thresholds keep
    up to 32 MiB of freed heap (64 MiB let a long ingest's peak RSS creep up): an ingest's or a mix's system time
    drops by a sixth to a quarter for a little more peak RSS (benchmarks/RESULTS.md); a local cluster's workers
    call it too (_one_core). glibc only (elsewhere a no-op); process-wide, idempotent."""
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    mallopt(M_MMAP_THRESHOLD, 32 << 20)  # glibc's largest allowed: a buffer up to it comes from the heap
    mallopt(M_TRIM_THRESHOLD, 32 << 20)
