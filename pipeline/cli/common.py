"""What every command shares: -h beside --help, and the project's input errors as one line and exit code 2."""
from __future__ import annotations

from typing import NoReturn

import typer

from ...core.errors import InputError, one_line

# Subcommands inherit the help option names from their group's context; a command made alone names them itself.
HELP = {"help_option_names": ["-h", "--help"]}
# Only the project's input errors (core/errors.py) become one line and exit code 2: any other exception is a
# bug and keeps its traceback (exit code 1).
USER_ERRORS = (InputError,)


def fail(error: InputError | str) -> NoReturn:
    """`error: ...` on stderr and exit code 2; one line also where a path in it holds a newline (escaped)."""
    typer.echo(f"error: {one_line(str(error))}", err=True)
    raise typer.Exit(2)
