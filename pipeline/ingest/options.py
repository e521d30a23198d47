"""The options of an ingest and their checks, made before any file is read (infer checks its camera options
with the same rules and messages)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from ...core.errors import UsageError, flag

FRAME_SPLITS = ("train", "val", "test")  # the split a stored frame has (frames.parquet's `split`)
SIZE = (640, 192)  # stored W, H by default (the paper's): ingest's --size and infer's for videos and folders


@dataclass
class IngestOptions:
    size: tuple[int, int] = SIZE
    fit: str = "crop"
    triplet_dt: float | None = None  # None: the adapter's default
    split: str = "train"  # split of frames no standard list names
    min_motion: tuple[float, float] = (0.01, 0.5)  # metres, degrees
    on_error: str = "fail"  # or "skip"
    max_skipped: float = 0.5  # with on_error="skip": the largest fraction of a sequence's frames that may be bad
    allow_no_triplets: bool = False  # True: a store that gives no triplet (frames for evaluation only) is a success
    overwrite: bool = False
    workers: int = 2
    scheduler: str | None = None  # None: pipeline/cluster.py scheduler_mode (README); "threads"; "processes"; an address
    sequences: list[str] | None = None
    extra: dict = field(default_factory=dict)  # adapter-specific options by name


def check_adapter_options(adapter, extra: dict) -> None:
    """The adapter's own options (`extra`: name -> value; unset ones are None, False or ()): none it does not
    take. Ingest and infer (videos, image folders) check them the same way, with the same messages."""
    allowed = {o.name for o in adapter.OPTIONS}
    unknown = [k for k, v in extra.items() if v not in (None, False, ()) and k not in allowed]
    if unknown:
        raise UsageError(f"{adapter.NAME} takes no {', '.join(map(flag, unknown))} (it takes: "
                         f"{', '.join(map(flag, sorted(allowed))) or 'no extra options'})")


def check_ingest_options(adapter, options: IngestOptions) -> None:
    """The common options and the adapter's own, checked before any file is read."""
    check_adapter_options(adapter, options.extra)
    if options.split not in FRAME_SPLITS:
        raise UsageError(f"--split must be one of {', '.join(FRAME_SPLITS)}")
    if isinstance(options.workers, bool) or not isinstance(options.workers, int) or options.workers < 1:
        raise UsageError(f"--workers must be at least 1, got {options.workers!r}")
    if options.on_error not in ("fail", "skip"):
        raise UsageError("--on-error must be 'fail' or 'skip'")
    if options.triplet_dt is not None:
        check_dt(options.triplet_dt)
    if not (isinstance(options.max_skipped, (int, float)) and 0 <= options.max_skipped <= 1):
        raise UsageError(f"--max-skipped must be a fraction from 0 to 1, got {options.max_skipped}")


def check_dt(dt: float) -> None:
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise UsageError(f"--triplet-dt must be a positive number of seconds, got {dt}")
