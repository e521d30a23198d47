"""The two private APIs the stream leans on, each behind one function with a fallback: torch's storage reference
count (stream/pool.py) and CPython's forkserver internals (stream/workers.py); and the process's one forkserver
(pipeline/forkserver.py), whoever starts it."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest


def test_without_torchs_use_count_the_loader_collates_as_the_dataloader_does(monkeypatch):
    import torch

    from simvodis_data.pipeline.stream import pool
    from simvodis_data.pipeline.stream.loader import TripletStream

    persistent = {"persistent_workers": True}
    pool.available.cache_clear()
    try:
        assert pool.available() and TripletStream._pooled(2, persistent)
        monkeypatch.delattr(torch._C, "_storage_Use_Count")  # a torch release without it
        pool.available.cache_clear()
        assert pool.storage_users(torch.empty(1).untyped_storage()) is None
        assert not pool.available() and not TripletStream._pooled(2, persistent)
    finally:
        monkeypatch.undo()
        pool.available.cache_clear()


def test_a_use_count_that_stops_counting_views_is_refused(monkeypatch):
    """available() checks what the pool relies on, not only that the name exists."""
    from simvodis_data.pipeline.stream import pool

    monkeypatch.setattr(pool, "storage_users", lambda storage: 1)
    pool.available.cache_clear()
    try:
        assert not pool.available()
    finally:
        monkeypatch.undo()
        pool.available.cache_clear()


SERVER = """
import json, os, sys
from simvodis_data.pipeline import forkserver
from simvodis_data.pipeline.stream import workers

if __name__ == "__main__":
    if sys.argv[1] == "private path off":
        workers.cpython_forkserver = lambda: None  # a Python whose forkserver layout is not the known one
    ctx = workers.worker_context(fork_here=sys.argv[1] != "stream first")
    if sys.argv[1] == "stream first":
        forkserver.start(["json"])  # the cluster's call, after the stream's: the same server
    import multiprocessing.forkserver as cpython
    pid = cpython._forkserver._forkserver_pid
    environ = dict(e.split("=", 1) for e in open(f"/proc/{pid}/environ").read().split("\\0") if "=" in e)
    cmdline = [c for c in open(f"/proc/{pid}/cmdline").read().split("\\0") if c]
    p = ctx.Process(target=os.getppid)
    p.start()
    p.join()
    print(json.dumps({"forked": cmdline == [sys.executable, sys.argv[0], sys.argv[1]], "exitcode": p.exitcode,
                      "threads": environ.get("OMP_NUM_THREADS"), "preloaded": forkserver.preloaded()}))
"""


def _server(tmp_path: Path, case: str) -> dict:
    script = tmp_path / "server.py"
    script.write_text(SERVER)
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    out = subprocess.run([sys.executable, str(script), case], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # the fallback server is a fresh interpreter importing torch
def test_without_cpythons_forkserver_layout_the_server_is_a_fresh_interpreter(tmp_path):
    got = _server(tmp_path, "private path off")
    assert not got["forked"] and got["exitcode"] == 0
    assert got["threads"] == "1"  # the one environment the process's forkserver starts in


@pytest.mark.slow  # the stream's server preloads torch
def test_the_first_caller_starts_the_one_server_in_the_one_environment(tmp_path):
    """The stream's workers ask first, the cluster's second: one server, the stream's preload, and the
    single-thread environment a Dask worker needs (before, a server the stream started lacked it)."""
    got = _server(tmp_path, "stream first")
    assert not got["forked"] and got["exitcode"] == 0 and got["threads"] == "1"
    assert got["preloaded"] == ["torch", "cv2", "zarr", "simvodis_data.pipeline.stream.loader"]
