"""The torch device a command runs on, from its --device option; the trainer, eval and infer share it without
importing one another."""
from __future__ import annotations

import torch


def pick_device(name: str) -> torch.device:
    """`auto` is the first GPU when torch sees one, else the CPU; any other name is torch's own (cpu, cuda:1)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)
