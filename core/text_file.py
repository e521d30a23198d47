"""A user's small text file read whole: refused before reading when too large, one error line for each way it
can be wrong (missing, a folder, not UTF-8), naming the file. Trajectory files and mix recipes use it."""
from __future__ import annotations

import os
from pathlib import Path

from .errors import InputError


def read_text_file(path: Path, limit: int, what: str) -> str:
    """The file's text (line ends as written: a caller counts lines at \\n, as editors do); `what` names the kind
    of file in the errors ("a trajectory file", "a TOML recipe")."""
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size > limit:
                raise InputError(path, f"{size} bytes is too large for {what}")
            data = f.read(limit + 1)
    except FileNotFoundError:
        raise InputError(path, "file is missing") from None
    except IsADirectoryError:
        raise InputError(path, f"is a folder, not {what}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(path, f"not {what}: not UTF-8 text") from None
