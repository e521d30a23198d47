"""Files that are either whole or absent, also after a power loss: every write that a later step may take
for complete goes through here (temp name unique to the process, fsync, rename, fsync of the folder).

Without the fsyncs a crash can leave the renamed name pointing at a zero-length file: the rename reaches the
disk before the data does.
"""
from __future__ import annotations

import os
import re
import uuid
from pathlib import Path

_TEMP = re.compile(r"^\.(.+)\.(\d+)\.[0-9a-f]{8}\.tmp$")


def temp_name(path: str | os.PathLike) -> Path:
    """A sibling temp name no other process or thread will pick (two writers never share a temp file)."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")


def temp_of(name: str) -> str | None:
    """The file name a temp name from `temp_name` stands for (None for any other name): a crash may leave one."""
    match = _TEMP.match(name)
    return match.group(1) if match else None


def pid_alive(pid: int) -> bool:
    """Whether process `pid` exists on this host (one we may not signal is someone else's, alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stale_temp(name: str) -> bool:
    """A temp name from `temp_name` whose writing process is gone: a killed write's leftover, safe to remove."""
    match = _TEMP.match(name)
    return bool(match) and not pid_alive(int(match.group(2)))


def fsync_file(path: str | os.PathLike) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: str | os.PathLike) -> None:
    """Make a folder's entries (a rename into it) durable. Some file systems refuse a folder fsync: fine."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def replace(tmp: str | os.PathLike, path: str | os.PathLike) -> Path:
    """Move a fully written temp file over `path` durably: fsync the data, rename, fsync the folder."""
    fsync_file(tmp)
    os.replace(tmp, path)
    fsync_dir(Path(path).parent)
    return Path(path)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` whole or not at all."""
    tmp = temp_name(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(Path(path).parent)
    return Path(path)


def write_text(path: str | os.PathLike, text: str) -> Path:
    return write_bytes(path, text.encode())


def local_folder(out: str | os.PathLike, command: str) -> Path:
    """The local folder an --out names (a file:// URL is one); any other URL is refused at once, because
    `command` writes with local libraries (OpenCV, matplotlib) that cannot write to object stores."""
    from .errors import UsageError

    text = str(out)
    # A URL that went through pathlib has lost a slash ("s3:/b/k"): a scheme is a word before ":/".
    scheme = re.match(r"([A-Za-z][A-Za-z0-9+.-]+):/", text)
    if scheme and scheme[1] == "file":
        text = "/" + text[len("file:"):].lstrip("/")
    elif scheme:
        url = re.sub(r"^([A-Za-z][A-Za-z0-9+.-]+):/+", r"\1://", text)
        raise UsageError(f"--out {url}: {command} writes to a local folder, not to a {scheme[1]}:// URL")
    return Path(text).expanduser()
