"""The kill -9 harness for ingest (issue 13): the real CLI in a subprocess SIGKILLs itself in the middle of
writing one kind of file (tests/kill_at.py: half the bytes left in a temp, as a kill leaves them), for one and
for several sequences, with threads and with the local Dask cluster; the rerun finishes the store, equal to a
clean run in manifests (bytes), ingest.json, arrays and attributes, with nothing left over."""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from simvodis_data.pipeline.ingest import run as ingest_mod
from simvodis_data.pipeline.ingest.run import IngestOptions, ingest
from test_ingest_resume import count_shard_tasks, same_as

pytestmark = pytest.mark.slow  # a kill harness (the two-minute tier is `-m "not slow"`)

ROOT = Path(__file__).resolve().parents[1]
SIZE, DT = (64, 32), 0.1
ARGS = ["--size", "64x32", "--triplet-dt", "0.1", "--quiet"]


@pytest.fixture(scope="module")
def raws(tum_sequence, tmp_path_factory) -> dict[str, Path]:
    """`one`: a 40-frame sequence (2 shards of rgb and depth); `three`: three of them in one folder."""
    three = tmp_path_factory.mktemp("three")
    for name in "abc":
        shutil.copytree(tum_sequence, three / f"rgbd_dataset_freiburg1_{name}")
    return {"one": tum_sequence, "three": three}


@pytest.fixture(scope="module")
def clean(raws, tmp_path_factory) -> dict[str, Path]:
    out = {}
    for case, raw in raws.items():
        folder = tmp_path_factory.mktemp(f"clean_{case}")
        ingest("tum", [raw], folder, IngestOptions(size=SIZE, triplet_dt=DT, scheduler="threads"), progress=False)
        out[case] = folder / "tum"
    return out


def run_killed(point: str, raw: Path, out: Path, scheduler: str) -> None:
    """The CLI killed at `point`; its process group (the local cluster's workers too) is gone afterwards."""
    args = [sys.executable, str(ROOT / "tests" / "kill_at.py"), point, "ingest", "tum", str(raw), "--out", str(out),
            "--scheduler", scheduler, *ARGS]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        _, err = proc.communicate(timeout=300)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # orphaned cluster workers, if any
        except ProcessLookupError:
            pass
    assert proc.returncode == -9, err
    assert not (out / "tum" / "ingest.json").exists()
    assert [p for p in (out / "tum").rglob("*") if p.name.endswith(".tmp")]  # the half-written file it left


# (kill point, sequences, scheduler, most shard tasks the rerun may run of the 2 or 6, None: not counted)
CASES = [
    ("shard:3", "one", "threads", 1),  # the second shard's rgb file
    ("mark:2", "one", "threads", None),  # the second shard's done marker
    ("partial:3", "one", "threads", 0),  # the partial report, last of the sequence's partial files
    ("manifest:2", "one", "threads", 0),  # the dataset's triplets.parquet
    ("ingest.json:1", "one", "threads", 0),
    ("partial:4", "three", "threads", 4),  # the second finished sequence's frames.parquet
    ("mark:3", "three", "processes", None),  # in the client while the cluster's workers write shards
    ("partial:5", "three", "processes", None),
]


@pytest.mark.parametrize("point, case, scheduler, most", CASES, ids=[f"{c[1]}-{c[2]}-{c[0]}" for c in CASES])
def test_ingest_killed_at_a_point_reruns_to_the_clean_store(raws, clean, tmp_path, monkeypatch, point, case,
                                                            scheduler, most):
    run_killed(point, raws[case], tmp_path, scheduler)
    started = count_shard_tasks(monkeypatch)
    ingest("tum", [raws[case]], tmp_path, IngestOptions(size=SIZE, triplet_dt=DT, scheduler=scheduler),
           progress=False)
    if most is not None:
        assert len(started) <= most, started
    same_as(tmp_path / "tum", clean[case])


def test_a_failing_task_on_the_cluster_is_one_line(tum_sequence, tmp_path):
    """Issue 16: an input error inside a cluster worker prints one line, not the worker's log of the failure;
    also while another cluster holds Dask's default HTTP port 8787 (two ingests at once: Dask warned in 3 lines)."""
    raw = tmp_path / "raw"
    for name in "ab":
        shutil.copytree(tum_sequence, raw / f"rgbd_dataset_freiburg1_{name}")
    bad = sorted((raw / "rgbd_dataset_freiburg1_b" / "rgb").iterdir())[3]
    bad.write_bytes(b"")
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(socket.create_server(("127.0.0.1", 8787)))
        except OSError:  # held already: by another run's cluster, which is the case this covers
            pass
        res = subprocess.run([sys.executable, "-m", "simvodis_data.pipeline.cli", "ingest", "tum", str(raw), "--out",
                              str(tmp_path / "o"), "--scheduler", "processes", *ARGS], cwd=ROOT, capture_output=True,
                             text=True, timeout=300)
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip().splitlines() == [f"error: {bad}: file is empty"], res.stderr
