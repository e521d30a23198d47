"""`simvodis-data download DATASET [ITEMS…] --to DIR` (pipeline/download.py does the work)."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from ...core.errors import InputError


def command(dataset: str = typer.Argument(..., help="kitti, tum or 7scenes (the lists in manifests/downloads/)."),
            items: Optional[List[str]] = typer.Argument(None, help="What to fetch: KITTI drives (2011_09_26_drive_0001) "
                                                        "or dates' calibration (2011_09_26_calib), TUM sequences "
                                                        "(fr1/desk), 7-Scenes scenes (chess); none: the whole list."),
            to: Path = typer.Option(..., "--to", help="Folder the archives go to (made if missing)."),
            split: Optional[str] = typer.Option(None, help="What a standard split needs: kitti eigen_zhou | eigen | "
                                                           "eigen_benchmark, tum simvodis."),
            mirror: Optional[str] = typer.Option(None, help="Base URL put in place of the publisher's (a mirror)."),
            dry_run: bool = typer.Option(False, "--dry-run", help="Print the URLs and sizes (GB), fetch nothing."),
            jobs: int = typer.Option(4, help="Archives fetched at once."),
            list_file: Optional[Path] = typer.Option(None, "--list", help="A download list of your own (TOML, as "
                                                                          "manifests/downloads/*.toml)."),
            quiet: bool = typer.Option(False, "--quiet", help="No progress bar.")) -> None:
    """Fetch a dataset's archives as published, resuming with HTTP Range; `ingest` reads them without unpacking."""
    from ..download import download

    try:
        download(dataset, list(items or []), to, split=split, mirror=mirror, dry_run=dry_run, jobs=jobs,
                 list_file=list_file, progress=not quiet, echo=typer.echo)
    except InputError as exc:  # one line, exit 2, as main.fail says it (importing main here would be a cycle)
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
