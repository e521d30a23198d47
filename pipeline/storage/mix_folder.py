"""The mix folder's names and its mix.json, read once for every reader (the stream, `inspect`, a resumed mix)."""
from __future__ import annotations

import os

from . import location
from ...core.errors import InputError, MissingInput

FORMAT_VERSION = 1
MANIFEST_COLUMNS = ["index", "dataset", "sequence", "prev", "center", "next", "environment", "shard"]
OUR_NAMES = {"triplets.zarr", "manifest.parquet", "mix.json", "partial"}
# Bounds on what mix.json may claim, since it sizes allocations: the epoch order takes 8 bytes a triplet (0.5 GiB
# at 2**26, ~290 times a variant-a mix), a triplet 9 bytes a pixel (75 MB at 2**23 pixels, 4096 x 2048).
MAX_TRIPLETS = 2**26
MAX_PIXELS = 2**23


def mix_url(path: str | os.PathLike) -> str:
    """A mix folder as given: a URL as it is, a local path with ~ expanded."""
    return str(path) if location.is_url(path) else os.path.expanduser(str(path))


def read_mix_json(path: str | os.PathLike, storage_options: dict | None = None) -> dict:
    """mix.json of a complete mix, with every field that sizes an allocation bounded (a crafted file is refused
    before any)."""
    url = location.join(mix_url(path), "mix.json")
    fs, file = location.fs_of(url, storage_options)
    try:
        raw = fs.cat_file(file)
    except FileNotFoundError:
        raise MissingInput(path, "no mix.json, so not a complete mix") from None
    info = location.json_object(raw, url)
    for key, lo, hi in (("triplets", 0, MAX_TRIPLETS), ("shard_triplets", 1, 4096)):
        value = info.get(key)
        if type(value) is not int or not lo <= value <= hi:
            raise InputError(url, f"{key} is {value!r}, not an integer within {lo}..{hi}")
    size = info.get("size")
    if not (isinstance(size, list) and len(size) == 2 and all(type(v) is int and 1 <= v <= 8192 for v in size)
            and size[0] * size[1] <= MAX_PIXELS):
        raise InputError(url, f"size is {size!r}, not [W, H] within 1..8192 and {MAX_PIXELS} pixels")
    return info
