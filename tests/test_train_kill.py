"""Kill -9 harness for `simvodis-data train`: the real CLI in a subprocess, killed at chosen points (while run.json
is written, between steps, in a checkpoint save, between a checkpoint's fsync and its rename, in a metrics line, in
the epoch-end validation, from outside mid-step) and stopped by a scheduler's SIGTERM to its process group with a
DataLoader worker; each time rerun, and the run's (step, loss) sequence, validations and weights compared with a
clean run's. The child patches one function to kill itself at the point, then runs the CLI unchanged."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # a kill harness (the two-minute tier is `-m "not slow"`)
import torch

from test_stream import random_mix

ROOT = Path(__file__).resolve().parents[1]

CHILD = r'''
import io, json, os, signal, sys, time
point, count = sys.argv[1], int(sys.argv[2])
seen = [0]


def due():
    seen[0] += 1
    return seen[0] == count


def die():
    os.kill(os.getpid(), signal.SIGKILL)


import torch
import simvodis_data.model.train as T
from simvodis_data.model import records
from simvodis_data.core import durable

if point == "run.json":  # half of run.json in its temp file
    write_bytes = durable.write_bytes

    def patched(path, data):
        if str(path).endswith("run.json") and due():
            with open(durable.temp_name(path), "wb") as f:
                f.write(data[: len(data) // 2])
            die()
        return write_bytes(path, data)
    durable.write_bytes = patched
elif point == "checkpoint":  # half of a checkpoint in its temp file
    save = torch.save

    def patched(obj, f, *args, **kwargs):
        if due():
            buf = io.BytesIO()
            save(obj, buf)
            with open(f, "wb") as out:
                out.write(buf.getbuffer()[: buf.tell() // 2])
            die()
        return save(obj, f, *args, **kwargs)
    torch.save = patched
elif point == "rename":  # a checkpoint whole and synced in its temp file, not renamed
    replace = durable.replace

    def patched(tmp, path):
        if due():
            durable.fsync_file(tmp)
            die()
        return replace(tmp, path)
    durable.replace = patched
elif point == "metrics":  # half a line of metrics.jsonl
    append = records.append_jsonl

    def patched(path, record):
        if path.endswith("metrics.jsonl") and due():
            with open(path, "a") as f:
                f.write(json.dumps(record)[:25])
            die()
        return append(path, record)
    records.append_jsonl = patched
elif point == "val":  # epoch end: val.jsonl written, the PNG and the checkpoint not
    report_image = records.report_image

    def patched(*args):
        if due():
            die()
        return report_image(*args)
    records.report_image = patched
elif point != "none":  # "step": killed before step `count`; "sigterm": its process group gets SIGTERM there;
    # "slow": 1 s more a step, for a kill from outside
    train_step = T._Run.train_step

    def patched(self, batch):
        if point == "slow":
            time.sleep(1.0)
        elif due():
            if point == "step":
                die()
            os.killpg(os.getpgrp(), signal.SIGTERM)
        return train_step(self, batch)
    T._Run.train_step = patched

from simvodis_data.pipeline.cli.main import main
sys.argv = ["simvodis-data"] + sys.argv[3:]
main()
'''

# 8 triplets, 2 a step: 4 steps an epoch, 2 epochs. Checkpoints: step 3, the end of epoch 0 (step 4, with
# epoch_000.pt), step 6, the end (step 8, with epoch_001.pt).
OPTIONS = ["--epochs", "2", "--batch-size", "2", "--checkpoint-every", "3", "--log-every", "1", "--no-pretrained",
           "--backbone", "resnet18", "--pose-kernels", "3,3,3,3", "--device", "cpu", "--quiet"]
FIELDS = ("step", "epoch", "loss", "photometric", "smoothness", "lr")


def _env():
    # one thread: tiny tensors, and a second one only spins against the other processes on a shared machine
    return dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")


def _child(point: str, count: int, *args) -> list[str]:
    return [sys.executable, "-c", CHILD, point, str(count), "train", *map(str, args)]


def _run(point: str, count: int, *args, rc: int = -signal.SIGKILL) -> subprocess.CompletedProcess:
    res = subprocess.run(_child(point, count, *args), env=_env(), capture_output=True, text=True, timeout=240,
                         start_new_session=True, cwd=ROOT)
    assert res.returncode == rc, (point, res.returncode, res.stderr[-3000:])
    return res


def _records(path: Path, fields=FIELDS) -> list[tuple]:
    lines = path.read_text().splitlines() if path.exists() else []
    return [tuple(json.loads(line)[f] for f in fields) for line in lines]


def _val(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "val.jsonl").read_text().splitlines()]


def _state(run: Path, name: str = "last.pt") -> dict:
    return torch.load(run / "checkpoints" / name, weights_only=True)


def _temps(run: Path) -> list[str]:
    return sorted(p.name for p in run.rglob("*.tmp"))


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """The mix and an uninterrupted run over it."""
    root = tmp_path_factory.mktemp("kill")
    mix = random_mix(root / "mix", 8, 4, H=32, W=64)[0]
    val = random_mix(root / "val", 2, 2, H=32, W=64, seed=5)[0]
    _run("none", 0, "--mix", mix, "--val-mix", val, "--out", root / "clean", "--workers", "0", *OPTIONS, rc=0)
    return mix, val, root / "clean"


def _assert_same_as(run: Path, clean: Path) -> None:
    assert _records(run / "metrics.jsonl") == _records(clean / "metrics.jsonl")
    assert [r["step"] for r in _val(run)] == [4, 8] and _val(run) == _val(clean)
    mine, theirs = _state(run), _state(clean)
    assert (mine["step"], mine["epoch"]) == (8, 2)
    assert all(torch.equal(v, mine["model"][k]) for k, v in theirs["model"].items())
    assert {p.name for p in (run / "checkpoints").iterdir()} == {"last.pt", "epoch_000.pt", "epoch_001.pt"}
    assert _temps(run) == []


def test_kill_9_at_seven_points_then_resume_gives_the_clean_run(clean, tmp_path):
    mix, val, reference = clean
    run = tmp_path / "run"
    start = ["--mix", mix, "--val-mix", val, "--out", run, "--workers", "0", *OPTIONS]
    resume = ["--resume", run]

    _run("run.json", 1, *start)
    assert not (run / "run.json").exists() and len(_temps(run)) == 1
    _run("step", 3, *start)  # the same command again (there is no run to resume yet); killed before step 3
    assert [r[0] for r in _records(run / "metrics.jsonl")] == [1, 2]
    assert not (run / "checkpoints" / "last.pt").exists()
    _run("checkpoint", 1, *resume)  # no checkpoint yet: starts over; killed inside the save at step 3
    assert not (run / "checkpoints" / "last.pt").exists() and _temps(run)
    _run("rename", 2, *resume)  # killed at the epoch-0 checkpoint, after val.jsonl got its line
    assert _state(run)["step"] == 3 and len(_val(run)) == 1
    _run("metrics", 3, *resume)  # from step 3: logs step 4 and 5, killed inside step 6's line
    assert _state(run)["step"] == 4 and not (run / "metrics.jsonl").read_text().endswith("\n")
    _run("val", 1, *resume)  # from step 4: killed in the epoch-1 report, after its val.jsonl line
    assert _state(run)["step"] == 6 and len(_val(run)) == 2

    # from step 6, killed from outside while a step runs
    child = subprocess.Popen(_child("slow", 0, *resume), env=_env(), cwd=ROOT, start_new_session=True,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 180
    while '"step": 7,' not in (run / "metrics.jsonl").read_text() and time.monotonic() < deadline:
        assert child.poll() is None, child.stderr.read()
        time.sleep(0.05)
    child.kill()
    assert child.wait() == -signal.SIGKILL

    res = _run("none", 0, *resume, rc=0)
    assert "step 8, epoch 2, loss " in res.stdout
    _assert_same_as(run, reference)


def test_sigterm_to_the_process_group_saves_between_steps_then_resumes(clean, tmp_path):
    """What a scheduler does: SIGTERM to every process of the job, here the trainer and its DataLoader worker."""
    mix, val, reference = clean
    run = tmp_path / "run"
    res = _run("sigterm", 3, "--mix", mix, "--val-mix", val, "--out", run, "--workers", "1", *OPTIONS,
               rc=128 + signal.SIGTERM)
    assert res.stderr.strip().splitlines()[-1] == (
        f"{run}: stopped by SIGTERM after step 3; saved {run}/checkpoints/last.pt; continue with "
        f"`simvodis-data train --resume {run}`")
    assert _state(run)["step"] == 3 and [r[0] for r in _records(run / "metrics.jsonl")] == [1, 2, 3]
    _run("none", 0, "--resume", run, rc=0)
    _assert_same_as(run, reference)  # a worker streams the same batches as the clean run's main process
