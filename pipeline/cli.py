"""The `simvodis-data` command line: thin wrappers over the Python API, one line of error on bad input."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer

import adapters
from adapters.base import InputError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Ingest monocular video datasets into Zarr stores, mix them, stream them, train SimVODIS.")

USER_ERRORS = (InputError, ValueError, KeyError, FileNotFoundError, FileExistsError)


def fail(exc: BaseException) -> None:
    msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


def adapter_list() -> str:
    lines = []
    for name in adapters.names():
        a = adapters.get(name)
        extra = ", ".join(f"--{o.name}" for o in a.OPTIONS) or "none"
        lines.append(f"{name:15s} {a.ENVIRONMENT:8s} triplet step {a.DEFAULT_TRIPLET_DT:.3f} s  reads: {a.READS}\n"
                     f"{'':15s} options: {extra}")
    return "\n".join(lines)


@app.command(context_settings={"help_option_names": ["-h", "--help"]})
def ingest(
    dataset: Optional[str] = typer.Argument(None, help="Adapter name (see --list): tum, ..."),
    paths: Optional[List[Path]] = typer.Argument(None, help="Dataset folders or files, as downloaded."),
    out: Path = typer.Option(Path("data"), "--out", help="DATA folder; the store goes to DATA/<dataset>/."),
    size: str = typer.Option("640x192", help="Stored WIDTHxHEIGHT (416x128 works too)."),
    fit: str = typer.Option("crop", help="crop: centre-crop to the aspect, then resize; resize: squash."),
    triplet_dt: Optional[float] = typer.Option(None, help="Triplet step in seconds (default: the adapter's)."),
    split: str = typer.Option("train", help="Split of frames that no standard split list names."),
    min_motion: str = typer.Option("0.01,0.5", help="Static filter: metres,degrees between centre and a neighbour."),
    on_error: str = typer.Option("fail", help="fail: stop at the first bad frame; skip: skip bad frames, report them."),
    overwrite: bool = typer.Option(False, help="Replace a complete store at the target."),
    workers: int = typer.Option(2, help="Parallel workers (threads, or Dask workers)."),
    scheduler: Optional[str] = typer.Option(None, help="threads | processes (local Dask cluster) | a Dask scheduler address."),
    sequences: Optional[str] = typer.Option(None, help="Comma-separated sequence names to ingest (default: all)."),
    intrinsics: Optional[str] = typer.Option(None, help="fx,fy,cx,cy in source pixels, for an unknown camera."),
    cameras: Optional[str] = typer.Option(None, help="KITTI: cameras to ingest, e.g. 2,3."),
    labeled: Optional[Path] = typer.Option(None, help="NYU: nyu_depth_v2_labeled.mat for the 654 test frames."),
    calib: Optional[Path] = typer.Option(None, help="Video/folder: OpenCV YAML/XML or JSON calibration file."),
    fov: Optional[float] = typer.Option(None, help="Video/folder: horizontal field of view in degrees (approximate K)."),
    fps: Optional[float] = typer.Option(None, help="Folder: frame rate when file names are not times."),
    environment: Optional[str] = typer.Option(None, help="Video/folder: indoor | outdoor."),
    min_flow: Optional[float] = typer.Option(None, help="Video/folder: drop triplets with less image motion (pixels)."),
    list_: bool = typer.Option(False, "--list", help="List the adapters, what each reads, and its defaults."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Read a dataset as downloaded and write DATA/<dataset>/ (store.zarr, frames/triplets.parquet, ingest.json)."""
    if list_:
        typer.echo(adapter_list())
        return
    from pipeline.ingest import IngestOptions, StoreExistsError, ingest as run_ingest
    from pipeline.normalize import parse_size

    try:
        if not dataset or not paths:
            raise ValueError("give a dataset name and at least one path (see `simvodis-data ingest --list`)")
        trans, rot = (float(v) for v in min_motion.split(","))
        extra = {"intrinsics": intrinsics, "cameras": cameras, "labeled": labeled, "calib": calib, "fov": fov,
                 "fps": fps, "environment": environment, "min_flow": min_flow}
        options = IngestOptions(size=parse_size(size), fit=fit, triplet_dt=triplet_dt, split=split,
                                min_motion=(trans, rot), on_error=on_error, overwrite=overwrite, workers=workers,
                                scheduler=scheduler, sequences=sequences.split(",") if sequences else None,
                                extra={k: v for k, v in extra.items() if v is not None})
        summary = run_ingest(dataset, paths, out, options, progress=not quiet)
    except (*USER_ERRORS, StoreExistsError) as exc:
        fail(exc)
    c = summary["counts"]
    typer.echo(f"{out / dataset}: {c['sequences']} sequences, {c['frames']} frames, {c['triplets']} triplets; "
               f"dropped {c['dropped_static']} static triplets, skipped {c['skipped_frames']} bad frames")


@app.command()
def inspect(path: Path = typer.Argument(..., help="An ingested DATA/<dataset> folder.")) -> None:
    """Print a table of what a store holds and write a preview PNG beside it."""
    from pipeline.inspect import inspect_dataset

    try:
        typer.echo(inspect_dataset(path.expanduser()))
    except USER_ERRORS as exc:
        fail(exc)


@app.command()
def demo(out: Optional[Path] = typer.Option(None, help="Folder to keep the demo in (default: a temporary one)."),
         frames: int = typer.Option(48, help="Frames of the generated sequence.")) -> None:
    """Generate a small TUM-format sequence (no download) and run the pipeline on it."""
    from pipeline.demo import run_demo

    run_demo(out, frames, echo=typer.echo)


def main() -> None:
    app()


if __name__ == "__main__":
    sys.exit(main())
