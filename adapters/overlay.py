"""Several inputs read as the one tree they unpack into, as a user unzips them over one another.

KITTI odometry publishes `dataset/` as several large zips (colour, grey, velodyne, calibration, poses), each
holding its part of `dataset/sequences/XX/` or `dataset/poses/`. An Overlay answers for that tree from the
folders (or mounted archives) given: a file is taken from the input that holds it, a folder lists the names of
every input, and a file that two inputs hold with different content is refused in one line naming both (which
one unpacking would keep depends on the order of the unzips: neither is taken silently).
"""
from __future__ import annotations

from pathlib import Path

from ..core.errors import InputError
from . import archives
from .files import file_size, is_dir, is_file, listdir, read_bytes


class Overlay:
    """Folders that stand for one: paths inside it are relative (`00/calib.txt`), answers are real paths."""

    def __init__(self, roots: list[Path]):
        self.roots = list({str(r): r for r in roots}.values())  # one input given twice is one input

    def __bool__(self) -> bool:
        return bool(self.roots)

    def is_dir(self, rel: str) -> bool:
        return any(is_dir(root / rel) for root in self.roots)

    def is_file(self, rel: str) -> bool:
        return any(is_file(root / rel) for root in self.roots)

    def names(self, rel: str = "") -> list[str]:
        """The names in folder `rel` of any input, sorted (an archive among them as its mount point, `x.zip:`)."""
        return sorted({p.name for root in self.roots if is_dir(root / rel) for p in listdir(root / rel)})

    def file(self, rel: str) -> Path:
        """Where `rel` is: the input holding it, checked against every other input holding it too. Where none
        does, the path under the first input holding its folder, so that the read's error names the place it
        was looked for as it would in the unpacked tree."""
        held = [root / rel for root in self.roots if is_file(root / rel)]
        for other in held[1:]:
            if not _same(held[0], other):
                raise InputError(archives.shown(held[0]), f"differs from {archives.shown(other)}: the inputs are "
                                                          "parts of one tree and disagree on this file; give one")
        if held:
            return held[0]
        parent = rel.rpartition("/")[0]
        return next((root for root in self.roots if is_dir(root / parent)), self.roots[0]) / rel

    def only_folder(self, rel: str) -> Path:
        """Folder `rel` as one input holds it whole (a sequence's frames): two inputs holding it are refused,
        naming both, rather than merged frame by frame."""
        held = [root / rel for root in self.roots if is_dir(root / rel)]
        if len(held) > 1:
            raise InputError(archives.shown(held[0]), f"is in two of the inputs (also {archives.shown(held[1])}): "
                                                      "a folder of frames is read from one; give one")
        return held[0] if held else self.file(rel)


def _same(a: Path, b: Path) -> bool:
    """Whether two files hold the same bytes (the sizes first; the files compared are listings and
    calibrations, so reading both is cheap)."""
    size = file_size(a)
    return size == file_size(b) and read_bytes(str(a), size) == read_bytes(str(b), size)
