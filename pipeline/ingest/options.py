"""The options of an ingest and their checks, made before any file is read (infer checks its camera options
with the same rules and messages)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from ...core.errors import UsageError, flag
from ...core.options import at_least, flag_of, numbers, one_of, option, problems

FRAME_SPLITS = ("train", "val", "test")  # the split a stored frame has (frames.parquet's `split`)
SIZE = (640, 192)  # stored W, H by default (the paper's): ingest's --size and infer's for videos and folders


def parse_size(text: str) -> tuple[int, int]:
    """`640x192` -> (640, 192)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UsageError(f"--size wants WIDTHxHEIGHT, e.g. 640x192; got {text!r}") from None
    if w < 16 or h < 16 or w > 8192 or h > 8192:
        raise UsageError(f"--size {text} is out of range (16 to 8192 pixels a side)")
    return w, h


def show_size(size: tuple[int, int]) -> str:
    return "{}x{}".format(*size)


def _min_motion(text: str) -> tuple[float, float]:
    try:
        return numbers(float, 2)(text)
    except ValueError:
        raise UsageError(f"--min-motion wants METRES,DEGREES (two numbers), got {text!r}") from None


def seconds(dt: float) -> str | None:
    return None if math.isfinite(dt) and dt > 0 else "must be a positive number of seconds"


def _motion(pair: tuple[float, float]) -> str | None:
    return None if all(math.isfinite(v) and v >= 0 for v in pair) else "wants two numbers of at least 0"


@dataclass
class IngestOptions:
    """The options every ingest shares, one declaration each (core/options.py): `ingest DATASET`'s flags are built
    from them (pipeline/cli/ingest.py) beside the adapter's own OPTIONS, which travel in `extra`."""

    size: tuple[int, int] = option(SIZE, "Stored WIDTHxHEIGHT (416x128 works too).", parse=parse_size,
                                   show=show_size)
    fit: str = option("crop", "crop: centre-crop to the aspect, then resize; resize: squash.",
                      check=one_of("crop", "resize"))
    triplet_dt: float | None = option(None, "Triplet step in seconds (default: the adapter's).", check=seconds)
    split: str = option("train", "Split of frames that no standard split list names.", check=one_of(*FRAME_SPLITS))
    min_motion: tuple[float, float] = option((0.01, 0.5), "Static filter: metres,degrees between centre and a "
                                                          "neighbour.", parse=_min_motion, check=_motion)
    on_error: str = option("fail", "fail: stop at the first bad frame; skip: skip bad frames, report them.",
                           check=one_of("fail", "skip"))
    max_skipped: float = option(0.5, "With --on-error skip: fail a sequence if more than this fraction of its frames "
                                     "are bad (0-1).", check=lambda v: None if 0 <= v <= 1 else "must be a fraction "
                                                                                             "from 0 to 1")
    allow_no_triplets: bool = option(False, "Succeed even when no triplet is formed (a frames-only store, e.g. for "
                                            "depth evaluation).")
    overwrite: bool = option(False, "Replace a complete store at the target.")
    workers: int = option(2, "Parallel workers (threads, or Dask workers).", check=at_least(1))
    scheduler: str | None = option(None, "threads | processes (local Dask cluster) | a Dask scheduler address "
                                         "(default: a local cluster of --workers processes when there are several "
                                         "sequences and --workers is above 1, else threads in this process).")
    sequences: list[str] | None = option(None, "Comma-separated sequence names to ingest (default: all).",
                                         parse=lambda text: [name for name in text.split(",") if name])
    extra: dict = field(default_factory=dict)  # the adapter's own options by name (its OPTIONS), not declared here


def check_adapter_options(adapter, extra: dict) -> None:
    """The adapter's own options (`extra`: name -> value; unset ones are None, False or ()): none it does not
    take. Ingest and infer (videos, image folders) check them the same way, with the same messages."""
    allowed = {o.name for o in adapter.OPTIONS}
    unknown = [k for k, v in extra.items() if v not in (None, False, ()) and k not in allowed]
    if unknown:
        raise UsageError(f"{adapter.NAME} takes no {', '.join(map(flag, unknown))} (it takes: "
                         f"{', '.join(map(flag, sorted(allowed))) or 'no extra options'})")


def check_ingest_options(adapter, options: IngestOptions) -> None:
    """The common options (their declared checks, named by flag) and the adapter's own, before any file is read."""
    check_adapter_options(adapter, options.extra)
    for problem in problems(options, flag_of):
        raise UsageError(problem)


def check_dt(dt: float) -> None:
    if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and seconds(dt) is None):
        raise UsageError(f"--triplet-dt must be a positive number of seconds, got {dt}")
