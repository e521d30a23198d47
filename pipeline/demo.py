"""`simvodis-data demo`: the whole pipeline on a generated sequence, no download needed."""
from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Callable

from pipeline.ingest import IngestOptions, ingest
from pipeline.inspect import inspect_dataset
from pipeline.scenegen.tum import write_tum


def run_demo(out: Path | None, frames: int = 48, echo: Callable[[str], None] = print) -> Path:
    """Generate, ingest and inspect; returns the demo folder."""
    root = Path(out) if out else Path(tempfile.mkdtemp(prefix="simvodis-demo-"))
    echo(f"demo folder: {root}")
    echo(f"rendering {frames} frames of a generated room in TUM RGB-D layout ...")
    seq = write_tum(root / "raw", frames=frames, freiburg=1, name="demo")
    ingest("tum", [seq], root / "data", IngestOptions(triplet_dt=0.2, overwrite=True))
    echo(inspect_dataset(root / "data" / "tum"))
    return root
