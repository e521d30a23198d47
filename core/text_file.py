"""A user's small text file read whole: a regular file (core/inputs.py), refused before reading when too large,
one error line for each way it can be wrong (missing, a folder, a device or FIFO, not UTF-8), naming the file.
Trajectory files and mix recipes use it."""
from __future__ import annotations

from pathlib import Path

from .errors import InputError
from .inputs import read_whole


def read_text_file(path: Path, limit: int, what: str) -> str:
    """The file's text (line ends as written: a caller counts lines at \\n, as editors do); `what` names the kind
    of file in the errors ("trajectory file", "TOML recipe")."""
    data = read_whole(path, limit, what)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(path, f"not a {what}: not UTF-8 text") from None
