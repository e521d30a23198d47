"""What `infer` settles before torch and the network are imported: the options checked, OUT and the --rerun file
refused when they exist, the source opened and sampled, and the defaults a run brings (the size, triplet step and
environment of the mix it trained on). So every usage error comes back at once, not after the model has loaded.
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ... import adapters
from ...core.durable import local_folder
from ...core.errors import ExistingOutput, InputError, MissingExtra, UsageError
from ...core.options import at_least, between, device_name, flag_of, one_of, option, problems
from ...core.run_folder import CHECKPOINTS, run_file, run_of
from ..ingest.options import SIZE, parse_size, seconds, show_size
from .source import Source, open_source

TOOL = "simvodis-data infer"
STEP_AGREEMENT = 0.01  # sequences whose triplet steps differ by less than this share have one step
TRIPLET_FILTERS = {"min_flow"}  # video and folder options that only filter the triplets ingest stores


@dataclass
class InferOptions:
    """`infer`'s options, one declaration each (core/options.py): its flags are built from them; the camera of a
    video or folder comes from those adapters' own options, as `ingest video|folder` takes them."""

    run: str | Path | None = option(None, "A training run folder: its last checkpoint.", flag="--run")
    checkpoint: str | Path | None = option(None, "A checkpoint file.", flag="--checkpoint")
    sequence: str | None = option(None, "The sequence of an ingested DATA/<dataset>.")
    size: tuple[int, int] | None = option(None, "Video/folder: WIDTHxHEIGHT the network sees (default: the size the "
                                                "run trained on, else {}).".format(show_size(SIZE)), parse=parse_size,
                                          show=show_size)
    fit: str = option("crop", "Video/folder: crop (centre-crop to the aspect, then resize) or resize.",
                      check=one_of("crop", "resize"))
    triplet_dt: float | None = option(None, "Triplet step in seconds (default: the run's, else by --environment, or "
                                            "the store's).", check=seconds)
    camera: dict = field(default_factory=dict)  # intrinsics, calib, fov, fps, environment: the video and folder
    # adapters' own options (CAMERA), as `ingest video|folder` takes them
    score: float = option(0.7, "Keep detections scoring at least this (SimVODIS's demo threshold).",
                          check=between(0.0, 1.0))
    max_detections: int = option(100, "At most this many detections per frame (the best scoring; Mask R-CNN's own "
                                      "default).", check=at_least(1))
    device: str = option("auto", "auto (CUDA when present) | cpu | cuda | cuda:N.", check=device_name)
    batch_size: int = option(4, "Frames per backbone call.", check=at_least(1))
    rerun: str | Path | None = option(None, "Also write a Rerun recording (needs the `rerun` extra).", flag="--rerun")
    overwrite: bool = option(False, "Replace an OUT (and --rerun file) that infer wrote before.")
    progress: bool = option(True, "No progress bar.", flag="--quiet")


def camera_options() -> list:
    """The camera options of videos and image folders: the video and folder adapters' own (their adapters.base
    Option), less those that only filter the triplets ingest stores (infer uses every triplet)."""
    options = {o.name: o for name in ("video", "folder") for o in adapters.get(name).OPTIONS}
    return [o for name, o in options.items() if name not in TRIPLET_FILTERS]


@dataclass
class Plan:
    """Everything infer needs before the network: where to write, what to read, which frames."""

    out: Path
    partial: Path
    rerun: Path | None
    source: Source
    rows: np.ndarray  # the sampled source frames
    dt: float  # the triplet step used
    trained_on: dict  # size, triplet_dt, environment of the run's training mix, where known


def plan(source: str | Path, out: str | Path, options: InferOptions,
         warn: Callable[[str], None] | None = None) -> Plan:
    """Check everything that can be checked without the network; a UsageError or InputError names what is wrong.
    `warn` gets one line when an explicit --size differs from the size the run trained on."""
    warn = warn or (lambda line: print(line, file=sys.stderr))
    check_infer_options(options)
    out = local_folder(out, "infer")
    refuse_existing(out, options.overwrite)
    rerun = None if options.rerun is None else Path(options.rerun).expanduser()
    if rerun is not None:
        refuse_existing_file(rerun, options.overwrite)
        import_rerun()
    checkpoint_path(options.run, options.checkpoint)
    trained = trained_on(options.run, options.checkpoint)
    path = Path(source).expanduser()
    size, camera = options.size, dict(options.camera)
    if not _is_store(path):
        if size is None:
            size = trained.get("size")
        elif trained.get("size") and tuple(size) != tuple(trained["size"]):
            W, H = trained["size"]
            warn(f"warning: --size {size[0]}x{size[1]} differs from the {W}x{H} the run trained on; the network "
                 "never saw this size")
        if camera.get("environment") is None and trained.get("environment"):
            camera["environment"] = trained["environment"]
    src = open_source(path, options.sequence, size, options.fit, camera)
    if src.path.resolve().is_relative_to(out.resolve()):
        raise UsageError(f"{src.path}: lies inside the output folder {out}; give another --out")
    dt = options.triplet_dt if options.triplet_dt is not None else trained.get("triplet_dt", src.default_dt)
    rows = src.sample(float(dt))
    return Plan(out, out.with_name(out.name + ".partial"), rerun, src, rows, float(dt), trained)


def trained_on(run: str | Path | None, checkpoint: str | Path | None) -> dict:
    """The size (W, H), triplet step and environment of the mix the run trained on, from its run.json and
    mix.json; each key only where the files say it (a step only when all the mix's sequences share one, an
    environment only when the mix has one)."""
    folder = Path(run).expanduser() if run is not None else run_of(Path(checkpoint).expanduser())
    try:
        mix = Path(json.loads(run_file(folder).read_text())["mix"]).expanduser()
        info = json.loads((mix / "mix.json").read_text())
    except (OSError, ValueError, KeyError, TypeError):  # a moved mix, a URL, a bare checkpoint: no mix
        return _checkpoint_size(checkpoint)
    found = {}
    if _pair(info.get("size")):
        found["size"] = tuple(int(v) for v in info["size"])
    envs = (info.get("counts") or {}).get("environments") or {}
    if isinstance(envs, dict) and len(envs) == 1:
        found["environment"] = str(next(iter(envs)))
    steps = [float(v) for entry in (info.get("sources") or {}).values() if isinstance(entry, dict)
             for v in (entry.get("triplet_dt") or {}).values() if isinstance(v, (int, float)) and v > 0]
    if steps and max(steps) - min(steps) <= STEP_AGREEMENT * min(steps):
        found["triplet_dt"] = float(np.median(steps))
    return found


def _checkpoint_size(checkpoint: str | Path | None) -> dict:
    """{"size": (W, H)} from a bare checkpoint that records it (an imported release's trained size), else {}."""
    if checkpoint is None:
        return {}
    from ...model.checkpoint import trained_size

    size = trained_size(Path(checkpoint).expanduser())
    return {} if size is None else {"size": size}


def _pair(value) -> bool:
    return isinstance(value, list) and len(value) == 2 and all(isinstance(v, int) and v > 0 for v in value)


def _is_store(path: Path) -> bool:
    """An ingested DATA/<dataset>, as infer_source.open_source tells it apart (it has its own size and camera)."""
    return (path / "ingest.json").is_file() or (path / "store.zarr").exists()


def checkpoint_path(run: str | Path | None, checkpoint: str | Path | None) -> None:
    """The checks of model.checkpoint.find_checkpoint that need no torch: which checkpoint loads is its job."""
    if (run is None) == (checkpoint is None):
        raise UsageError("give one of --run RUN or --checkpoint FILE")
    if checkpoint is not None and not Path(checkpoint).expanduser().is_file():
        raise InputError(Path(checkpoint).expanduser(), "no such checkpoint file")
    if run is not None:
        folder = Path(run).expanduser()
        if not folder.is_dir():
            raise InputError(folder, "no such run folder")
        if not any((folder / CHECKPOINTS).glob("*.pt")):
            raise InputError(folder, f"run folder without a checkpoint ({CHECKPOINTS}/ holds no .pt file; has it "
                                     "trained a step?)")


def check_infer_options(options: InferOptions) -> None:
    """Each option's declared check, named by its flag."""
    for problem in problems(options, flag_of):
        raise UsageError(problem)


def import_rerun() -> None:
    try:
        import rerun  # noqa: F401
    except ImportError:
        raise MissingExtra("--rerun needs rerun-sdk, the optional extra `rerun`: "
                           "pip install 'simvodis-data[rerun]'") from None


def is_ours(out: Path) -> bool:
    try:
        return json.loads((out / "summary.json").read_text()).get("tool") == TOOL
    except (OSError, ValueError, AttributeError):
        return False


def refuse_existing(out: Path, overwrite: bool) -> None:
    """An existing OUT is kept unless --overwrite, and even then only one that infer wrote (or an empty folder)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise UsageError(f"{out}: exists and is not a folder")
    if not overwrite:
        raise ExistingOutput(out, "already exists; pass --overwrite to replace it")
    if any(out.iterdir()) and not is_ours(out):
        raise UsageError(f"{out}: holds files infer did not write; move them away or give another --out")


def refuse_existing_file(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise ExistingOutput(path, "already exists; pass --overwrite to replace it")
    if path.is_dir():
        raise UsageError(f"{path}: is a folder; --rerun wants a file name (FILE.rrd)")

