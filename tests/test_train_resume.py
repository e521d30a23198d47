"""Training runs that report and resume: the last step is logged, logs are cut back on resume, checkpoints load
as plain data only (a damaged or hostile newest one gives way to an older one), SIGINT/SIGTERM stop between two
steps with a checkpoint, pad rows stay out of the step, and the `train` CLI's errors are one line."""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from conftest import cli
from simvodis_data.model.checkpoint import find_checkpoint
from simvodis_data.model.network import SimVODIS
from simvodis_data.model.batches import drop_padding
from simvodis_data.model.stopping import Stopped
from simvodis_data.model.train import loss_for_batch, train
from simvodis_data.core.errors import InputError
from simvodis_data.pipeline.cli.training import load_run
from test_stream import random_mix
from test_train import H, W, _batches, _config, _metrics, _trainable

pytestmark = [pytest.mark.slow,  # trains and resumes runs (the two-minute tier is `-m "not slow"`)
              pytest.mark.usefixtures("one_thread")]  # conftest: tiny tensors, one intra-op thread




def _state_step(path):
    return torch.load(path, weights_only=True)["step"]


def _val(run_dir):
    with open(os.path.join(run_dir, "val.jsonl")) as f:
        return [json.loads(line) for line in f]


def _losses(run_dir):
    return [(r["step"], r["loss"]) for r in _metrics(run_dir)]


class _Epochs:
    """Three batches an epoch; `hook(epoch, i)` runs before batch i is handed out (to signal there) and may
    hand out another batch instead."""

    def __init__(self, hook=None):
        self.hook = hook

    def __call__(self, epoch, state):
        def batches():
            for i, batch in enumerate(_batches(3)):
                other = self.hook(epoch, i) if self.hook is not None else None
                yield batch if other is None else other
        return batches()


VAL = _batches(2, offset=50)
RUN = dict(epochs=2, lr_step=1, checkpoint_every=2, keep_epoch_checkpoints=True)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted 2-epoch run of 3 steps an epoch: its (step, loss) log, validations and weights."""
    run = tmp_path_factory.mktemp("reference")
    train(_config(run, **RUN), _Epochs(), lambda: VAL)
    return _losses(run), _val(run), _trainable(run)[0]


def _assert_same_run(run_dir, reference):
    losses, val, params = reference
    assert _losses(run_dir) == losses
    assert _val(run_dir) == val
    mine = _trainable(run_dir)[0]
    assert all(torch.equal(v, mine[k]) for k, v in params.items())


def test_the_last_step_of_every_epoch_and_run_is_logged(tmp_path):
    result = train(_config(tmp_path, epochs=2, max_steps=5, log_every=2), _Epochs())
    records = _metrics(tmp_path)
    # every 2nd step, the end of epoch 0 (step 3) and the end of the run (step 5)
    assert [r["step"] for r in records] == [2, 3, 4, 5]
    assert all(math.isfinite(r["loss"]) and r["loss"] > 0 for r in records)
    assert result["loss"] == records[-1]["loss"] and result["step"] == 5


def _crash_in_step_6(epoch, i):
    if (epoch, i) == (1, 2):
        return {"frames": torch.zeros(1, 3, 3, 8, 8, dtype=torch.uint8)}  # too small: the network raises


def test_a_resumed_run_logs_each_step_once(tmp_path, reference):
    with pytest.raises(ValueError, match="too small"):
        train(_config(tmp_path, **RUN), _Epochs(_crash_in_step_6), lambda: VAL)
    # step 5 was logged, the newest checkpoint is of step 4: the resumed run logs step 5 again
    assert [r["step"] for r in _metrics(tmp_path)] == [1, 2, 3, 4, 5]
    assert _trainable(tmp_path)[1]["step"] == 4
    train(_config(tmp_path, **RUN), _Epochs(), lambda: VAL)
    _assert_same_run(tmp_path, reference)


def test_a_crash_between_validation_and_checkpoint_validates_once(tmp_path, reference, monkeypatch):
    from simvodis_data.model import records

    def broken(*args):
        raise RuntimeError("disk full")

    monkeypatch.setattr(records, "report_image", broken)  # after val.jsonl got epoch 0's line
    with pytest.raises(RuntimeError, match="disk full"):
        train(_config(tmp_path, **RUN), _Epochs(), lambda: VAL)
    assert len(_val(tmp_path)) == 1 and _trainable(tmp_path)[1]["step"] == 2
    monkeypatch.undo()
    train(_config(tmp_path, **RUN), _Epochs(), lambda: VAL)
    _assert_same_run(tmp_path, reference)


class _Payload:
    """Unpickling this creates a file: what a crafted checkpoint could do with any code."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


@pytest.fixture(scope="module")
def two_checkpoints(tmp_path_factory):
    """A run folder with epoch_000.pt (step 3) and a newer last.pt (step 4)."""
    run = tmp_path_factory.mktemp("two")
    train(_config(run, **dict(RUN, epochs=1)), _Epochs(), lambda: VAL)
    train(_config(run, **dict(RUN, max_steps=4)), _Epochs(), lambda: VAL)
    return run


@pytest.mark.parametrize("damage", ["pickled code", "truncated"])
def test_a_bad_last_checkpoint_gives_way_to_the_newest_that_loads(two_checkpoints, tmp_path, reference, capsys,
                                                                  damage):
    tmp_path = Path(shutil.copytree(two_checkpoints, tmp_path / "run"))
    last = tmp_path / "checkpoints" / "last.pt"
    assert _state_step(last) == 4
    marker = tmp_path / "code-ran"
    if damage == "pickled code":
        torch.save({"model": _Payload(marker), "config": {}}, last)
        torch.load(last, weights_only=False)  # what the trainer used to do: the payload runs
        assert marker.exists()
        marker.unlink()
    else:
        os.truncate(last, last.stat().st_size // 2)
    capsys.readouterr()
    train(_config(tmp_path, **RUN), _Epochs(), lambda: VAL)
    assert not marker.exists()
    warning = capsys.readouterr().err.strip().splitlines()
    assert len(warning) == 1 and warning[0].startswith(f"warning: {last}: not a loadable")
    assert "using epoch_000.pt" in warning[0]
    _assert_same_run(tmp_path, reference)  # steps 4.. again from epoch_000.pt, logged once


def test_a_run_whose_checkpoints_all_fail_to_load_is_refused(two_checkpoints, tmp_path):
    tmp_path = Path(shutil.copytree(two_checkpoints, tmp_path / "run"))
    last = tmp_path / "checkpoints" / "last.pt"
    torch.save({"model": _Payload(tmp_path / "code-ran")}, last)
    os.truncate(tmp_path / "checkpoints" / "epoch_000.pt", 5000)
    with pytest.raises(InputError, match=r"last\.pt: not a loadable SimVODIS checkpoint.*no checkpoint of this run "
                                         r"loads"):
        train(_config(tmp_path, epochs=1), _Epochs())
    assert not (tmp_path / "code-ran").exists()


def test_find_checkpoint_takes_the_newest_that_loads(two_checkpoints, tmp_path, capsys):
    tmp_path = Path(shutil.copytree(two_checkpoints, tmp_path / "run"))
    last = tmp_path / "checkpoints" / "last.pt"
    assert find_checkpoint(run=tmp_path) == last
    last.write_bytes(last.read_bytes()[:1000])
    assert find_checkpoint(run=tmp_path) == tmp_path / "checkpoints" / "epoch_000.pt"
    assert "last.pt: not a loadable SimVODIS checkpoint" in capsys.readouterr().err


def test_temp_files_of_killed_saves_are_removed(tmp_path):
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    stale = [folder / "last.pt.tmp", folder / f".last.pt.{dead}.0123abcd.tmp", tmp_path / f".run.json.{dead}.0123abcd.tmp"]
    alive = folder / f".last.pt.{os.getppid()}.0123abcd.tmp"  # a save in progress in a live process
    for path in stale + [alive]:
        path.write_bytes(b"half a checkpoint")
    train(_config(tmp_path, epochs=1, max_steps=1), _Epochs())
    assert not any(p.exists() for p in stale) and alive.exists()


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_between_steps_with_a_checkpoint(tmp_path, reference, signum):
    def send(epoch, i):
        if (epoch, i) == (0, 2):  # while the trainer fetches the batch after step 2
            os.kill(os.getpid(), signum)

    before = [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)]
    with pytest.raises(Stopped) as stop:
        train(_config(tmp_path, **RUN), _Epochs(send), lambda: VAL)
    assert (stop.value.signum, stop.value.step) == (signum, 2)
    assert isinstance(stop.value, KeyboardInterrupt)  # callers that catch Ctrl-C keep working
    assert _trainable(tmp_path)[1]["step"] == 2 and [r["step"] for r in _metrics(tmp_path)] == [1, 2]
    assert [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)] == before
    if signum == signal.SIGTERM:  # (the resume is the same for both)
        train(_config(tmp_path, **RUN), _Epochs(), lambda: VAL)
        _assert_same_run(tmp_path, reference)


def test_a_keyboard_interrupt_from_the_data_logs_and_saves_the_last_step(tmp_path, reference):
    def interrupt(epoch, i):
        if (epoch, i) == (0, 2):  # as a DataLoader re-raises a worker's Ctrl-C
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(_config(tmp_path, **dict(RUN, log_every=10)), _Epochs(interrupt), lambda: VAL)
    assert _losses(tmp_path) == reference[0][1:2] and _trainable(tmp_path)[1]["step"] == 2


def _with_row(batch, row, pad):
    """The batch with one more sample (`row`'s frames, K) flagged pad or not."""
    out = {k: torch.cat([v, row[k][:1]]) for k, v in batch.items()}
    out["pad"] = torch.tensor([False] * len(batch["frames"]) + [pad])
    return out


def test_pad_rows_are_left_out_of_the_step(tmp_path):
    plain = _batches(3, batch_size=2)
    others = _batches(3, offset=20)
    padded = [_with_row(b, o, pad=True) for b, o in zip(plain, others)]
    counted = [_with_row(b, o, pad=False) for b, o in zip(plain, others)]
    for name, batches in (("plain", [dict(b, pad=torch.zeros(2, dtype=torch.bool)) for b in plain]),
                          ("padded", padded), ("counted", counted)):
        train(_config(tmp_path / name, epochs=2, max_steps=3), lambda e, s, b=batches: b)
    params = {name: _trainable(tmp_path / name)[0] for name in ("plain", "padded", "counted")}
    assert all(torch.equal(v, params["padded"][k]) for k, v in params["plain"].items())
    assert not all(torch.equal(v, params["counted"][k]) for k, v in params["plain"].items())
    # the stream counts what it handed out, padding included: its resume point must not move back
    assert _trainable(tmp_path / "padded")[1]["samples_in_epoch"] == 9


def test_a_batch_of_padding_alone_has_zero_gradient():
    torch.manual_seed(0)
    model = SimVODIS(_config("unused").model_config())
    batch = dict(_batches(1, batch_size=2)[0], pad=torch.tensor([True, True]))
    kept, weight = drop_padding(batch)
    losses, _ = loss_for_batch(model, kept, _config("unused").loss_config(), amp=False, weight=weight)
    losses["loss"].backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad and p.grad is not None]
    assert grads and all(torch.count_nonzero(g) == 0 for g in grads)
    assert weight == 0.0 and kept["frames"].shape[0] == 2  # it still runs: every DDP rank takes the step


# -- the `train` command ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def mix32(tmp_path_factory):
    """8 random 64x32 triplets in shards of 4."""
    return random_mix(tmp_path_factory.mktemp("mix32") / "m", 8, 4, H=H, W=W)[0]


TRAIN = ["--no-pretrained", "--backbone", "resnet18", "--pose-kernels", "3,3,3,3", "--batch-size", "2",
         "--device", "cpu", "--quiet", "--epochs", "1"]


def _one_error_line(res, *parts):
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert all(p in lines[0] for p in parts), lines[0]


def test_train_cli_reports_the_loss_of_a_run_shorter_than_log_every(mix32, tmp_path):
    res = cli("train", "--mix", mix32, "--out", tmp_path / "run", "--workers", "0", "--max-steps", "2", *TRAIN)
    assert res.exit_code == 0, res.output
    assert [r["step"] for r in _metrics(tmp_path / "run")] == [2]
    loss = _metrics(tmp_path / "run")[0]["loss"]
    assert math.isfinite(loss) and f"step 2, epoch 0, loss {loss:.4f}" in res.stdout
    moved = shutil.move(tmp_path / "run", tmp_path / "moved")  # run.json names the old folder: resume in the new
    res = cli("train", "--resume", moved, "--max-steps", "3", "--quiet")
    assert res.exit_code == 0, res.output
    assert [r["step"] for r in _metrics(moved)] == [2, 3] and not (tmp_path / "run").exists()


@pytest.mark.parametrize("workers", [0, 1])
def test_a_damaged_shard_during_train_is_one_line(mix32, tmp_path, workers):
    bad = shutil.copytree(mix32, tmp_path / "bad")
    shard = bad / "triplets.zarr" / "rgb" / "c" / "1" / "0" / "0" / "0" / "0"
    os.truncate(shard, 100)
    res = cli("train", "--mix", bad, "--out", tmp_path / "run", "--workers", workers, *TRAIN)
    _one_error_line(res, f"{shard}: shard 1 (rows 4-7): row", "cannot be read")


@pytest.mark.parametrize("damage", ["{not json", '{"mix": "m"}', "[1, 2]", None])
def test_resume_with_a_damaged_or_missing_run_file_is_one_line(tmp_path, damage):
    if damage is not None:
        (tmp_path / "run.json").write_text(damage)
    res = cli("train", "--resume", tmp_path)
    _one_error_line(res, str(tmp_path / "run.json"), "no such run" if damage is None else "unreadable run file")


def test_loss_options_reach_the_run_and_survive_resume(mix32, tmp_path):
    res = cli("train", "--mix", mix32, "--out", tmp_path / "run", "--workers", "0", "--max-steps", "1",
              "--max-depth", "10", "--smoothness-weight", "0.01",
              "--lr-step", "3", "--lr-gamma", "0.5", *TRAIN)
    assert res.exit_code == 0, res.output
    config = json.loads((tmp_path / "run" / "run.json").read_text())["config"]
    assert (config["max_depth"], config["smoothness_weight"], config["lr_step"], config["lr_gamma"]) == (10.0, 0.01, 3, 0.5)
    _, _, _, resumed = load_run(tmp_path / "run")
    assert resumed.loss_config().smoothness_weight == 0.01 and resumed.model_config().max_depth == 10.0


def test_min_depth_above_max_depth_is_one_line(mix32, tmp_path):
    res = cli("train", "--mix", mix32, "--out", tmp_path / "run", "--min-depth", "20", "--max-depth", "10", *TRAIN)
    _one_error_line(res, "--min-depth 20 must be below --max-depth 10")
    assert not (tmp_path / "run").exists()


# --- the run folder: one writer, its own files only, the same mix (issue 37) --------------------------------------

def test_train_into_a_folder_that_is_not_a_run_or_a_file_is_refused(mix32, tmp_path):
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    files = {"model.pt.tmp": "mine", "val.jsonl": '{"step": 9}\n', "metrics.jsonl": '{"step": 9}\n'}
    for name, text in files.items():
        (theirs / name).write_text(text)
    (tmp_path / "file").write_text("mine")
    for out, why in ((theirs, "not a training run's"), (tmp_path / "file", "not a folder")):
        res = cli("train", "--mix", mix32, "--out", out, "--workers", "0", "--max-steps", "1", *TRAIN)
        _one_error_line(res, str(out), why)
    assert {p.name: p.read_text() for p in theirs.iterdir()} == files and (tmp_path / "file").read_text() == "mine"


def test_a_second_train_into_a_run_folder_is_refused_while_one_writes(mix32, tmp_path):
    from simvodis_data.pipeline.storage import lock
    from simvodis_data.pipeline.storage.location import Folder

    held = lock.acquire(Folder(str(tmp_path / "run")), "train")  # another train, still running
    try:
        res = cli("train", "--mix", mix32, "--out", tmp_path / "run", "--workers", "0", "--max-steps", "1", *TRAIN)
        _one_error_line(res, "run.lock", "held by train")
    finally:
        lock.release(held)
    assert not (tmp_path / "run").exists()


def _checksummed(mix: Path) -> Path:
    """mix.json with the checksums a built mix records (docs/FORMAT.md), of this mix's own pixels."""
    info = json.loads((mix / "mix.json").read_text())
    pixels = b"".join(p.read_bytes() for p in sorted((mix / "triplets.zarr").rglob("*")) if p.is_file())
    info["checksums"] = {"rgb": "sha256:" + hashlib.sha256(pixels).hexdigest(), "K": "sha256:0"}
    (mix / "mix.json").write_text(json.dumps(info))
    return mix


def test_resume_finds_the_mix_from_anywhere_and_refuses_another_mix_in_its_place(mix32, tmp_path, monkeypatch):
    mix = _checksummed(shutil.copytree(mix32, tmp_path / "mixes" / "m"))
    monkeypatch.chdir(tmp_path)
    res = cli("train", "--mix", "mixes/m", "--out", "run", "--workers", "0", "--max-steps", "1", *TRAIN)
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "run" / "run.json").read_text())["mix"] == str(mix)
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    res = cli("train", "--resume", tmp_path / "run", "--max-steps", "2", "--quiet")
    assert res.exit_code == 0, res.output
    shutil.rmtree(mix)
    _checksummed(random_mix(mix, 8, 4, H=H, W=W, seed=1)[0])  # another mix of the same name and triplet count
    before = (tmp_path / "run" / "run.json").read_text()
    res = cli("train", "--resume", tmp_path / "run", "--max-steps", "3", "--quiet")
    _one_error_line(res, "run.json", "another mix")
    assert (tmp_path / "run" / "run.json").read_text() == before


def test_a_refused_train_leaves_run_json_as_it_was(mix32, tmp_path):
    run, mine = tmp_path / "run", _checksummed(shutil.copytree(mix32, tmp_path / "mine"))
    assert cli("train", "--mix", mine, "--out", run, "--workers", "0", "--max-steps", "1", *TRAIN).exit_code == 0
    before = (run / "run.json").read_text()
    other = _checksummed(random_mix(tmp_path / "other", 48, 4, H=H, W=W, seed=2)[0])
    res = cli("train", "--mix", other, "--out", run, "--workers", "0", "--max-steps", "2", *TRAIN)
    _one_error_line(res, "another mix")
    res = cli("train", "--mix", mine, "--out", run, "--workers", "0", "--max-steps", "2", "--seed", "5", *TRAIN)
    assert res.exit_code == 2, res.output
    assert (run / "run.json").read_text() == before
    res = cli("train", "--resume", run, "--max-steps", "2", "--quiet")
    assert res.exit_code == 0, res.output


def test_zero_epochs_saves_the_checkpoint_it_names(mix32, tmp_path):
    res = cli("train", "--mix", mix32, "--out", tmp_path / "run", "--workers", "0", *TRAIN[:-1], "0")
    assert res.exit_code == 0, res.output
    named = res.stdout.strip().rsplit("checkpoint ", 1)[-1]
    assert Path(named).is_file() and find_checkpoint(tmp_path / "run") == Path(named)
