"""`simvodis-data ingest DATASET PATHS... --out DATA`: one subcommand per adapter, built from the adapter's own
OPTIONS beside the options every ingest shares, so a new adapter module brings its options with it.

The subcommands are built when asked for (`ingest tum ...` imports the TUM adapter only); `ingest --list` and
`ingest --help` import them all.
"""
from __future__ import annotations

import inspect
from pathlib import Path
from typing import Callable, List, Optional

import typer
from typer.core import TyperGroup

from ... import adapters
from ...core.errors import one_line
from ..ingest.options import SIZE
def at_least(least: int) -> Callable:
    """An option's callback (--workers of every command): a value under `least` is one line and exit code 2 as
    the option is read, before any work (click's own range check prints a six-line box)."""

    def check(param: typer.CallbackParam, value: Optional[int]) -> Optional[int]:
        if value is not None and value < least:
            _fail(f"--{param.name.replace('_', '-')} must be at least {least}, got {value}")
        return value

    return check


def adapter_list() -> str:
    lines = []
    for name in adapters.names():
        a = adapters.get(name)
        extra = ", ".join(_flag(o.name) for o in a.OPTIONS) or "none"
        lines.append(f"{name:15s} {a.ENVIRONMENT:8s} triplet step {a.DEFAULT_TRIPLET_DT:.3f} s  reads: {a.READS}\n"
                     f"{'':15s} options: {extra}\n"
                     f"{'':15s} depth: {a.DEPTH_COST}")
    return "\n".join(lines)


def _parameter(option, hidden: bool = False) -> inspect.Parameter:
    return inspect.Parameter(option.name, inspect.Parameter.KEYWORD_ONLY, annotation=Optional[option.kind],
                             default=typer.Option(None, _flag(option.name), help=option.help, hidden=hidden))


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _common(out: str = typer.Option("data", "--out", help="DATA folder (or fsspec URL); the store goes to DATA/<dataset>/."),
            size: str = typer.Option("{}x{}".format(*SIZE), help="Stored WIDTHxHEIGHT (416x128 works too)."),
            fit: str = typer.Option("crop", help="crop: centre-crop to the aspect, then resize; resize: squash."),
            triplet_dt: Optional[float] = typer.Option(None, help="Triplet step in seconds (default: the adapter's)."),
            split: str = typer.Option("train", help="Split of frames that no standard split list names."),
            min_motion: str = typer.Option("0.01,0.5", help="Static filter: metres,degrees between centre and a neighbour."),
            on_error: str = typer.Option("fail", help="fail: stop at the first bad frame; skip: skip bad frames, report them."),
            max_skipped: float = typer.Option(0.5, help="With --on-error skip: fail a sequence if more than this fraction of its frames are bad (0-1)."),
            allow_no_triplets: bool = typer.Option(False, help="Succeed even when no triplet is formed (a frames-only store, e.g. for depth evaluation)."),
            overwrite: bool = typer.Option(False, help="Replace a complete store at the target."),
            workers: int = typer.Option(2, help="Parallel workers (threads, or Dask workers).", callback=at_least(1)),
            scheduler: Optional[str] = typer.Option(None, help="threads | processes (local Dask cluster) | a Dask scheduler address (default: a local cluster of --workers processes when there are several sequences and --workers is above 1, else threads in this process)."),
            sequences: Optional[str] = typer.Option(None, help="Comma-separated sequence names to ingest (default: all)."),
            storage_options: Optional[str] = typer.Option(None, help="JSON of fsspec storage options for a URL --out."),
            quiet: bool = typer.Option(False, "--quiet", help="No progress bar.")) -> None:
    """The options every adapter's ingest takes (a signature only: `_command` copies its parameters)."""


def _command(name: str, run: Callable[..., None]) -> Callable[..., None]:
    """The function typer turns into `ingest NAME`: PATHS, the common options, then the adapter's own."""
    adapter = adapters.get(name)
    paths = inspect.Parameter("paths", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=List[Path],
                              default=typer.Argument(..., help="Dataset folders or files, as downloaded."))
    mine = {o.name for o in adapter.OPTIONS}
    # Other adapters' options are accepted, hidden, to say whose they are instead of "no such option".
    theirs = {o.name: o for other in adapters.names() for o in adapters.get(other).OPTIONS if o.name not in mine}
    options = [_parameter(o) for o in adapter.OPTIONS] + [_parameter(o, hidden=True) for o in theirs.values()]
    common = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY)
              for p in inspect.signature(_common, eval_str=True).parameters.values()]

    def command(paths: List[Path], **values) -> None:
        slips = [_flag(n) for n in theirs if values.pop(n) is not None]
        if slips:
            _fail(f"{name} takes no {', '.join(slips)} (it takes: "
                  f"{', '.join(_flag(o.name) for o in adapter.OPTIONS) or 'no options of its own'})")
        run(name, paths, extra={n: values.pop(n) for n in mine}, **values)

    command.__signature__ = inspect.Signature([paths, *common, *options])
    command.__doc__ = f"{adapter.READS}. Writes DATA/{name}/ (store.zarr, frames/triplets.parquet, ingest.json)."
    return command


class AdapterCommands(TyperGroup):
    """`ingest`'s subcommands: the registered adapters, each built on first use."""

    run: Callable[..., None]  # set by `group`: what a subcommand calls with the parsed options

    def list_commands(self, ctx: typer.Context) -> list[str]:
        return adapters.names()

    def get_command(self, ctx: typer.Context, name: str) -> object:
        if name not in adapters.names():
            _fail(f"unknown dataset {name!r}; known: {', '.join(adapters.names())}")
        single = typer.Typer(add_completion=False)
        single.command(name, context_settings={"help_option_names": ["-h", "--help"]})(_command(name, self.run))
        return typer.main.get_command(single)


def _fail(message: str) -> None:
    typer.echo(f"error: {one_line(message)}", err=True)
    raise typer.Exit(2)


def group(run: Callable[..., None]) -> typer.Typer:
    """The `ingest` group; `run(dataset, paths, extra=..., **common options)` does the work."""
    cls = type("IngestCommands", (AdapterCommands,), {"run": staticmethod(run)})
    app = typer.Typer(cls=cls, invoke_without_command=True, add_completion=False,
                      context_settings={"help_option_names": ["-h", "--help"]},
                      help="Read a dataset as downloaded and write DATA/<dataset>/ (store.zarr, frames/triplets."
                           "parquet, ingest.json). `ingest DATASET --help` lists the adapter's own options.")

    @app.callback()
    def ingest(ctx: typer.Context,
               list_: bool = typer.Option(False, "--list", help="List the adapters: what each reads, its environment and triplet step when --environment and --triplet-dt are not given, its options and its depth.")
               ) -> None:
        if list_:
            typer.echo(adapter_list())
            raise typer.Exit()
        if ctx.invoked_subcommand is None:
            typer.echo(ctx.get_help())
            typer.echo("\nerror: give a dataset name and at least one path (see `simvodis-data ingest --list`)", err=True)
            raise typer.Exit(2)

    return app
