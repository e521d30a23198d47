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
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import torch

from ...core import durable
from ...core.errors import InputError, UsageError
from ...core.options import from_record
from ...core.run_folder import RUN_FILE, run_file
from ..storage import location, lock
from ..storage.location import Folder
from ..stream.loader import ShardError, TripletStream

if TYPE_CHECKING:
    from ...model.config import TrainConfig
# model.train is imported where it is used: DataLoader workers import this module for _quiet_worker and
# need none of the network (1.6 s more at every worker start).

WORKER_GRACE_S = 60  # a DataLoader worker outlives a SIGTERM by at most this long


def _init_distributed(device_name: str) -> bool:
    """Join the process group torchrun describes in the environment; False when not under torchrun. The backend
    follows the device this process trains on (model/device.py), not what the node has."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or torch.distributed.is_initialized():
        return False
    from ...model.device import backend_for, cuda_settings, process_device, silent

    device = process_device(device_name, warn=silent)  # the trainer says it again, on rank 0 only
    cuda_settings(device)
    torch.distributed.init_process_group(backend_for(device))
    return True


def save_run(run_dir: str | Path, mix: str, val_mix: str | None, workers: int, config: TrainConfig,
             mix_checksums: dict | None = None) -> None:
    """run.json; `mix_checksums` (mix.json's) let a resume tell the same mix from another at the same path."""
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    body = {"mix": mix, "val_mix": val_mix, "workers": workers, "config": dataclasses.asdict(config),
            "mix_checksums": mix_checksums}
    durable.write_text(run_file(run_dir), json.dumps(body, indent=1))


def absolute(mix: str | None) -> str | None:
    """A mix as run.json keeps it: a URL as it is, a local path absolute (a resume from another folder finds it)."""
    if mix is None or location.is_url(mix):
        return mix
    return str(Path(mix).expanduser().resolve())


def mix_checksums(mix: str, storage_options: dict | None) -> dict:
    """mix.json's checksums of the mix's pixels and intrinsics: what makes it this mix."""
    from ..storage.mix_folder import read_mix_json

    sums = read_mix_json(mix, storage_options).get("checksums")
    return sums if isinstance(sums, dict) else {}


def check_run_folder(run_dir: str | Path, sums: dict) -> bool:
    """Before anything is written: RUN is new, empty, or a run of this project on the same mix (the mix.json
    checksums run.json recorded). True when it is an existing run. A file, a folder of other files, or a run of
    another mix is refused: training there would replace what it holds."""
    run = Path(run_dir)
    if run.exists() and not run.is_dir():
        raise UsageError(f"--out {run}: exists and is not a folder; give a run folder")
    # a run.json a killed start left half written (its temp name) is this project's: the same command starts again
    if not run.is_dir() or all(durable.temp_of(p.name) == RUN_FILE for p in run.iterdir()):
        return False
    if not run_file(run).is_file():
        raise UsageError(f"--out {run}: holds files that are not a training run's (no {run_file(run).name}); give "
                         "a new or empty folder")
    try:
        recorded = json.loads(run_file(run).read_text()).get("mix_checksums")
    except (ValueError, AttributeError, UnicodeDecodeError):
        recorded = None  # load_run names an unreadable run.json on --resume; a new run may write it again
    if isinstance(recorded, dict) and recorded and sums and recorded != sums:
        raise InputError(run_file(run), "this run trained on another mix (its mix.json checksums differ from "
                                        "this one's); give a new --out, or the run's own mix")
    return True


@contextmanager
def one_writer(run_dir: str | Path, rank0: bool) -> Iterator[None]:
    """The run folder's lock (`RUN.lock`, as a store's or a mix's): a second train into it stops at once."""
    if not rank0:
        yield
        return
    held = lock.acquire(Folder(str(Path(run_dir).expanduser().absolute())), "train")
    try:
        yield
    finally:
        lock.release(held)


def load_run(run: str | Path, **overrides) -> tuple[str, str | None, int, TrainConfig]:
    """(mix, val_mix, workers, config) of a run folder, each option checked as `train` checks it; `overrides`
    that are not None replace config fields."""
    from ...model.config import TrainConfig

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
    started = _init_distributed(config.device)
    rank0 = not torch.distributed.is_initialized() or torch.distributed.get_rank() == 0
    mix, val_mix = absolute(mix), absolute(val_mix)
    try:
        with one_writer(config.run_dir, rank0):
            return _train(mix, config, val_mix, workers, storage_options, rank0)
    finally:
        if started:
            torch.distributed.destroy_process_group()


def _train(mix: str, config: TrainConfig, val_mix: str | None, workers: int, storage_options: dict | None,
           rank0: bool) -> dict:
    from ...model.train import train

    sums = mix_checksums(mix, storage_options)
    # Check first, write after: a new run writes run.json at once (a run killed at any point resumes); an
    # existing one only once its checkpoint's stream state fits this stream, so a refused run leaves it as it was.
    pending = rank0

    def save() -> None:
        nonlocal pending
        if pending:
            save_run(config.run_dir, mix, val_mix, workers, config, sums)
            pending = False

    stream = TripletStream(mix, shuffle=True, seed=config.seed, augment=True, batch_size=config.batch_size,
                           storage_options=storage_options)
    stream.check_shared_memory(workers)  # before any work: past /dev/shm's size a worker dies of a bus error
    if rank0 and not check_run_folder(config.run_dir, sums):
        save()

    def batches(epoch: int, resume_state: dict | None):
        stream.set_epoch(epoch)
        if resume_state is not None:
            stream.load_state_dict(resume_state)
        save()
        return stream.loader(num_workers=workers, worker_init_fn=_quiet_worker if workers else None)

    # the same training batches every time (epoch 0's first ones, augmented): the BatchNorms' statistics
    norm_stream = TripletStream(mix, shuffle=True, seed=config.seed, augment=True, batch_size=config.batch_size,
                                rank=0, world_size=1, storage_options=storage_options)
    norm_stream.set_epoch(0)
    val, val_stream = None, None
    if val_mix:
        val_stream = TripletStream(val_mix, shuffle=False, augment=False, batch_size=config.batch_size,
                                   rank=0, world_size=1, storage_options=storage_options)
        val = lambda: val_stream.loader(num_workers=0)
    try:
        return train(config, batches, val, stream_state=lambda n: stream.state_dict(consumed=n),
                     norm_batches_factory=lambda: norm_stream.loader(num_workers=0))
    except ShardError as exc:
        raise shard_error(exc, mix) from None
    finally:  # the loader's workers live across epochs: none may outlive the run, ended or failed
        stream.close()
        norm_stream.close()
        if val_stream is not None:
            val_stream.close()
