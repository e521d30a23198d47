"""What a GPU run needs that a CPU can check (issue 34): resume across generator kinds and ranks, the device and
DDP backend rules, the folded FrozenBatchNorm, float32 heads under autocast, /dev/shm too small said before any
work, data_wait_frac that counts only the wait for data, and benchmarks/gpu_check.py at a tiny size."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from torchvision.models.detection.backbone_utils import resnet_fpn_backbone
from torchvision.ops.misc import FrozenBatchNorm2d

from conftest import cli
from simvodis_data.core.errors import InputError, UsageError
from simvodis_data.model import device as devices
from simvodis_data.model import train as trainer
from simvodis_data.model.branches import PoseBranch, _disp_head
from simvodis_data.model.network import SimVODIS, fold_frozen_norms
from simvodis_data.model.train import tie_break_seed, train
from simvodis_data.pipeline.cli import training
from simvodis_data.pipeline.stream import pool
from test_stream import random_mix
from test_train import H, W, _batches, _config, _metrics

ROOT = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_thread")  # conftest: tiny tensors, one intra-op thread


# -- resume across generator kinds, per rank ----------------------------------------------------------------------
def _losses(run_dir):
    return [(r["step"], r["loss"]) for r in _metrics(run_dir)]


@pytest.mark.slow
def test_a_checkpoint_resumes_whatever_generator_state_it_holds(tmp_path):
    """A checkpoint written on CUDA held Philox's 16-byte state, one written on the CPU the Mersenne Twister's 5,056
    bytes, older ones only rank 0's: each resumes on this device as the uninterrupted run went on."""
    batches = _batches(4)
    reference = tmp_path / "reference"
    train(_config(reference, epochs=1), lambda epoch, state: batches)
    stopped = tmp_path / "stopped"
    train(_config(stopped, epochs=1, max_steps=2), lambda epoch, state: batches)
    states = {"cuda": torch.zeros(16, dtype=torch.uint8), "cpu": torch.Generator().manual_seed(5).get_state(),
              "none": None}
    for kind, generator in states.items():
        run = shutil.copytree(stopped, tmp_path / kind)
        last = run / "checkpoints" / "last.pt"
        state = torch.load(last, weights_only=True)
        state.pop("generator", None)
        if generator is not None:
            state["generator"] = generator
        torch.save(state, last)
        train(_config(run, epochs=1), lambda epoch, state: batches)
        assert _losses(run) == _losses(reference), kind


def test_every_rank_and_step_draws_its_own_tie_break_noise():
    seeds = {tie_break_seed(0, rank, step) for rank in range(8) for step in range(200)}
    assert len(seeds) == 8 * 200
    assert tie_break_seed(3, 1, 7) == tie_break_seed(3, 1, 7) != tie_break_seed(4, 1, 7)


# -- device and backend rules -------------------------------------------------------------------------------------
@pytest.fixture
def gpus(monkeypatch):
    """A node with 8 usable CUDA devices of compute capability `capability[0]`, seen by torch's queries only."""
    capability = [(9, 0)]
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 8)
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: capability[0])
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "Tesla V100")
    return capability


TORCHRUN = {"WORLD_SIZE": "8", "RANK": "3", "LOCAL_RANK": "3", "LOCAL_WORLD_SIZE": "8"}


def test_each_torchrun_process_trains_on_its_own_gpu(gpus):
    assert devices.process_device("cuda", TORCHRUN) == torch.device("cuda", 3)
    assert devices.process_device("auto", TORCHRUN) == torch.device("cuda", 3)
    assert devices.process_device("cuda", {}) == torch.device("cuda")
    assert devices.process_device("cuda", {}, rank=10) == torch.device("cuda", 2)  # a group torchrun did not start
    # one process a node may pick its GPU
    assert devices.process_device("cuda:5", {**TORCHRUN, "LOCAL_WORLD_SIZE": "1"}) == torch.device("cuda", 5)


def test_one_gpu_index_for_every_process_of_a_node_is_refused(gpus):
    with pytest.raises(UsageError, match="all of them would use GPU 0; pass --device cuda"):
        devices.process_device("cuda:0", TORCHRUN)
    with pytest.raises(UsageError, match="8 CUDA device"):
        devices.process_device("cuda:8", {})


def test_the_backend_follows_the_device_not_the_node(gpus, monkeypatch):
    assert devices.backend_for(devices.process_device("cpu", TORCHRUN)) == "gloo"
    assert devices.backend_for(devices.process_device("cuda", TORCHRUN)) == "nccl"
    joined, current = [], []
    monkeypatch.setattr(torch.distributed, "is_initialized", lambda: False)
    monkeypatch.setattr(torch.distributed, "init_process_group", lambda backend: joined.append(backend))
    monkeypatch.setattr(torch.cuda, "set_device", lambda device: current.append(device))
    for name, value in TORCHRUN.items():
        monkeypatch.setenv(name, value)
    assert training._init_distributed("cpu") and joined == ["gloo"] and current == []
    assert training._init_distributed("cuda") and joined == ["gloo", "nccl"] and current == [torch.device("cuda", 3)]


def test_a_cuda_process_makes_its_gpu_the_current_one(gpus, monkeypatch):
    current = []
    monkeypatch.setattr(torch.cuda, "set_device", lambda device: current.append(device))
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", False)
    devices.cuda_settings(torch.device("cpu"))
    assert current == [] and not torch.backends.cudnn.benchmark
    devices.cuda_settings(torch.device("cuda", 6))
    assert current == [torch.device("cuda", 6)] and torch.backends.cudnn.benchmark


def test_cuda_asked_for_where_torch_cannot_use_it_is_one_line(monkeypatch, tmp_path):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(UsageError, match="--device cuda:1: torch .* cannot use CUDA here"):
        devices.pick_device("cuda:1")
    with pytest.raises(UsageError, match="not a device"):
        devices.pick_device("gpu")
    said = []
    monkeypatch.setattr(devices, "NVIDIA_DRIVER", str(tmp_path / "absent"))
    assert devices.pick_device("auto", said.append) == torch.device("cpu") and said == []  # no GPU: nothing to say
    (tmp_path / "version").write_text("NVRM version: 390.25\n")
    monkeypatch.setattr(devices, "NVIDIA_DRIVER", str(tmp_path / "version"))
    assert devices.pick_device("auto", said.append) == torch.device("cpu")
    assert len(said) == 1 and "NVIDIA driver is loaded but torch" in said[0] and "running on the CPU" in said[0]


def test_amp_on_a_gpu_without_bf16_trains_in_float32_and_says_so(gpus):
    said = []
    assert devices.use_amp(True, torch.device("cuda", 0), said.append) and said == []
    gpus[0] = (7, 0)
    assert not devices.use_amp(True, torch.device("cuda", 0), said.append)
    assert said == ["Tesla V100 has no native bf16: training in float32"]
    assert not devices.use_amp(True, torch.device("cpu"), said.append) and len(said) == 1


# -- the network on a GPU: folded FrozenBatchNorm, channels last, float32 heads ---------------------------------------
def _random_frozen_stats(module, seed=0):
    gen = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, FrozenBatchNorm2d):
            c = m.weight.shape[0]
            m.weight.copy_(1 + 0.2 * torch.randn(c, generator=gen))
            m.bias.copy_(0.1 * torch.randn(c, generator=gen))
            m.running_mean.copy_(0.1 * torch.randn(c, generator=gen))
            m.running_var.copy_(torch.rand(c, generator=gen) + 0.5)


@pytest.mark.parametrize("backbone,eps,norms", [("resnet18", 1e-5, 20),
                                                pytest.param("resnet50", 0.0, 53, marks=pytest.mark.slow)])
def test_folded_frozen_batchnorm_computes_what_the_unfolded_did(backbone, eps, norms):
    fpn = resnet_fpn_backbone(backbone_name=backbone, weights=None, trainable_layers=0,
                              norm_layer=lambda c: FrozenBatchNorm2d(c, eps=eps)).eval()
    _random_frozen_stats(fpn)
    x = torch.randn(2, 3, 64, 96, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        before = fpn(x)
        assert fold_frozen_norms(fpn.body) == norms
        after = fpn(x)
    assert not any(isinstance(m, FrozenBatchNorm2d) for m in fpn.modules())
    for k, v in before.items():
        assert torch.allclose(after[k], v, rtol=1e-5, atol=1e-5 * float(v.abs().max())), k


def _tiny_model():
    torch.manual_seed(0)
    return SimVODIS(_config("unused").model_config()).eval()


@pytest.mark.slow
def test_the_cuda_layout_of_the_network_gives_the_same_outputs():
    """What the trainer does to the network on CUDA (folded norms, channels last), checked on the CPU."""
    model = _tiny_model()
    _random_frozen_stats(model.maskrcnn.backbone)
    frames = _batches(1, batch_size=2)[0]["frames"]
    with torch.no_grad():
        plain = model(frames, detect=False)
        fold_frozen_norms(model.maskrcnn.backbone.body)
        model.to(memory_format=torch.channels_last)
        fast = model(frames, detect=False)
    assert torch.allclose(fast["disp"][0], plain["disp"][0], atol=1e-5)
    assert torch.allclose(fast["T"], plain["T"], atol=1e-6)


def test_disparity_and_pose_come_in_float32_under_bf16_autocast():
    """The two heads alone (bf16 convolutions are slow on a CPU without bf16 instructions)."""
    gen = torch.Generator().manual_seed(0)
    pose, head = PoseBranch((3, 3, 3, 3), channels=16), _disp_head(8)
    feats, decoded = torch.randn(2, 48, 12, 12, generator=gen), torch.randn(2, 8, 20, 30, generator=gen)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        axisangle, translation = pose(feats)
        disp = head(decoded)
    assert disp.dtype == axisangle.dtype == translation.dtype == torch.float32
    # finer than bf16's steps (8 bits of mantissa): float32 sigmoids and means, not rounded ones
    assert not torch.equal(disp, disp.bfloat16().float())
    assert not torch.equal(translation, translation.bfloat16().float())


# -- /dev/shm too small ---------------------------------------------------------------------------------------------
def test_shared_memory_need_counts_every_process_of_the_node(monkeypatch, tmp_path):
    monkeypatch.setattr(pool, "free_bytes", lambda path: 500 * 2**20)
    batch = 12 * 3 * 3 * 192 * 640
    pool.check_shared_memory(10, 12, (640, 192), path=str(tmp_path))  # 10 x 13.3 MB: fits
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "8")
    with pytest.raises(InputError) as err:
        pool.check_shared_memory(10, 12, (640, 192), path=str(tmp_path))
    line = str(err.value)
    assert line.startswith(f"{tmp_path}: 500 MiB free") and f"{8 * 10 * batch / 2**20:.0f} MiB" in line
    assert "--ipc=host" in line and "--shm-size=2g" in line and "\n" not in line


@pytest.mark.slow
def test_train_with_too_little_shared_memory_is_one_line_before_any_work(monkeypatch, tmp_path):
    mix = random_mix(tmp_path / "mix", 8, 4, H=H, W=W)[0]
    monkeypatch.setattr(pool, "free_bytes", lambda path: 2**16)  # Docker's default 64 MB, at this size: 64 kB
    res = cli("train", "--mix", mix, "--out", tmp_path / "run", "--workers", "2", "--no-pretrained",
              "--backbone", "resnet18", "--pose-kernels", "3,3,3,3", "--batch-size", "2", "--device", "cpu",
              "--quiet", "--epochs", "1")
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {pool.SHM}: 0 MiB free"), res.stderr
    assert "--ipc=host" in lines[0] and "--shm-size=1g" in lines[0]
    assert not (tmp_path / "run").exists()  # no run.json a resume could take for a started run


# -- data_wait_frac -------------------------------------------------------------------------------------------------
def _fake_step(seconds):
    """A training step that takes `seconds` and computes nothing: the window's figures are all sleeps."""
    def step(self, batch):
        time.sleep(seconds)
        n = int(batch["frames"].shape[0])
        self.step, self.batches_in_epoch, self.samples_in_epoch = self.step + 1, self.batches_in_epoch + 1, \
            self.samples_in_epoch + n
        return {k: torch.tensor(1.0) for k in ("loss", "photometric", "smoothness")}, n
    return step


def _slow_stop_flag(self):
    time.sleep(0.1)  # the all-reduce of the stop flag, which under DDP waits for the GPU to finish the step
    return False


@pytest.mark.slow
def test_data_wait_frac_is_the_wait_for_data_alone(tmp_path, monkeypatch):
    """A slow step, and the sync that waits for it, are no data wait; a slow loader is."""
    batches = _batches(4)

    def slow_data(epoch, state):
        for batch in batches:
            time.sleep(0.2)
            yield batch
    monkeypatch.setattr(trainer._Run, "train_step", _fake_step(0.05))
    monkeypatch.setattr(trainer._Run, "stop_agreed", _slow_stop_flag)
    train(_config(tmp_path / "gpu_bound", epochs=1, log_every=4), lambda epoch, state: batches)
    [busy] = _metrics(tmp_path / "gpu_bound")
    monkeypatch.setattr(trainer._Run, "train_step", _fake_step(0.02))
    monkeypatch.setattr(trainer._Run, "stop_agreed", lambda self: False)
    train(_config(tmp_path / "data_bound", epochs=1, log_every=4), slow_data)
    [starved] = _metrics(tmp_path / "data_bound")
    assert busy["data_wait_frac"] < 0.1 and 0.7 < starved["data_wait_frac"] < 1.0
    assert busy["examples_per_s"] < 4 / (4 * 0.15)  # the steps' and the syncs' time is in the window


# -- benchmarks/gpu_check.py ----------------------------------------------------------------------------------------
@pytest.mark.slow
def test_gpu_check_runs_at_a_tiny_size_on_the_cpu(tmp_path):
    out = tmp_path / "gpu_check.json"
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_check.py"), "--device", "cpu", "--tiny",
                          "--threads", "1", "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["environment"]["device"] == "cpu"
    skipped = {name for name, part in report["parts"].items() if "skipped" in part}
    assert {"nccl", "resume_cpu_checkpoint_on_cuda"} <= skipped
    assert all("needs CUDA" in report["parts"][name]["skipped"] for name in skipped)
    ran = set(report["parts"]) - skipped
    assert {"step", "frozen_bn_share", "amp_loss", "data_wait", "infer"} <= ran
    assert all(row["ms"] > 0 for row in report["parts"]["step"]["rows"])
    assert report["parts"]["data_wait"]["steps"] > 0
