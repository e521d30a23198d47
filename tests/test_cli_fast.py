"""A CLI that answers at once: usage errors come before torch is imported (timed in a subprocess), `-h` works on
every command, the help text has no `<bool>` labels, and infer takes its defaults from the run."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import cli
from simvodis_data.pipeline.infer.plan import InferOptions, plan, trained_on
from simvodis_data.pipeline.fixtures.video import make_clip, write_video

BOUND_S = 5.0  # wall clock: generous for a loaded 2-core machine; the goal (benchmarks) is 2 s
CPU_BOUND_S = 2.0  # the child's own CPU time, which other processes' load does not inflate


def wall_bound(reference: float) -> float:
    """BOUND_S, or more where a reference child (the imports every command makes, run just before) took long: a
    high-priority job beside the test starves a niced child for many seconds without its own work growing (which
    CPU_BOUND_S bounds); a CLI that waits on something (a network, a sleep, a lock) still exceeds it."""
    return max(BOUND_S, 4 * reference)


REFERENCE = [sys.executable, "-c", "import typer, numpy, cv2"]


# Runs the CLI in a fresh interpreter and says whether torch got imported before it exited.
PROBE = ("import sys, runpy\nsys.argv = ['simvodis-data'] + sys.argv[1:]\ntry:\n"
         "    runpy.run_module('simvodis_data.pipeline.cli', run_name='__main__')\nexcept SystemExit as e:\n"
         "    print('exit', e.code, 'torch' in sys.modules)\n"
         "    print('zarr' in sys.modules, file=sys.stderr)\n")


def _timed(*args) -> tuple[float, subprocess.CompletedProcess, float]:
    """Wall seconds of the CLI in a fresh interpreter (asserted here: its CPU seconds are under CPU_BOUND_S),
    and the wall-clock bound it must meet now (`wall_bound`)."""
    start = time.perf_counter()
    subprocess.run(REFERENCE, capture_output=True, timeout=120)
    reference = time.perf_counter() - start
    start, before = time.perf_counter(), os.times()
    res = subprocess.run([sys.executable, "-c", PROBE, *map(str, args)], capture_output=True, text=True, timeout=120)
    wall, after = time.perf_counter() - start, os.times()
    cpu = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    assert cpu < CPU_BOUND_S, f"{' '.join(map(str, args))}: {cpu:.2f} s of CPU"
    return wall, res, wall_bound(reference)


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    clip = make_clip([("move", 1.0)], fps=10.0, size=(160, 120))
    return write_video(tmp_path_factory.mktemp("clip") / "walk.mp4", clip)


def _run_folder(root: Path, size=(320, 96), steps=(0.2,), environments=("indoor",)) -> Path:
    """A run folder as far as infer reads it before the model: run.json, its mix's mix.json, a checkpoint file."""
    mix = root / "mix"
    mix.mkdir(parents=True)
    sources = {"tum": {"triplet_dt": {f"seq{i}": dt for i, dt in enumerate(steps)}}}
    (mix / "mix.json").write_text(json.dumps({"size": list(size), "sources": sources,
                                              "counts": {"environments": {e: 10 for e in environments}}}))
    run = root / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.pt").write_bytes(b"not loaded before the model is needed")
    (run / "run.json").write_text(json.dumps({"mix": str(mix)}))
    return run


@pytest.mark.slow
@pytest.mark.parametrize("case", ["existing_out", "no_intrinsics", "no_run"])
def test_infer_usage_errors_come_before_torch(case, video, tmp_path):
    run = _run_folder(tmp_path)
    out = tmp_path / "out"
    args = ["infer", video, "--run", run, "--out", out, "--intrinsics", "100,100,80,60"]
    if case == "existing_out":
        out.mkdir()
    elif case == "no_intrinsics":
        args = args[:-2]
    else:
        args[3] = tmp_path / "no-such-run"
    seconds, res, bound = _timed(*args)
    assert res.stdout.split() == ["exit", "2", "False"], res.stdout + res.stderr
    error, zarr_imported = res.stderr.strip().splitlines()
    assert error.startswith("error: ")
    if case != "no_intrinsics":  # refused before the source is opened: not even the store's libraries are loaded
        assert zarr_imported == "False", res.stderr
    assert seconds < bound


@pytest.mark.slow
def test_train_and_eval_usage_errors_come_before_torch(tmp_path):
    for args in (["train", "--out", tmp_path / "run"], ["eval", "depth", "--split", "tum", "--data", tmp_path]):
        seconds, res, bound = _timed(*args)
        assert res.stdout.split() == ["exit", "2", "False"], res.stdout + res.stderr
        assert seconds < bound


COMMANDS = [[], ["ingest"], ["ingest", "tum"], ["inspect"], ["mix"], ["verify"], ["train"], ["infer"], ["demo"],
            ["eval"], ["eval", "depth"], ["eval", "pose"], ["eval", "trajectory"], ["eval", "table"]]


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c) or "top")
def test_h_is_help_on_every_command_without_bool_labels(command):
    res = cli(*command, "-h")
    assert res.exit_code == 0, res.output
    assert "Usage:" in res.output and "<bool>" not in res.output


@pytest.mark.slow
def test_help_is_quick_in_a_subprocess():
    for command in (["--help"], ["infer", "--help"], ["eval", "depth", "--help"]):
        seconds, res, bound = _timed(*command)
        assert res.stdout.strip().endswith("exit 0 False") and seconds < bound


def test_help_texts_say_what_they_mean():
    train = cli("train", "--help").output
    assert "released code" in train and "7,5,3,7" in train
    mix = cli("mix", "--help").output
    assert "RGB-D: TUM RGB-D" in " ".join(mix.split()) and "README" not in mix
    demo = " ".join(cli("demo", "--help").output.split())
    assert "infer" in demo and "--keep" in demo


def test_trained_on_reads_the_runs_mix(tmp_path):
    assert trained_on(_run_folder(tmp_path / "a"), None) == {"size": (320, 96), "triplet_dt": 0.2,
                                                             "environment": "indoor"}
    mixed = trained_on(_run_folder(tmp_path / "b", steps=(0.1, 1 / 3), environments=("indoor", "outdoor")), None)
    assert mixed == {"size": (320, 96)}  # no one step, no one environment: infer's own defaults apply
    assert trained_on(tmp_path / "nothing", None) == {}


def test_infer_takes_the_runs_size_step_and_environment(video, tmp_path):
    run, warnings = _run_folder(tmp_path), []
    options = InferOptions(run=run, camera={"intrinsics": "100,100,80,60"})
    got = plan(video, tmp_path / "out", options, warn=warnings.append)
    assert got.source.size == (320, 96) and got.dt == 0.2 and got.source.environment == "indoor"
    assert warnings == []
    options = InferOptions(run=run, size=(640, 192), triplet_dt=0.1, camera={"intrinsics": "100,100,80,60",
                                                                             "environment": "outdoor"})
    got = plan(video, tmp_path / "out", options, warn=warnings.append)
    assert got.source.size == (640, 192) and got.dt == 0.1 and got.source.environment == "outdoor"
    assert len(warnings) == 1 and "320x96" in warnings[0] and "640x192" in warnings[0]


def test_mix_planning_shows_progress_unless_quiet(tum_store, tmp_path):
    args = ["mix", "--variant", "r", "--data", tum_store.parent, "--scheduler", "threads"]
    res = cli(*args, "--out", tmp_path / "a")
    assert res.exit_code == 0, res.output
    assert "plan r" in res.stderr and "task" in res.stderr  # the planning's bar, beside the shards' one
    res = cli(*args, "--out", tmp_path / "b", "--quiet")
    assert res.exit_code == 0 and "plan r" not in res.stderr
