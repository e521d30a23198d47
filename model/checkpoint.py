"""A trained SimVODIS from a run folder or a checkpoint file, for evaluation and inference.

A checkpoint holds the trained branches and the training configuration; the frozen Mask R-CNN is rebuilt from
its weights source (torchvision's COCO cache or a state-dict file), or, for random weights, from the run's seed:
the trainer seeds torch right before building the network, so the same seed rebuilds the same weights.
Checkpoints are loaded with `weights_only=True`: a file that needs pickled code is refused.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from .network import IN_CHECKPOINT, SimVODIS
from .config import MODEL_FIELDS, NETWORK_FIELDS, TrainConfig
from ..core.errors import InputError, UsageError
from ..core.inputs import regular
from ..core.options import from_record
from ..core.run_folder import CHECKPOINTS, LAST, last_checkpoint, run_file, run_of

MAX_SIDE = 8192  # the largest trained size a checkpoint may name, as ingest's --size: beyond it no input can run


@dataclass
class Trained:
    model: SimVODIS          # in eval mode, on the requested device
    config: TrainConfig      # the configuration the checkpoint was trained with
    path: Path               # the checkpoint file
    step: int
    epoch: int
    size: tuple[int, int] | None = None  # (W, H) the network was trained at, where the checkpoint says it (imports)


def find_checkpoint(run: str | Path | None = None, checkpoint: str | Path | None = None) -> Path:
    """The checkpoint file named by exactly one of a run folder (its newest checkpoint that loads, see
    `newest_loadable`) or a file."""
    if (run is None) == (checkpoint is None):
        raise UsageError("give one of --run RUN or --checkpoint FILE")
    if checkpoint is not None:
        path = Path(checkpoint).expanduser()
        if not path.is_file():
            raise InputError(path, "no such checkpoint file")
        return path
    folder = Path(run).expanduser()
    if not folder.is_dir():
        raise InputError(folder, "no such run folder")
    found = newest_loadable(folder)
    if found is None:
        raise InputError(folder, f"run folder without a checkpoint ({CHECKPOINTS}/{LAST} is missing; "
                                 "has it trained a step?)")
    return found[0]


def newest_loadable(run: str | Path, warn: Callable[[str], None] | None = None) -> tuple[Path, dict] | None:
    """(path, state) of a run folder's newest checkpoint that loads: checkpoints/last.pt, else the other
    checkpoints/*.pt newest first, each file passed over named in a one-line warning (stderr by default).
    None when the run has no checkpoint; an InputError when it has some and none loads."""
    warn = warn or (lambda line: print(line, file=sys.stderr))
    last = last_checkpoint(Path(run).expanduser())
    folder = last.parent
    others = sorted((p for p in folder.glob("*.pt") if p.name != LAST and p.is_file()),
                    key=lambda p: p.stat().st_mtime_ns, reverse=True)
    candidates = ([last] if last.is_file() else []) + others
    problems = []
    for path in candidates:
        try:
            state = _read(path)
        except InputError as exc:
            problems.append(exc)
            continue
        for problem in problems:
            warn(f"warning: {problem}; using {path.name}, the newest checkpoint that loads")
        return path, state
    if problems:
        raise InputError(problems[0].path, f"{problems[0].message}; no checkpoint of this run loads "
                                           f"({len(problems)} tried), move them away to start over")
    return None


def load_trained(path: str | Path, device: str | torch.device = "cpu") -> Trained:
    """Build the network a checkpoint was trained as and load its weights; one-line InputErrors for files
    that are not such a checkpoint, or whose weights do not fit the configuration they name."""
    path = Path(path)
    state = _read(path)
    size = _size(state, path)
    config = _config(path, state)
    _check_run_config(path, config)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)  # as the trainer did: random Mask R-CNN weights come from the seed
        model = SimVODIS(config.model_config())
    _load_weights(model, state["model"], path, config.maskrcnn_weights == IN_CHECKPOINT)
    model.to(device).eval()
    return Trained(model, config, path, int(state.get("step", 0)), int(state.get("epoch", 0)), size)


def _load_weights(model: SimVODIS, weights: dict, path: Path, whole: bool) -> None:
    """A checkpoint's weights into the network it names: every branch tensor, and the Mask R-CNN's too when
    `whole` (its weights live only in the checkpoint: nothing else could rebuild them)."""
    try:
        missing, unexpected = model.load_state_dict(weights, strict=False)
    except RuntimeError as exc:  # a shape that does not fit
        first = str(exc).strip().splitlines()[-1].strip()[:200]
        raise InputError(path, f"checkpoint of another model config: {first}") from None
    wrong = unexpected or [k for k in missing if whole or not k.startswith("maskrcnn.")]
    if wrong:
        raise InputError(path, f"checkpoint of another model config: its weights do not fit its configuration "
                               f"({', '.join(wrong[:3])})")


def trained_size(path: Path) -> tuple[int, int] | None:
    """The size a checkpoint says its network trained at (an imported release records it), read without
    loading its weights; None when it records none."""
    return _size(_read(path, mmap=True), path)


def _size(state: dict, path: Path) -> tuple[int, int] | None:
    """The size the network trained at; one beyond what the network can run (eval and infer would allocate
    its input) is a damaged or hostile file."""
    size = state.get("size")
    if isinstance(size, (list, tuple)) and len(size) == 2 and all(type(v) is int and v > 0 for v in size):
        if max(size) > MAX_SIDE:
            raise InputError(path, f"trained size {size[0]}x{size[1]} is beyond {MAX_SIDE} pixels a side")
        return size[0], size[1]
    return None


def init_config(path: str | Path) -> dict:
    """The network fields (NETWORK_FIELDS: what changes the network's output) of the checkpoint `train --init`
    starts from; the training-only ones (finetune_encoder) are the new run's own."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise InputError(path, "no such checkpoint file")
    config = _config(path, _read(path, mmap=True))
    return {k: getattr(config, k) for k in NETWORK_FIELDS}


def load_init(model: SimVODIS, path: str | Path) -> None:
    """A fine-tuning run's starting weights: those of the checkpoint `train --init` names (the run was built
    with its network fields, `init_config`)."""
    path = Path(path).expanduser()
    state = _read(path)
    _load_weights(model, state["model"], path, model.cfg.maskrcnn_weights == IN_CHECKPOINT)


def _read(path: Path, mmap: bool = False) -> dict:
    regular(path, "checkpoint file")
    # torch warns (4 lines) about a raw pickle's protocol before refusing it: held back, so a refusal is our one
    # line; a file that loads gets its warnings back
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
        except Exception as exc:  # torch reports unpickling, truncation and zip errors with many types
            raise InputError(path, f"not a loadable SimVODIS checkpoint ({_why(exc)})") from None
    for w in seen:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if not isinstance(state, dict) or "model" not in state or "config" not in state:
        raise InputError(path, "not a SimVODIS checkpoint (no model weights and config)")
    return state


def _why(exc: Exception) -> str:
    """torch's reason in a few words: its weights-only refusal is a paragraph about torch versions."""
    text = str(exc).strip()
    if "Weights only load failed" in text:
        return "it holds pickled objects, not only tensors: refused, loading them could run code"
    return (text.splitlines()[0] if text else type(exc).__name__)[:160]


def _config(path: Path, state: dict) -> TrainConfig:
    """The checkpoint's training configuration, each option checked as `train` checks it."""
    raw = state["config"]
    if not isinstance(raw, dict) or "run_dir" not in raw:
        raise InputError(path, "checkpoint without a training configuration")
    config, bad = from_record(TrainConfig, raw)
    if bad:
        raise InputError(path, f"checkpoint configuration unreadable: {'; '.join(bad[:3])}")
    return config


def _check_run_config(path: Path, config: TrainConfig) -> None:
    """A checkpoint inside a run folder must be of the network that run.json describes (its NETWORK_FIELDS)."""
    record = run_file(run_of(path))
    if path.parent.name != CHECKPOINTS or not record.is_file():
        return
    try:
        run = json.loads(record.read_text())["config"]
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(record, f"unreadable run file ({exc})") from None
    mine = dataclasses.asdict(config)
    differ = [k for k in NETWORK_FIELDS if k in run and _norm(run[k]) != _norm(mine[k])]
    if differ:
        raise InputError(path, "checkpoint of another model config than its run's run.json "
                               f"({', '.join(f'{k}: {mine[k]!r} vs {run[k]!r}' for k in differ)})")


def _norm(value):
    return list(value) if isinstance(value, (list, tuple)) else value
