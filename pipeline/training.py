"""`simvodis-data train`: TripletStream over a mix feeding model.train, in one process or under torchrun.

The run folder keeps `run.json` (the mix paths and the training configuration), so `--resume RUN` needs
nothing else; model/train.py keeps the checkpoints with the stream state, so a resumed run continues from
the exact sample where it stopped.
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import torch

from model.train import TrainConfig, train
from pipeline.stream import TripletStream

RUN_FILE = "run.json"


def _init_distributed() -> bool:
    """Join the process group torchrun describes in the environment; False when not under torchrun."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or torch.distributed.is_initialized():
        return False
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    torch.distributed.init_process_group(backend)
    return True


def save_run(run_dir: str | Path, mix: str, val_mix: str | None, workers: int, config: TrainConfig) -> None:
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    body = {"mix": mix, "val_mix": val_mix, "workers": workers, "config": dataclasses.asdict(config)}
    (Path(run_dir) / RUN_FILE).write_text(json.dumps(body, indent=1))


def load_run(run_dir: str | Path) -> tuple[str, str | None, int, TrainConfig]:
    path = Path(run_dir).expanduser() / RUN_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such run to resume (start one with `simvodis-data train --mix ...`)")
    body = json.loads(path.read_text())
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    cfg = TrainConfig(**{k: v for k, v in body["config"].items() if k in fields})
    cfg.pose_kernels = tuple(cfg.pose_kernels)
    return body["mix"], body["val_mix"], int(body["workers"]), cfg


def train_from_mix(mix: str, config: TrainConfig, val_mix: str | None = None, workers: int = 2,
                   storage_options: dict | None = None) -> dict:
    """Train on the mix at `mix` (local path or fsspec URL); returns model.train.train's summary."""
    started = _init_distributed()
    try:
        if not torch.distributed.is_initialized() or torch.distributed.get_rank() == 0:
            save_run(config.run_dir, mix, val_mix, workers, config)
        stream = TripletStream(mix, shuffle=True, seed=config.seed, augment=True, batch_size=config.batch_size,
                               storage_options=storage_options)

        def batches(epoch: int, resume_state: dict | None):
            stream.set_epoch(epoch)
            if resume_state is not None:
                stream.load_state_dict(resume_state)
            return stream.loader(num_workers=workers)

        val = None
        if val_mix:
            val_stream = TripletStream(val_mix, shuffle=False, augment=False, batch_size=config.batch_size,
                                       rank=0, world_size=1, storage_options=storage_options)
            val = lambda: val_stream.loader(num_workers=0)
        return train(config, batches, val, stream_state=lambda n: stream.state_dict(consumed=n))
    finally:
        if started:
            torch.distributed.destroy_process_group()
