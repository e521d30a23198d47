"""Where work runs (pipeline/cluster.py): a local cluster's worker processes, forked from one server, run as the
caller's own process would: in its working directory, one core each."""
from __future__ import annotations

import os

import psutil
import pytest

from simvodis_data.pipeline.cluster import dask_client

pytestmark = pytest.mark.slow  # starts a local Dask cluster of worker processes (the two-minute tier is `-m "not slow"`)


def _worker_view() -> dict:
    import cv2

    parent = psutil.Process(psutil.Process().ppid())
    return {"cwd": os.getcwd(), "omp": os.environ.get("OMP_NUM_THREADS"), "cv2_threads": cv2.getNumThreads(),
            "parent": parent.pid, "server_blas": parent.environ().get("OPENBLAS_NUM_THREADS")}


def test_local_cluster_workers_run_where_the_caller_does(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # after any earlier cluster started the fork server elsewhere
    with dask_client("processes", 2, preload=["simvodis_data.pipeline.mix.shard"]) as client:
        views = list(client.run(_worker_view).values())
    assert len(views) == 2
    for view in views:
        assert view["cwd"] == str(tmp_path)  # relative paths in tasks mean what they mean to the caller
        assert view["omp"] == "1" and view["cv2_threads"] == 1  # a worker is one core
        assert view["parent"] != os.getpid()  # forked by the server, not spawned by this process
        # The server loaded numpy's BLAS (its thread pool sized at load) in a one-thread environment too.
        assert view["server_blas"] == "1"
