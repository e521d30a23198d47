"""The project's one input error: what the CLI prints as a single line and exit code 2.

It lives here, outside adapters/, so that every room (adapters, ingest, mix, evaluation, inference) raises the
same error without importing another room's code.
"""
from __future__ import annotations

import os


class InputError(Exception):
    """Bad input (a dataset file, a run, a predictions array). `str()` is one line naming the file (and line)."""

    def __init__(self, path: str | os.PathLike, message: str, line: int | None = None):
        self.path = str(path)
        self.line = line
        self.message = message
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")

    def __reduce__(self):  # survive pickling across Dask worker processes
        return InputError, (self.path, self.message, self.line)
