import json
import os
import socket

import cv2
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from simvodis_data.model.synthetic import plane_batch
from simvodis_data.model.config import TrainConfig
from simvodis_data.model.train import train

H, W = 32, 64


def _config(run_dir, **kw) -> TrainConfig:
    base = dict(run_dir=str(run_dir), backbone="resnet18", pretrained=False,
                pose_kernels=(3, 3, 3, 3), lr=1e-4, log_every=1, progress=False,
                keep_epoch_checkpoints=False, val_images=2)
    base.update(kw)
    return TrainConfig(**base)


def _batches(n, batch_size=1, offset=0):
    return [{k: v for k, v in plane_batch(batch_size, H, W, seed=offset + i,
                                          motion=(0.2, 0.0, 0.5)).items()
             if k in ("frames", "K", "inv_K", "index")} for i in range(n)]


def _metrics(run_dir):
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def _trainable(run_dir):
    state = torch.load(os.path.join(run_dir, "checkpoints", "last.pt"), weights_only=True)  # plain data only
    return {k: v for k, v in state["model"].items() if k.startswith(("pose.", "depth."))}, state


@pytest.mark.slow
def test_short_run_lowers_photometric_loss_and_writes_outputs(tmp_path):
    batch = _batches(1, batch_size=2)
    result = train(_config(tmp_path, epochs=1), lambda epoch, state: batch * 8,
                   val_batches_factory=lambda: batch)
    records = _metrics(tmp_path)
    assert [r["step"] for r in records] == list(range(1, 9)) and result["step"] == 8
    first, last = records[0]["photometric"], records[-1]["photometric"]
    assert last <= 0.8 * first, (first, last)
    assert all(0.0 <= r["data_wait_frac"] <= 1.0 and r["examples_per_s"] > 0 for r in records)
    png = cv2.imread(str(tmp_path / "epoch_000.png"))
    assert png is not None and png.shape[1] == 960 and png.shape[0] > 300
    with open(tmp_path / "val.jsonl") as f:
        assert json.loads(f.readline())["val_loss"] > 0
    _, state = _trainable(tmp_path)
    assert state["step"] == 8 and state["epoch"] == 1
    assert state["config"]["backbone"] == "resnet18"
    assert state["scheduler"]["last_epoch"] == 1
    assert not any(k.startswith("maskrcnn.") for k in state["model"])


class _Stream:
    """Stands in for TripletStream: resumes from its own state, raises KeyboardInterrupt on cue."""

    def __init__(self, batches, interrupt_at=None):
        self.batches, self.interrupt_at = batches, interrupt_at
        self.start, self.epoch, self.loaded = 0, 0, []

    def set_epoch(self, epoch):
        self.epoch, self.start = epoch, 0

    def state_dict(self, consumed):
        return {"epoch": self.epoch, "consumed": consumed}

    def load_state_dict(self, state):
        self.loaded.append(state)
        self.start = state["consumed"]

    def __iter__(self):
        for i in range(self.start, len(self.batches)):
            if self.interrupt_at is not None and i == self.interrupt_at:
                raise KeyboardInterrupt
            yield self.batches[i]


def test_max_steps_zero_saves_the_initialised_network(tmp_path):
    """--max-steps 0 is a run's untrained baseline: its checkpoint holds the seed's initial weights, step 0, and a
    resume from it trains on as a run that never stopped."""
    result = train(_config(tmp_path, epochs=1, max_steps=0), lambda epoch, state: _batches(2))
    weights, state = _trainable(tmp_path)
    torch.manual_seed(0)
    from simvodis_data.model.network import SimVODIS

    fresh = SimVODIS(_config(tmp_path).model_config()).state_dict()
    assert state["step"] == 0 and result["step"] == 0
    assert all(torch.equal(v, fresh[k]) for k, v in weights.items())
    assert train(_config(tmp_path, epochs=1, max_steps=2), lambda epoch, state: _batches(2))["step"] == 2


def _factory(stream):
    def make(epoch, state):
        stream.set_epoch(epoch)
        if state is not None:
            stream.load_state_dict(state)
        return stream
    return make


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    # 3 batches per epoch, 5 steps: crosses an epoch boundary (and a StepLR step).
    run = tmp_path_factory.mktemp("full")
    train(_config(run, epochs=2, max_steps=5, lr_step=1), lambda e, s: _batches(3))
    return _trainable(run)[0]


@pytest.mark.slow
def test_resume_after_max_steps_matches_uninterrupted(tmp_path, uninterrupted):
    cfg = dict(epochs=2, lr_step=1)
    train(_config(tmp_path, max_steps=2, **cfg), lambda e, s: _batches(3))
    assert _trainable(tmp_path)[1]["step"] == 2
    train(_config(tmp_path, max_steps=5, **cfg), lambda e, s: _batches(3))
    params, state = _trainable(tmp_path)
    assert state["step"] == 5 and state["epoch"] == 1
    assert [r["step"] for r in _metrics(tmp_path)] == [1, 2, 3, 4, 5]
    for k, v in uninterrupted.items():
        assert torch.equal(v, params[k]), k


@pytest.mark.slow
def test_resume_after_keyboard_interrupt_uses_stream_state(tmp_path, uninterrupted):
    cfg = dict(epochs=2, lr_step=1)
    stream = _Stream(_batches(3), interrupt_at=1)
    with pytest.raises(KeyboardInterrupt):
        train(_config(tmp_path, max_steps=5, **cfg), _factory(stream),
              stream_state=stream.state_dict)
    state = _trainable(tmp_path)[1]
    assert state["step"] == 1 and state["stream"] == {"epoch": 0, "consumed": 1}
    stream = _Stream(_batches(3))
    train(_config(tmp_path, max_steps=5, **cfg), _factory(stream), stream_state=stream.state_dict)
    assert stream.loaded == [{"epoch": 0, "consumed": 1}]
    params, state = _trainable(tmp_path)
    assert state["step"] == 5
    for k, v in uninterrupted.items():
        assert torch.equal(v, params[k]), k


def _ddp_worker(rank, world, port, run_dir, out_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        # Each rank sees different data, as with a rank-sharded stream.
        batches = _batches(2, offset=10 * rank)
        model = train(_config(run_dir, epochs=1, max_steps=2, device="cpu"),
                      lambda e, s: batches)["model"]
        params = [p.detach() for p in model.parameters() if p.requires_grad]
        torch.save(params, os.path.join(out_dir, f"rank{rank}.pt"))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_ddp_two_processes_keep_params_identical(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    run_dir = tmp_path / "run"
    mp.spawn(_ddp_worker, args=(2, port, str(run_dir), str(tmp_path)), nprocs=2, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    assert len(ranks[0]) > 0
    for a, b in zip(*ranks):
        assert torch.equal(a, b)
    # Only rank 0 logs, once per step.
    assert [r["step"] for r in _metrics(run_dir)] == [1, 2]


def test_config_switches_reach_model_and_loss():
    cfg = _config("unused", no_automask=True, no_min_reprojection=True, no_ssim=True, scales=4,
                  pose_level="p3", pose_kernels=(7, 5, 3, 7), finetune_encoder=True)
    loss, model = cfg.loss_config(), cfg.model_config()
    assert (loss.no_automask, loss.no_min_reprojection, loss.no_ssim, loss.scales) == (True, True, True, 4)
    assert loss.smoothness_weight == 1e-3
    assert (model.scales, model.pose_level, model.pose_kernels) == (4, "p3", (7, 5, 3, 7))
    assert model.finetune_encoder and not model.pretrained
    defaults = TrainConfig(run_dir="unused")
    assert (defaults.lr, defaults.batch_size, defaults.lr_step, defaults.lr_gamma,
            defaults.epochs) == (2e-5, 4, 15, 0.1, 25)
    assert defaults.pretrained and defaults.maskrcnn_weights == "coco"


def _eval_and_train_losses(run_dir, steps: int, norm: bool = True, **kw) -> tuple[float, float]:
    """Loss of the batch a short run trained on, with the trained network in eval mode (BatchNorm's running
    statistics, as eval, infer and validation use it) and in train mode (the batch's own statistics). `norm`: the
    statistics recomputed over that batch before the last checkpoint, as train_from_mix has it; else the
    running average alone."""
    import copy

    from simvodis_data.model.train import loss_for_batch

    batch = _batches(1, batch_size=2)
    cfg = _config(run_dir, epochs=1, max_steps=steps, log_every=1000, **kw)
    model = train(cfg, lambda epoch, state: batch * steps,
                  norm_batches_factory=(lambda: batch) if norm else None)["model"]
    losses = []
    with torch.no_grad():
        for net in (model.eval(), copy.deepcopy(model).train()):  # a copy: train mode moves the statistics
            loss, _ = loss_for_batch(net, batch[0], cfg.loss_config(), False, torch.Generator().manual_seed(0))
            losses.append(float(loss["loss"]))
    return losses[0], losses[1]


def test_a_short_run_evaluates_on_statistics_of_its_own_weights(tmp_path):
    """30 steps at lr 1e-4: the trained network in eval mode gives the loss it gives in train mode. With the
    official decoder's momentum 0.01 and no recomputation the running statistics are ~100 steps behind, and eval
    mode's loss is 2.3x train mode's (the slow test below; benchmarks/RESULTS.md, Learning, round 4): the guard
    that a short run evaluates what it trained."""
    evaluated, trained = _eval_and_train_losses(tmp_path, 30)
    assert abs(evaluated / trained - 1) <= 0.05, (evaluated, trained)


@pytest.mark.slow
@pytest.mark.parametrize("momentum, caught", [(0.01, True), (0.1, False)])
def test_the_statistics_guard_catches_stale_statistics(tmp_path, momentum, caught):
    """The running average alone: the official 0.01 is caught (2.3x), the trainer's 0.1 passes (0.96x)."""
    evaluated, trained = _eval_and_train_losses(tmp_path, 30, norm=False, bn_momentum=momentum)
    assert (abs(evaluated / trained - 1) > 0.2) == caught, (evaluated, trained)


@pytest.fixture(scope="module")
def small_mix(tum_sequence, tmp_path_factory):
    """tum_sequence at 64x32 (every 0.1 s a triplet), mixed: 28 triplets."""
    from simvodis_data.pipeline.ingest.run import IngestOptions, ingest
    from simvodis_data.pipeline.mix import mix
    from simvodis_data.pipeline.mix.recipes import load_recipe

    tmp = tmp_path_factory.mktemp("small_mix")
    ingest("tum", [tum_sequence], tmp / "data", IngestOptions(size=(64, 32), triplet_dt=0.1, split="train"),
           progress=False)
    recipe = tmp / "tum.toml"
    recipe.write_text('name = "tum"\n[[source]]\ndataset = "tum"\n')
    mix(load_recipe(recipe), tmp / "data", tmp / "mix", seed=0, scheduler="threads", progress=False)
    return tmp / "mix"


def _streamed_samples(mix_dir, epochs: int, batch_size: int) -> dict:
    """(epoch, row) -> (frames, K) of every sample the stream yields in-process, augmented as for training."""
    from simvodis_data.pipeline.stream.loader import TripletStream

    stream = TripletStream(mix_dir, shuffle=True, seed=0, augment=True, batch_size=batch_size)
    out = {}
    for epoch in range(epochs):
        stream.set_epoch(epoch)
        for batch in stream.loader(num_workers=0):
            for i, row in enumerate(batch["index"].tolist()):
                out[epoch, row] = (batch["frames"][i].clone(), batch["K"][i].clone())
    return out


@pytest.mark.slow
@pytest.mark.parametrize("workers", [0, 2])
def test_the_trainer_steps_on_exactly_the_batches_the_stream_yields(small_mix, tmp_path, monkeypatch, workers):
    """Frames (augmented, flipped), K and rows of every step, with the stream's workers and batch buffers and
    without, against the stream's own in-process samples; and a batch does not change while its step runs."""
    from simvodis_data.model import train as train_module
    from simvodis_data.pipeline.cli.training import train_from_mix

    seen, step = [], train_module._Run.train_step

    def spy(run, batch):
        before = {k: v.clone() for k, v in batch.items() if torch.is_tensor(v)}
        out = step(run, batch)
        assert all(torch.equal(before[k], batch[k]) for k in before), "a batch changed during its step"
        seen.append((run.epoch, before))
        return out

    monkeypatch.setattr(train_module._Run, "train_step", spy)
    cfg = _config(tmp_path / "run", epochs=2, batch_size=4, log_every=1000, val_batches=0)
    train_from_mix(str(small_mix), cfg, workers=workers)
    reference = _streamed_samples(small_mix, 2, 4)
    rows = [(epoch, row) for epoch, batch in seen for row in batch["index"].tolist()]
    assert sorted(rows) == sorted(reference), "every row of both epochs, once"
    flipped = 0
    for epoch, batch in seen:
        for i, row in enumerate(batch["index"].tolist()):
            frames, K = reference[epoch, row]
            assert torch.equal(batch["frames"][i], frames) and torch.equal(batch["K"][i], K), (epoch, row)
            assert torch.allclose(batch["inv_K"][i], torch.linalg.inv(K), atol=1e-5)
            flipped += bool(K[0, 2] != reference[1 - epoch, row][1][0, 2])
    assert flipped > 0  # the flips differ from one epoch to the next: the comparison sees them


def test_a_full_disk_during_a_checkpoint_is_one_line_and_keeps_the_old_one(tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple
    from pathlib import Path

    from simvodis_data.core.errors import InputError
    from simvodis_data.model import train as trainmod

    train(_config(tmp_path, epochs=1, max_steps=1), lambda e, s: _batches(2))
    last = tmp_path / "checkpoints" / "last.pt"
    before = last.read_bytes()

    def full(state, f):  # what torch does when the disk fills under its zip writer
        Path(f).write_bytes(b"x" * 10)
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0")

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(trainmod.torch, "save", full)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(1 << 30, 1 << 30, 4096))
    with pytest.raises(InputError, match="no space left on the device"):
        train(_config(tmp_path, epochs=1, max_steps=2), lambda e, s: _batches(2))
    assert last.read_bytes() == before and sorted(p.name for p in last.parent.iterdir()) == ["last.pt"]


def test_a_dataloader_worker_killed_between_steps_checkpoints_then_one_line(tmp_path):
    from simvodis_data.core.errors import InputError
    from simvodis_data.model.checkpoint import find_checkpoint

    def batches(epoch, state):
        yield from _batches(2)
        raise RuntimeError("DataLoader worker (pid 4242) is killed by signal: Killed. ")  # torch's words

    with pytest.raises(InputError, match=r"pid 4242.*checkpointed at step 2") as err:
        train(_config(tmp_path, epochs=1), batches)
    assert "\n" not in str(err.value)
    assert torch.load(find_checkpoint(tmp_path), weights_only=True, mmap=True)["step"] == 2
