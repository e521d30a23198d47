"""Inputs a command reads whole (listings, trajectories, predictions, weights, recipes, calibrations): regular
files only. A device has no size to check (/dev/zero's st_size is 0, then it never ends) and a FIFO blocks the
open until a writer comes, so both are refused by what the file is, before a byte is read.
"""
from __future__ import annotations

import os
import stat
from pathlib import Path

from .errors import InputError


def regular(path: str | os.PathLike, what: str = "file") -> os.stat_result:
    """The stat of `path`, a regular file (links followed); an InputError naming it otherwise."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise InputError(path, "file is missing") from None
    except NotADirectoryError:
        raise InputError(path, "file is missing (a part of the path is not a folder)") from None
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None
    except ValueError:  # a NUL byte in the name
        raise InputError(path, "not a usable file name") from None
    if stat.S_ISDIR(st.st_mode):
        raise InputError(path, f"is a folder, not a {what}")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(path, f"is not a regular file (a device, FIFO or socket), not a {what}")
    return st


def read_whole(path: str | os.PathLike, limit: int, what: str = "file") -> bytes:
    """The bytes of regular file `path`, refused before reading when larger than `limit`. Opened without
    blocking and checked on the open file, so a FIFO put in its place after a check cannot hang the read."""
    regular(path, what)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise InputError(path, f"is not a regular file (a device, FIFO or socket), not a {what}")
        if st.st_size > limit:
            raise InputError(Path(path), f"{st.st_size} bytes is larger than any such {what} may be ({limit} bytes)")
        return f.read(limit + 1)
