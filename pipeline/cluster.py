"""Where work runs: threads in this process, a local Dask cluster, or an existing Dask scheduler.

The same task functions run unchanged on all three; `run_tasks` drives them with one progress bar.
"""
from __future__ import annotations

import contextlib
import logging
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import Callable, Iterator, Sequence

from tqdm import tqdm


@contextlib.contextmanager
def dask_client(scheduler: str | None, workers: int, many: bool = False) -> Iterator[object]:
    """None: threads for one sequence, a local process cluster for many; "threads"; "processes"; or an address.

    Yields a distributed.Client, or None for the in-process thread pool.
    """
    mode = scheduler or ("processes" if many and workers > 1 else "threads")
    if mode == "threads":
        yield None
        return
    from distributed import Client, LocalCluster

    if mode == "processes":
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                          silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
            client.run(_one_core)
            yield client
    else:
        with Client(mode) as client:
            yield client


def run_tasks(client, fn: Callable, args: Sequence[tuple], weights: Sequence[int], total: int, desc: str,
              progress: bool = True, workers: int = 2, unit: str = "frame") -> list:
    """fn(*a) for every a in args, results in input order; the bar advances by each task's weight.

    The first failure cancels what has not started and is raised as it was raised in the task.
    """
    results = [None] * len(args)
    bar = tqdm(total=total, desc=desc, unit=unit, disable=not progress, dynamic_ncols=True)
    try:
        if client is None:
            with ThreadPoolExecutor(max_workers=workers) as pool:
                futures = {pool.submit(fn, *a): i for i, a in enumerate(args)}
                try:
                    for fut in as_completed(futures):
                        results[futures[fut]] = fut.result()
                        bar.update(weights[futures[fut]])
                except BaseException:
                    for fut in futures:
                        fut.cancel()
                    raise
        else:
            from distributed import as_completed as dask_completed

            futures = [client.submit(fn, *a, pure=False) for a in args]
            index = {f.key: i for i, f in enumerate(futures)}
            try:
                for fut in dask_completed(futures):
                    results[index[fut.key]] = fut.result()
                    bar.update(weights[index[fut.key]])
            except BaseException:
                client.cancel(futures)
                raise
    finally:
        bar.close()
    return results


def _one_core() -> None:
    """A local worker process is one core of parallelism: keep OpenCV and Zarr from adding threads of their own."""
    import cv2
    import zarr

    cv2.setNumThreads(1)
    zarr.config.set({"threading.max_workers": 1})
