"""One writer per output (issue 13 item 2): two REAL processes into one --out, both orders; stale locks; a run
that loses its lock writes no mix.json. Reproduced without the lock first: two mixes into one --out both exited
0 and 8 of 121 rows did not hold the frames their manifest names (commit message of pipeline/storage/lock.py)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr

import synthetic_sources as synth
from simvodis_data.pipeline.storage import lock
from simvodis_data.pipeline.storage.location import Folder

ROOT = Path(__file__).resolve().parents[1]
MIX_ARGS = ["--scheduler", "threads", "--workers", "1", "--shard-triplets", "4", "--size", "32x16", "--quiet"]


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> tuple[Path, Path]:
    return synth.sources_with_recipe(tmp_path_factory.mktemp("lock"))


def mix_args(sources, out: Path, seed: int) -> list[str]:
    data, recipe = sources
    return ["mix", "--recipe", str(recipe), "--data", str(data), "--out", str(out), "--seed", str(seed), *MIX_ARGS]


def start_paused(args: list[str], flag: Path, match: str = "/c/", n: int = 3) -> subprocess.Popen:
    """The CLI in a subprocess, waiting in its n-th write of a `match` file until `flag` is removed."""
    proc = subprocess.Popen([sys.executable, str(ROOT / "tests" / "kill_at.py"), f"pause:{match}:{n}:{flag}", *args],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not flag.exists():
        assert proc.poll() is None and time.time() < deadline, proc.communicate()
        time.sleep(0.05)
    return proc


def run_cli(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "simvodis_data.pipeline.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def wrong_rows(out: Path, data: Path) -> int:
    """Rows of the mix that do not hold the three source frames its manifest names."""
    manifest = pq.read_table(out / "manifest.parquet").to_pandas()
    rgb = zarr.open_array(str(out / "triplets.zarr" / "rgb"), mode="r")[:]
    frames = synth.source_frames(data)
    bad = 0
    for r in manifest.itertuples():
        want = frames[(r.dataset, r.sequence)][[r.prev, r.center, r.next]]
        if want.shape[2] != 32:
            want = np.stack([cv2.resize(f, (32, 16), interpolation=cv2.INTER_AREA) for f in want])
        bad += not np.array_equal(rgb[r.index], want)
    return bad


@pytest.mark.slow
@pytest.mark.parametrize("first, second", [(0, 1), (1, 0)])
def test_a_second_mix_into_the_same_out_is_refused_and_the_first_is_whole(sources, tmp_path, first, second):
    out, flag = tmp_path / "mix", tmp_path / "flag"
    proc = start_paused(mix_args(sources, out, first), flag)
    res = run_cli(mix_args(sources, out, second))
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {out}.lock: {out} is held by mix pid {proc.pid} on "), lines
    assert " since " in lines[0]
    flag.unlink()
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    info = json.loads((out / "mix.json").read_text())
    assert info["seed"] == first and wrong_rows(out, sources[0]) == 0
    assert not Path(f"{out}.lock").exists()  # released at the end


def test_a_second_ingest_into_the_same_dataset_is_refused(tum_sequence, tum_store, tmp_path):
    out, flag = tmp_path / "data", tmp_path / "flag"
    args = ["ingest", "tum", str(tum_sequence), "--out", str(out), "--triplet-dt", "0.1", "--quiet"]
    proc = start_paused(args, flag, n=2)
    res = run_cli(args)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {out / 'tum'}.lock: {out / 'tum'} is held by ingest pid "
                                                   f"{proc.pid} on "), lines
    flag.unlink()
    assert proc.wait(timeout=300) == 0, proc.stderr.read()
    got, want = (json.loads((d / "ingest.json").read_text()) for d in (out / "tum", tum_store))
    assert got["sequences"] == want["sequences"] and got["counts"] == want["counts"]  # the first run's, whole
    assert not Path(f"{out / 'tum'}.lock").exists()


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_stale_lock_of_a_dead_process_is_taken_over_with_one_warning(sources, tmp_path):
    out = tmp_path / "mix"
    stale = {"pid": dead_pid(), "host": os.uname().nodename, "since": "2026-01-01T00:00:00+00:00",
             "run_id": "0" * 32, "command": "mix", "pid_start": None}
    Path(f"{out}.lock").write_text(json.dumps(stale))
    res = run_cli(mix_args(sources, out, 0))
    assert res.returncode == 0, res.stderr
    warnings = [line for line in res.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and f"pid {stale['pid']}" in warnings[0] and "no longer running" in warnings[0]
    assert (out / "mix.json").exists() and not Path(f"{out}.lock").exists()


def test_a_lock_of_a_live_process_or_another_host_is_not_taken(tmp_path):
    folder = Folder(tmp_path / "out")
    for record in ({"pid": os.getpid(), "host": os.uname().nodename, "pid_start": lock._process_start(os.getpid())},
                   {"pid": dead_pid(), "host": "elsewhere"}):
        Path(lock.lock_path(folder)).write_text(json.dumps({**record, "run_id": "1" * 32, "since": "then"}))
        with pytest.raises(lock.Locked, match="is held by a run pid"):
            lock.acquire(folder, "mix")


@pytest.mark.slow
def test_sigterm_and_errors_release_the_lock(sources, tmp_path):
    out, flag = tmp_path / "mix", tmp_path / "flag"
    proc = start_paused(mix_args(sources, out, 0), flag)
    assert Path(f"{out}.lock").exists()
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.5)
    flag.unlink()  # the paused shard task may go on; the run still ends on SIGTERM
    assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    assert not Path(f"{out}.lock").exists() and not (out / "mix.json").exists()
    args = mix_args(sources, out, 0)
    args[args.index("--shard-triplets") + 1] = "0"
    res = run_cli(args)  # refused after the lock is taken
    assert res.returncode == 2 and not Path(f"{out}.lock").exists()


@pytest.mark.slow
@pytest.mark.parametrize("what", ["lock", "plan"])
def test_a_run_that_lost_its_folder_writes_no_mix_json(sources, tmp_path, what):
    """Another run's id in the lock or in partial/plan.json when the mix is about to finish: stop, no mix.json."""
    out, flag = tmp_path / "mix", tmp_path / "flag"
    proc = start_paused(mix_args(sources, out, 0), flag, match="manifest.parquet", n=1)
    path = Path(f"{out}.lock") if what == "lock" else out / "partial" / "plan.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "run_id": "f" * 32}))
    flag.unlink()
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "f" * 32 in lines[0] and "not declared complete" in lines[0], lines
    assert not (out / "mix.json").exists()
    assert Path(f"{out}.lock").exists() == (what == "lock")  # another run's lock is left alone


@pytest.mark.slow
def test_a_lease_on_an_object_store_refuses_a_second_run(s3):
    fs, options = s3
    folder = Folder("s3://mixes/leased", options)
    with lock.hold(folder, "mix") as held:
        assert json.loads(fs.cat_file("mixes/leased.lock"))["run_id"] == held.run_id
        with pytest.raises(lock.Locked, match="is held by mix pid"):
            lock.acquire(Folder("s3://mixes/leased", options), "mix")
    assert not fs.exists("mixes/leased.lock")
