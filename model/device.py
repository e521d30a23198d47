"""Which device and DDP backend a training or inference process uses, and the settings a CUDA run gets.

The rules (docs/MODEL.md, "On a GPU"):
* `auto` is CUDA when torch can use it; where an NVIDIA driver is present but torch cannot use it (an old
  driver, a CPU-only wheel) the fallback to the CPU is said in one line, not taken silently.
* `cuda` or `cuda:N` without a usable CUDA is a usage error, as is `cuda:N` under torchrun with several processes
  on the node: they would all share GPU N. `cuda` under torchrun is each process's LOCAL_RANK GPU.
* The backend follows the device the process trains on, not what the node has: NCCL for CUDA, gloo for the CPU.
"""
from __future__ import annotations

import os
import sys
from typing import Callable, Mapping, Optional

import torch

from ..core.errors import UsageError

Warn = Callable[[str], None]
NVIDIA_DRIVER = "/proc/driver/nvidia/version"  # there whenever the NVIDIA kernel driver is loaded


def print_line(line: str) -> None:
    """The default Warn: one line on stderr."""
    print(line, file=sys.stderr)


def silent(line: str) -> None:
    """A Warn that says nothing: DDP ranks other than 0, whose lines would repeat rank 0's."""


def pick_device(name: str, warn: Warn = print_line) -> torch.device:
    """`auto`, `cpu`, `cuda` or `cuda:N` -> the device, refused (UsageError) where CUDA is asked for and unusable."""
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if os.path.exists(NVIDIA_DRIVER):
            warn(f"--device auto: an NVIDIA driver is loaded but torch {torch.__version__} cannot use CUDA "
                 f"(built for CUDA {torch.version.cuda}); running on the CPU. --device cuda makes this an error")
        return torch.device("cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise UsageError(f"--device {name}: not a device (auto, cpu, cuda or cuda:N)") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise UsageError(f"--device {name}: torch {torch.__version__} cannot use CUDA here "
                             f"(built for CUDA {torch.version.cuda})")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise UsageError(f"--device {name}: this node has {torch.cuda.device_count()} CUDA device(s)")
    elif device.type != "cpu":
        raise UsageError(f"--device {name}: only cpu and cuda are supported")
    return device


def process_device(name: str, env: Optional[Mapping[str, str]] = None, rank: Optional[int] = None,
                   warn: Warn = print_line) -> torch.device:
    """The device of this process: `pick_device`'s, and where it is one of several (torchrun's WORLD_SIZE > 1,
    or `rank` given: a process group started otherwise) a CUDA device without an index is the process's own GPU:
    LOCAL_RANK's, else rank modulo the node's GPUs."""
    env = os.environ if env is None else env
    device = pick_device(name, warn)
    if device.type != "cuda" or (int(env.get("WORLD_SIZE", "1")) <= 1 and rank is None):
        return device
    local_world = int(env.get("LOCAL_WORLD_SIZE", "1"))
    if device.index is not None:
        if local_world > 1:
            raise UsageError(f"--device {name} under torchrun with {local_world} processes on this node: all of "
                             f"them would use GPU {device.index}; pass --device cuda (each takes its LOCAL_RANK's)")
        return device
    local = int(env["LOCAL_RANK"]) if "LOCAL_RANK" in env else (rank or 0) % torch.cuda.device_count()
    return torch.device("cuda", local)


def backend_for(device: torch.device) -> str:
    """The DDP backend for a process training on `device`: NCCL takes CUDA tensors only, gloo the CPU's."""
    return "nccl" if device.type == "cuda" else "gloo"


def bf16_usable(device: torch.device) -> bool:
    """Whether bf16 autocast runs natively on `device` (compute capability 8.0 on: A100, H100; not V100, T4)."""
    if device.type != "cuda":
        return False
    return torch.cuda.get_device_capability(device) >= (8, 0)


def use_amp(amp: bool, device: torch.device, warn: Warn = print_line) -> bool:
    """bf16 autocast where asked for and native; a GPU without bf16 trains in float32, said in one line."""
    if not amp or device.type != "cuda":
        return False
    if not bf16_usable(device):
        warn(f"{torch.cuda.get_device_name(device)} has no native bf16: training in float32")
        return False
    return True


def cuda_settings(device: torch.device) -> None:
    """What a CUDA process sets before building its model: its own GPU as the current one (so that side work,
    NCCL's included, never lands on GPU 0), and cuDNN's autotuner (the step's shapes are the same every step)."""
    if device.type != "cuda":
        return
    torch.cuda.set_device(device)
    torch.backends.cudnn.benchmark = True
