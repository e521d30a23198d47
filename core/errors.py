"""The project's input errors: what the CLI prints as a single line and exit code 2 (any other exception is a bug
and keeps its traceback).

It lives in core/, below adapters/ and every pipeline stage (ingest, mix, stream, evaluation, inference), so
that each raises the same error without importing another stage's code.
"""
from __future__ import annotations

import os
import re
import sys


class InputError(Exception):
    """Bad input (a dataset file, a run, a predictions array). `str()` is one line naming the file (and line);
    with path "" the message is all of it (it names what is wrong itself)."""

    def __init__(self, path: str | os.PathLike, message: str, line: int | None = None):
        self.path = str(path)
        self.line = line
        self.message = message
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}" if self.path else message)

    def __reduce__(self):  # survive pickling across Dask worker processes
        return type(self), (self.path, self.message, self.line)


# Kinds of input error that are also the builtin exception a Python caller would catch for them.
class MissingInput(InputError, FileNotFoundError):
    """An input (a dataset folder, a store, a run, a mix) that does not exist or is unfinished."""


class ExistingOutput(InputError, FileExistsError):
    """An output folder that already holds something a run must not overwrite without being told."""


class UsageError(InputError, ValueError):
    """A wrong option, argument or combination of them, or a Python API argument; the message names it."""

    def __init__(self, message: str):
        super().__init__("", message)

    def __reduce__(self):
        return type(self), (self.message,)


class UnknownName(UsageError, KeyError):
    """A name (a dataset, a variant) that is not one of those known; the message lists them."""

    def __str__(self) -> str:  # KeyError's own would quote the message
        return self.message


class MissingExtra(UsageError, ImportError):
    """An optional extra the asked-for feature needs is not installed; the message says how to install it."""


def flag(name: str) -> str:
    """An option's name as the command line spells it, for messages: min_motion -> --min-motion."""
    return "--" + name.replace("_", "-")


def warn(path: str | os.PathLike, message: str, line: int | None = None) -> None:
    """One `warning: file[:line]: message` line on stderr: input that is read, but not as it stands."""
    where = f"{path}:{line}" if line is not None else str(path)
    print(f"warning: {where}: {message}", file=sys.stderr)


def one_line(text: str) -> str:
    """An error line stays one line also when a path in it holds a newline or another control character:
    those are escaped as Python writes them (\\n, \\x1b)."""
    return re.sub(r"[\x00-\x1f\x7f]", lambda m: repr(m.group())[1:-1], text)
