"""`simvodis-data train`: TripletStream over a mix feeding model.train, in one process or under torchrun.

The run folder keeps `run.json` (the mix paths and the training configuration), so `--resume RUN` needs
nothing else; model/train.py keeps the checkpoints with the stream state, so a resumed run continues from
the exact sample where it stopped.
"""
from __future__ import annotations

import dataclasses
import json
import os
import signal
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from ...core import durable
from ...core.errors import InputError
from ...core.options import from_record
from ...core.run_folder import run_file
from ..stream.loader import ShardError, TripletStream

if TYPE_CHECKING:
    from ...model.train import TrainConfig
# model.train is imported where it is used: DataLoader workers import this module for _quiet_worker and
# need none of the network (1.6 s more at every worker start).

WORKER_GRACE_S = 60  # a DataLoader worker outlives a SIGTERM by at most this long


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
    durable.write_text(run_file(run_dir), json.dumps(body, indent=1))


def load_run(run: str | Path, **overrides) -> tuple[str, str | None, int, TrainConfig]:
    """(mix, val_mix, workers, config) of a run folder, each option checked as `train` checks it; `overrides`
    that are not None replace config fields."""
    from ...model.train import TrainConfig

    path = run_file(Path(run).expanduser())
    if not path.is_file():
        raise InputError(path, "no such run to resume (start one with `simvodis-data train --mix MIX --out RUN`)")
    try:
        body = json.loads(path.read_text())
        mix, val_mix, workers = body["mix"], body["val_mix"], body["workers"]
        cfg, bad = from_record(TrainConfig, body["config"])
    except (ValueError, KeyError, TypeError, AttributeError, UnicodeDecodeError) as exc:
        why = f"{type(exc).__name__}: {exc}" if isinstance(exc, KeyError) else " ".join(str(exc).split())
        raise InputError(path, f"unreadable run file ({why}); its checkpoints are kept: `simvodis-data train "
                               f"--mix MIX --out RUN` with the run's options writes it again and resumes") from None
    if not isinstance(mix, str) or not (val_mix is None or isinstance(val_mix, str)):
        bad.append("mix and val_mix must be strings")
    if type(workers) is not int or workers < 0:
        bad.append(f"workers must be an integer of at least 0, got {workers!r}")
    if bad:
        raise InputError(path, f"run file with bad options ({'; '.join(bad[:3])}); mend them or start the run "
                               "again with `simvodis-data train --mix MIX --out RUN`")
    for name, value in overrides.items():
        if value is not None:
            setattr(cfg, name, value)
    return mix, val_mix, workers, cfg


def _quiet_worker(worker_id: int) -> None:
    """DataLoader worker setup: a signal sent to the whole process group (Ctrl-C, a scheduler's SIGTERM)
    is the main process's to handle; it stops between steps and shuts its workers down. A worker killed
    under it would fail the step in progress instead."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # SIGTERM is also how the DataLoader ends a worker that does not leave: go within the grace time.
    signal.signal(signal.SIGTERM, lambda signum, frame: signal.alarm(WORKER_GRACE_S))


def shard_error(exc: ShardError, mix: str) -> InputError:
    """A damaged mix shard as one line naming the file, also when a DataLoader worker re-raised it (its
    text is then the worker's whole traceback, whose last line is the error)."""
    last = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
    prefix = f"{ShardError.__module__}.{ShardError.__qualname__}: "
    text = last[len(prefix):] if last.startswith(prefix) else last
    path, sep, why = text.partition(": ")
    return InputError(path, why) if sep else InputError(mix, text)


def train_from_mix(mix: str, config: TrainConfig, val_mix: str | None = None, workers: int = 2,
                   storage_options: dict | None = None) -> dict:
    """Train on the mix at `mix` (local path or fsspec URL); returns model.train.train's summary."""
    from ...model.train import train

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
            return stream.loader(num_workers=workers, worker_init_fn=_quiet_worker if workers else None)

        val, val_stream = None, None
        if val_mix:
            val_stream = TripletStream(val_mix, shuffle=False, augment=False, batch_size=config.batch_size,
                                       rank=0, world_size=1, storage_options=storage_options)
            val = lambda: val_stream.loader(num_workers=0)
        try:
            return train(config, batches, val, stream_state=lambda n: stream.state_dict(consumed=n))
        except ShardError as exc:
            raise shard_error(exc, mix) from None
        finally:  # the loader's workers live across epochs: none may outlive the run, ended or failed
            stream.close()
            if val_stream is not None:
                val_stream.close()
    finally:
        if started:
            torch.distributed.destroy_process_group()
