"""Which files a dataset read may touch, and how much of one: the input folders, confinement (no file reached
through a link out of them), a listing's file names kept inside their folder, and bounded whole-file reads."""
from __future__ import annotations

import contextlib
import contextvars
import os
from pathlib import Path
from typing import Callable, Iterable, Iterator

from .. import manifests
from ..core.errors import InputError, MissingInput
from ..core.inputs import read_whole
from . import archives


# Archives as folders (archives.py): these four are what an adapter asks of the tree instead of Path's own
# is_file / is_dir / iterdir / stat, so that a member of a mounted archive answers as an unpacked file would.
def is_file(path: str | os.PathLike) -> bool:
    try:
        return archives.kind(path) == "file"
    except KeyError:
        return os.path.isfile(path)


def is_dir(path: str | os.PathLike) -> bool:
    try:
        return archives.kind(path) == "folder"
    except KeyError:
        return os.path.isdir(path)


def listdir(path: Path) -> list[Path]:
    """The entries of a folder, sorted by name; an archive among them is given as its mount point (`x.zip:`),
    a folder to look into."""
    try:
        names = archives.children(path) if archives.split(path) else sorted(os.listdir(path))
    except OSError:
        return []
    out = []
    for name in names:
        entry = path / name
        out.append(Path(f"{entry}:") if archives.is_archive_name(name) and is_file(entry) else entry)
    return out


def file_size(path: str | os.PathLike) -> int:
    """Bytes of a file (or archive member); a missing one is an InputError."""
    if archives.split(path):
        return archives.size(path)
    try:
        return os.stat(confine(path)).st_size
    except FileNotFoundError:
        raise InputError(path, "file is missing") from None



def check_inputs(paths: list[Path]) -> None:
    """Every input (mounted: an archive as `x.zip:`) is there, before any work starts: a mistyped path or URL,
    an HTTP 404, an archive not downloaded yet or not readable as one stops the run in one line, with
    nothing written. An archive is opened here (its member index, once per process: discovery does not pay
    it again)."""
    for path in paths:
        parts = archives.split(path)
        if parts is not None:
            if parts[0].startswith(("http://", "https://")):
                _http_status(parts[0])
            archives.archive(parts[0])
        elif not os.path.lexists(path):
            what = "archive" if archives.is_archive_name(str(path)) else "file or folder"
            raise MissingInput(path, f"no such {what}")


def _http_status(url: str) -> None:
    """A URL's answer to HEAD, as one line where it is an error (fsspec says "not found" for any failure);
    a host that does not answer HEAD is left to the archive's own range requests."""
    import urllib.error
    import urllib.request

    try:
        urllib.request.urlopen(urllib.request.Request(url, method="HEAD"), timeout=60).close()
    except urllib.error.HTTPError as exc:
        if exc.code not in (405, 501):  # HEAD not allowed / not implemented
            kind = MissingInput if exc.code in (404, 410) else InputError
            raise kind(url, f"HTTP {exc.code} {exc.reason}") from None
    except (urllib.error.URLError, OSError) as exc:
        raise InputError(url, f"cannot connect: {getattr(exc, 'reason', exc)}") from None


def input_folders(paths: list[Path]) -> Iterator[Path]:
    """The input paths, expanded, each of which must be a folder: an InputError names the first that is not."""
    for path in paths:
        path = archives.mount(Path(path).expanduser())
        if not is_dir(path):
            raise InputError(path, "no such folder")
        yield path


def find_folders(paths: list[Path], holds: Callable[[Path], bool], none_here: str) -> list[Path]:
    """Each path is a folder that `holds` says is one of the dataset's, or a folder of them (an archive among them
    counts as the folder it unpacks to); `none_here` is the error for a folder that is neither."""
    found = []
    for path in paths:
        path = archives.mount(Path(path).expanduser())
        if holds(path):
            found.append(path)
        elif is_dir(path):
            # an archive among them (TUM's .tgz) holds the folder as it would unpack
            subs = [q for p in listdir(path) for q in ([p] if holds(p) or not p.name.endswith(":") else listdir(p))
                    if holds(q)]
            if not subs:
                raise InputError(path, none_here)
            found.extend(subs)
        else:
            raise InputError(path, "no such folder")
    return found


_MANIFESTS = os.path.realpath(manifests.ROOT)
_CONFINED: contextvars.ContextVar[tuple[tuple[str, ...], str] | None] = contextvars.ContextVar("confined", default=None)
INPUTS, SEQUENCE = "the dataset folders given", "its sequence's folder"  # what `confined` roots are, for messages


@contextlib.contextmanager
def confined(roots: Iterable[str | os.PathLike], what: str = INPUTS) -> Iterator[None]:
    """Within the block, every dataset file read through `confine` must resolve (symlinks followed) inside one
    of `roots`, themselves resolved: a symlinked dataset folder given on the command line is fine, a link inside
    it to a file elsewhere is not. Ingest sets the input folders around discovery (listings, calibration and
    poses may lie above a sequence), and each sequence's own folders (`SequenceSource.confinement`) around its
    shard tasks, so a frame linked to a sibling sequence's file is refused too."""
    token = _CONFINED.set((tuple(_real(r) for r in roots), what))
    try:
        yield
    finally:
        _CONFINED.reset(token)


def confine(path: str | os.PathLike) -> str:
    """`path`, refused (InputError) where it resolves outside the `confined` roots."""
    held = _CONFINED.get()
    if held is not None:
        roots, what = held
        real = _real(path)
        # the project's own split lists (manifests/) are read inside the block too, and are no dataset file
        if not any(real == r or real.startswith(r.rstrip(os.sep) + os.sep) for r in (*roots, _MANIFESTS)):
            raise InputError(path, f"resolves to {real}, outside {what} ({', '.join(roots)}): a link out of it is "
                                   "refused")
    return str(path)


def _real(path: str | os.PathLike) -> str:
    """Where a path leads, links followed: for a member of a mounted archive, the archive's own real path with
    the member's name after it (member names are checked at opening: none climbs out or links)."""
    parts = archives.split(path)
    if parts is None:
        return os.path.realpath(path)
    outer, members = parts
    outer = outer if "://" in outer else os.path.realpath(outer)
    return ":/".join([outer, *members]).rstrip("/")


def read_bytes(path: str, limit: int) -> bytes:
    """The whole file, refused before reading when it is larger than `limit` bytes (or lies outside the
    `confined` folders)."""
    if archives.split(path):
        confine(path)
        return archives.read(path, limit)
    confine(path)
    return read_whole(path, limit)  # a regular file only: a device or FIFO would never end or never open


def inside(folder: Path, name: str, listing: str | os.PathLike, line: int | None = None) -> str:
    """`folder / name` for a file name a listing gives, which must stay inside `folder` (no absolute path,
    no `..` out of it); the error names the listing and line."""
    norm = os.path.normpath(name) if name else ""
    if not norm or "\x00" in name or os.path.isabs(name) or norm == "." or norm == ".." or norm.startswith("../"):
        raise InputError(listing, f"file name {name!r} does not lie inside {folder}", line=line)
    return str(folder / norm)


def check_frame_count(listing: Path, count: int, images: Path, suffix: str) -> None:
    """A timestamp file lists every image of its folder, no more and no fewer (a folder not unpacked at all
    is left to the frame reads, which name each missing file)."""
    if not count:
        raise InputError(listing, "lists no frames")
    if not is_dir(images):
        return
    have = sum(1 for p in listdir(images) if p.name.endswith(suffix))
    if have != count:
        raise InputError(listing, f"lists {count} frames, but {images} holds {have} {suffix} images")
