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
from ...core.errors import flag
from ..ingest.options import IngestOptions
from .common import HELP, fail
from .options import parameters
def at_least(least: int) -> Callable:
    """An option's callback (--workers of every command): a value under `least` is one line and exit code 2 as
    the option is read, before any work (click's own range check prints a six-line box)."""

    def check(param: typer.CallbackParam, value: Optional[int]) -> Optional[int]:
        if value is not None and value < least:
            fail(f"{flag(param.name)} must be at least {least}, got {value}")
        return value

    return check


def adapter_list() -> str:
    lines = []
    for name in adapters.names():
        a = adapters.get(name)
        extra = ", ".join(flag(o.name) for o in a.OPTIONS) or "none"
        lines.append(f"{name:15s} {a.ENVIRONMENT:8s} triplet step {a.DEFAULT_TRIPLET_DT:.3f} s  reads: {a.READS}\n"
                     f"{'':15s} options: {extra}\n"
                     f"{'':15s} depth: {a.DEPTH_COST}")
    return "\n".join(lines)


def adapter_option(option, hidden: bool = False, help_prefix: str = "") -> inspect.Parameter:
    """A keyword-only parameter for an adapter's own option (adapters.base Option): typer makes it `--name`."""
    return inspect.Parameter(option.name, inspect.Parameter.KEYWORD_ONLY, annotation=Optional[option.kind],
                             default=typer.Option(None, flag(option.name), help=help_prefix + option.help,
                                                  hidden=hidden))

def _own(out: str = typer.Option("data", "--out", help="DATA folder (or fsspec URL); the store goes to DATA/<dataset>/."),
         storage_options: Optional[str] = typer.Option(None, help="JSON of fsspec storage options for a URL --out."),
         quiet: bool = typer.Option(False, "--quiet", help="No progress bar.")) -> None:
    """The options of the command, not of the ingest (a signature only: `_command` copies its parameters)."""


def _command(name: str, run: Callable[..., None]) -> Callable[..., None]:
    """The function typer turns into `ingest NAME`: PATHS, the command's options, the options every ingest shares
    (IngestOptions' declarations), then the adapter's own."""
    adapter = adapters.get(name)
    paths = inspect.Parameter("paths", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=List[Path],
                              default=typer.Argument(..., help="Dataset folders, files or their archives (.zip, .tgz, .tar.gz, .tar; also fsspec URLs), as downloaded."))
    mine = {o.name for o in adapter.OPTIONS}
    # Other adapters' options are accepted, hidden, to say whose they are instead of "no such option".
    theirs = {o.name: o for other in adapters.names() for o in adapters.get(other).OPTIONS if o.name not in mine}
    options = [adapter_option(o) for o in adapter.OPTIONS] + [adapter_option(o, hidden=True) for o in theirs.values()]
    common = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY)
              for p in inspect.signature(_own, eval_str=True).parameters.values()] + parameters(IngestOptions)

    def command(paths: List[Path], **values) -> None:
        slips = [flag(n) for n in theirs if values.pop(n) is not None]
        if slips:
            fail(f"{name} takes no {', '.join(slips)} (it takes: "
                  f"{', '.join(flag(o.name) for o in adapter.OPTIONS) or 'no options of its own'})")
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
            fail(f"unknown dataset {name!r}; known: {', '.join(adapters.names())}")
        single = typer.Typer(add_completion=False)
        single.command(name, context_settings=HELP)(_command(name, self.run))
        return typer.main.get_command(single)


def group(run: Callable[..., None]) -> typer.Typer:
    """The `ingest` group; `run(dataset, paths, extra=..., **common options)` does the work."""
    cls = type("IngestCommands", (AdapterCommands,), {"run": staticmethod(run)})
    app = typer.Typer(cls=cls, invoke_without_command=True, add_completion=False,
                      context_settings=HELP,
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
