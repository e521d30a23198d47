"""Ready for the GPU (issue 34): what a CUDA run of the trainer, the stream and infer does, in one script.

    python benchmarks/gpu_check.py                          # one CUDA GPU, at most ~8 minutes on an H100
    python benchmarks/gpu_check.py --device cpu --tiny      # CI's: a tiny network; every CUDA part says so
    python benchmarks/gpu_check.py --flops                  # only the FLOP and byte count (meta device, CPU)

No internet and no downloaded weights: random weights at the paper's shapes (R50 FPN, 640x192, batch 12, pose on P2
with the released kernels 7,5,5,3). Writes gpu_check.json (--out) with these parts:
  environment             torch, CUDA, the device's name, bf16, the size of /dev/shm
  flops                   the step's FLOPs (torch.utils.flop_counter on the meta device) and the bytes of the rest
  step                    step time and peak memory: fp32, bf16 autocast, then each speed fix added
  frozen_bn_share         the share of the forward's kernel time spent in FrozenBatchNorm2d
  amp_loss                the loss of one batch with autocast off and on
  data_wait               data_wait_frac and examples_per_s of a real run from a generated mix
  resume_cpu_checkpoint_on_cuda, nccl (world size 1 through the DDP code path), infer (frames/s)
A part that needs CUDA on a CPU run is {"skipped": "needs CUDA"}.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))  # benchmarks/infer.py's checkpoint and video

from simvodis_data.model.device import bf16_usable  # noqa: E402
from simvodis_data.model.network import ModelConfig, SimVODIS, fold_frozen_norms  # noqa: E402
from simvodis_data.model.synthetic import plane_batch  # noqa: E402
from simvodis_data.model.train import TrainConfig, loss_for_batch, to_device, train  # noqa: E402
from simvodis_data.model.losses import LossConfig, compute_losses  # noqa: E402
from simvodis_data.pipeline.stream.pool import SHM  # noqa: E402

NEEDS_CUDA = {"skipped": "needs CUDA"}
PAPER = dict(backbone="resnet50", size=(640, 192), batch=12, kernels=(7, 5, 5, 3), pose_level="p2", steps=10,
             warmup=3, run_steps=60, workers=2, frames=120, infer_frames=24)
TINY = dict(backbone="resnet18", size=(64, 32), batch=2, kernels=(3, 3, 3, 3), pose_level="p2", steps=1,
            warmup=0, run_steps=2, workers=1, frames=12, infer_frames=4)
# (name, autocast, FrozenBatchNorm folded, channels last, cudnn.benchmark): each row adds one fix to the one before
VARIANTS = (("fp32", False, False, False, False), ("bf16 autocast", True, False, False, False),
            ("bf16 + folded FrozenBN", True, True, False, False),
            ("bf16 + folded + channels_last", True, True, True, False),
            ("bf16 + folded + channels_last + cudnn.benchmark", True, True, True, True))
# H100 SXM5 (NVIDIA's datasheet): dense BF16 tensor throughput and HBM3 bandwidth.
H100_TFLOPS, H100_TBPS = 989.0, 3.35


def environment(device: torch.device) -> dict:
    shm = shutil.disk_usage(SHM) if os.path.isdir(SHM) else None
    env = {"torch": torch.__version__, "cuda": torch.version.cuda, "device": str(device),
           "cpu_cores": os.cpu_count(), "shm_total_mb": shm and shm.total / 1e6, "shm_free_mb": shm and shm.free / 1e6}
    if device.type == "cuda":
        env.update(name=torch.cuda.get_device_name(device), capability=list(torch.cuda.get_device_capability(device)),
                   bf16=bf16_usable(device), cudnn=torch.backends.cudnn.version(),
                   memory_gb=torch.cuda.get_device_properties(device).total_memory / 1e9,
                   tf32_matmul=torch.backends.cuda.matmul.allow_tf32, tf32_cudnn=torch.backends.cudnn.allow_tf32)
    return env


def _model(p: dict, device: torch.device, fold: bool = False, channels_last: bool = False) -> SimVODIS:
    torch.manual_seed(0)
    model = SimVODIS(ModelConfig(backbone=p["backbone"], pretrained=False, pose_kernels=p["kernels"],
                                 pose_level=p["pose_level"]))
    if fold:
        fold_frozen_norms(model.maskrcnn.backbone.body)
    if channels_last:
        model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    return model.to(device)


def _batch(p: dict, device: torch.device, seed: int = 0) -> dict:
    W, H = p["size"]
    batch = plane_batch(p["batch"], H, W, seed=seed)
    return to_device({k: batch[k] for k in ("frames", "K", "inv_K", "index")}, device)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# -- the step ----------------------------------------------------------------------------------------------------
def flops(p: dict) -> dict:
    """FLOPs of one training step's matmuls and convolutions (compute-bound), and the bytes every other op reads
    and writes (memory-bound), on the meta device: no memory, no weights, seconds on a CPU. The bytes are float32's;
    under bf16 autocast the network's (not the loss's) are about half."""
    from torch.utils.flop_counter import FlopCounterMode
    from torch.utils._python_dispatch import TorchDispatchMode

    class Bytes(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.total = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            if not func.is_view and func.overloadpacket not in COUNTED:
                flat = torch.utils._pytree.tree_leaves((args, kwargs, out))
                self.total += sum(t.numel() * t.element_size() for t in flat if isinstance(t, torch.Tensor))
            return out

    from torch.utils.flop_counter import flop_registry

    COUNTED = set(flop_registry)  # what FlopCounterMode counts: matmuls and convolutions, forward and backward
    W, H = p["size"]
    parts: dict[str, dict] = {}
    with torch.device("meta"):
        model = SimVODIS(ModelConfig(backbone=p["backbone"], pretrained=False, pose_kernels=p["kernels"],
                                     pose_level=p["pose_level"]))
        frames = torch.empty(1, 3, 3, H, W, dtype=torch.uint8)
        K = torch.empty(1, 3, 3)
    counter, moved = FlopCounterMode(display=False, depth=2), Bytes()
    with counter, moved:
        start = (counter.get_total_flops(), moved.total)
        feats, _ = model.encode(frames)
        marks = {"encoder (frozen, forward)": (counter.get_total_flops(), moved.total)}
        pose = model.predict_pose(feats)
        marks["pose branch forward"] = (counter.get_total_flops(), moved.total)
        depth = model.predict_depth(feats, (H, W))
        marks["depth branch forward"] = (counter.get_total_flops(), moved.total)
        out = {"disp": [d.float() for d in depth["disp"]], "T": pose["T"].float()}
        loss = compute_losses(frames.float() / 255.0, out, K, K, LossConfig())["loss"]
        marks["loss (float32)"] = (counter.get_total_flops(), moved.total)
        loss.backward()
        marks["backward (pose and depth branches)"] = (counter.get_total_flops(), moved.total)
    previous = start
    for name, mark in marks.items():
        parts[name] = {"gflop": (mark[0] - previous[0]) / 1e9, "mb_other_ops": (mark[1] - previous[1]) / 1e6}
        previous = mark
    fold_frozen_norms(model.maskrcnn.backbone.body)
    folded = Bytes()
    with folded, torch.no_grad():
        model.encode(frames)
    parts["encoder, FrozenBatchNorm folded"] = {"gflop": parts["encoder (frozen, forward)"]["gflop"],
                                                "mb_other_ops": folded.total / 1e6}
    total_flop, total_bytes = counter.get_total_flops(), moved.total
    return {"per_triplet": parts, "total_tflop": total_flop / 1e12, "total_gb_other_ops_fp32": total_bytes / 1e9,
            "h100_ms_per_triplet": {"compute_at_40pct": total_flop / (0.4 * H100_TFLOPS * 1e12) * 1e3,
                                    "memory_fp32_at_60pct": total_bytes / (0.6 * H100_TBPS * 1e12) * 1e3}}


def step_times(p: dict, device: torch.device, variant: tuple) -> dict:
    name, amp, fold, channels_last, benchmark = variant
    torch.backends.cudnn.benchmark = benchmark
    model = _model(p, device, fold, channels_last)
    optimizer = torch.optim.Adam([q for q in model.parameters() if q.requires_grad], lr=1e-5)
    batch, loss_cfg = _batch(p, device), LossConfig()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    for i in range(p["warmup"] + p["steps"]):
        _sync(device)
        start = time.perf_counter()
        losses, _ = loss_for_batch(model, batch, loss_cfg, amp)
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        optimizer.step()
        _sync(device)
        if i >= p["warmup"]:
            times.append(time.perf_counter() - start)
    torch.backends.cudnn.benchmark = False
    ms = 1000 * statistics.median(times)
    return {"variant": name, "ms": ms, "ms_per_triplet": ms / p["batch"], "loss": float(losses["loss"]),
            "peak_memory_gb": torch.cuda.max_memory_allocated(device) / 1e9 if device.type == "cuda" else None}


def step(p: dict, device: torch.device) -> dict:
    rows, skipped = [], []
    for variant in VARIANTS:
        if device.type != "cuda" and (variant[1] or variant[4]):
            skipped.append({"variant": variant[0], **NEEDS_CUDA})
            continue
        rows.append(step_times(p, device, variant))
    if device.type != "cuda":  # the CPU's own rows of the fixes that do not need CUDA
        rows += [step_times(p, device, ("fp32 + folded FrozenBN", False, True, False, False)),
                 step_times(p, device, ("fp32 + folded + channels_last", False, True, True, False))]
    return {"batch": p["batch"], "size": list(p["size"]), "backbone": p["backbone"], "rows": rows,
            "skipped_rows": skipped}


@contextmanager
def _named_frozen_bn():
    """Every FrozenBatchNorm2d forward as a profiler range named FrozenBatchNorm2d."""
    from torchvision.ops.misc import FrozenBatchNorm2d

    forward = FrozenBatchNorm2d.forward

    def named(self, x):
        with torch.profiler.record_function("FrozenBatchNorm2d"):
            return forward(self, x)
    FrozenBatchNorm2d.forward = named  # type: ignore[method-assign]
    try:
        yield
    finally:
        FrozenBatchNorm2d.forward = forward  # type: ignore[method-assign]


def frozen_bn_share(p: dict, device: torch.device) -> dict:
    """The share of the forward pass's kernel time (CUDA; on a CPU its op time) spent in FrozenBatchNorm2d."""
    from torch.profiler import ProfilerActivity, profile

    model, batch = _model(p, device), _batch(p, device)
    amp = device.type == "cuda" and bf16_usable(device)
    with torch.no_grad(), _named_frozen_bn():
        for _ in range(2):  # warm-up
            loss_for_batch(model, batch, LossConfig(), amp)
        _sync(device)
        activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
        with profile(activities=activities) as prof:
            loss_for_batch(model, batch, LossConfig(), amp)
            _sync(device)
    events = prof.key_averages()
    if device.type == "cuda":
        total = sum(e.self_device_time_total for e in events)
        bn = sum(e.device_time_total for e in events if e.key == "FrozenBatchNorm2d")
    else:
        total = sum(e.self_cpu_time_total for e in events)
        bn = sum(e.cpu_time_total for e in events if e.key == "FrozenBatchNorm2d")
    return {"share": bn / max(total, 1e-9), "frozen_bn_ms": bn / 1000, "total_ms": total / 1000,
            "clock": "kernel time" if device.type == "cuda" else "CPU op time", "amp": amp}


def amp_loss(p: dict, device: torch.device) -> dict:
    model, batch = _model(p, device), _batch(p, device, seed=1)
    gen = lambda: torch.Generator(device).manual_seed(0)  # noqa: E731 (the same tie-break noise)
    with torch.no_grad():
        fp32 = float(loss_for_batch(model, batch, LossConfig(), False, gen())[0]["loss"])
        if device.type != "cuda":
            return {"fp32": fp32, "bf16": NEEDS_CUDA}
        bf16 = float(loss_for_batch(model, batch, LossConfig(), True, gen())[0]["loss"])
    return {"fp32": fp32, "bf16": bf16, "relative_difference": abs(bf16 - fp32) / abs(fp32)}


# -- runs through the trainer's own paths ---------------------------------------------------------------------------
def _config(p: dict, run: Path, device: str, **kw) -> TrainConfig:
    base = dict(run_dir=str(run), epochs=1000, batch_size=p["batch"], backbone=p["backbone"], pretrained=False,
                pose_kernels=p["kernels"], pose_level=p["pose_level"], device=device, progress=False,
                keep_epoch_checkpoints=False, val_images=1, log_every=10)
    return TrainConfig(**{**base, **kw})


def data_wait(p: dict, device: torch.device, work: Path) -> dict:
    from simvodis_data.pipeline.cli.demo import demo_mix
    from simvodis_data.pipeline.cli.training import train_from_mix

    mix = demo_mix(work / "demo", p["frames"], p["size"], echo=lambda line: None, progress=False)
    run = work / "wait_run"
    start = time.perf_counter()
    train_from_mix(str(mix), _config(p, run, str(device), max_steps=p["run_steps"]), workers=p["workers"])
    wall = time.perf_counter() - start
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    later = rows[1:] or rows  # the first window holds the workers' start
    return {"steps": rows[-1]["step"], "workers": p["workers"], "wall_s": wall,
            "windows": [{k: r[k] for k in ("step", "data_wait_frac", "examples_per_s")} for r in rows],
            "median_data_wait_frac": statistics.median(r["data_wait_frac"] for r in later),
            "median_examples_per_s": statistics.median(r["examples_per_s"] for r in later)}


def _batches(p: dict, n: int):
    W, H = p["size"]
    return [{k: v for k, v in plane_batch(p["batch"], H, W, seed=i).items() if k in ("frames", "K", "inv_K", "index")}
            for i in range(n)]


def resume_on_cuda(p: dict, device: torch.device, work: Path) -> dict:
    if device.type != "cuda":
        return NEEDS_CUDA
    batches, run = _batches(p, 4), work / "resume_run"
    train(_config(p, run, "cpu", max_steps=2), lambda epoch, state: batches)
    result = train(_config(p, run, str(device), max_steps=4), lambda epoch, state: batches)
    return {"resumed_from_step": 2, "step": result["step"], "loss": result["loss"]}


def nccl(p: dict, device: torch.device, work: Path) -> dict:
    if device.type != "cuda":
        return NEEDS_CUDA
    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT="29517")
    dist.init_process_group("nccl", rank=0, world_size=1)
    try:
        batches = _batches(p, 3)
        result = train(_config(p, work / "nccl_run", str(device), max_steps=3), lambda epoch, state: batches)
        return {"backend": dist.get_backend(), "step": result["step"], "loss": result["loss"]}
    finally:
        dist.destroy_process_group()


def infer_rate(p: dict, device: torch.device, work: Path) -> dict:
    import infer as infer_bench  # benchmarks/infer.py
    from simvodis_data.pipeline.infer.run import InferOptions, infer

    tiny = p is TINY
    run = infer_bench.checkpoint(work / "infer_run", p["backbone"], "p3" if tiny else "p2", p["kernels"])
    path, intrinsics = infer_bench.video(work / "walk.mp4", seconds=((p["infer_frames"] - 1) * 3 + 1) / 10)
    size = (128, 64) if tiny else p["size"]
    options = InferOptions(run=run, size=size, camera={"intrinsics": intrinsics, "environment": "indoor"},
                           device=str(device), batch_size=4, progress=False)
    summary = infer(path, work / "infer_out", options)
    return {"frames": summary["frames"], "frames_per_s": summary["frames"] / summary["seconds"],
            "time_share": summary["time_share"], "size": list(size)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--tiny", action="store_true", help="a tiny network and frames (CI's check that it runs)")
    parser.add_argument("--flops", action="store_true", help="only the FLOP and byte count")
    parser.add_argument("--out", type=Path, default=Path("gpu_check.json"))
    parser.add_argument("--threads", type=int, default=None, help="torch's CPU threads (1 on a shared machine)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    p, device = (TINY if args.tiny else PAPER), torch.device(args.device)
    report: dict = {"environment": environment(device), "parts": {}}
    parts = {"flops": lambda: flops(p)}
    if not args.flops:
        parts.update(step=lambda: step(p, device), frozen_bn_share=lambda: frozen_bn_share(p, device),
                     amp_loss=lambda: amp_loss(p, device), data_wait=lambda: data_wait(p, device, work),
                     resume_cpu_checkpoint_on_cuda=lambda: resume_on_cuda(p, device, work),
                     nccl=lambda: nccl(p, device, work), infer=lambda: infer_rate(p, device, work))
    with tempfile.TemporaryDirectory(prefix="gpu-check-") as tmp:
        work = Path(tmp)
        for name, part in parts.items():
            start = time.perf_counter()
            report["parts"][name] = result = part()
            if "skipped" not in result:
                result["seconds"] = time.perf_counter() - start
            print(f"{name}: {json.dumps(result)[:400]}", flush=True)
            args.out.write_text(json.dumps(report, indent=1))  # each part as it ends: a timeout keeps the rest
    return 0


if __name__ == "__main__":
    sys.exit(main())
