"""`simvodis-data download DATASET [ITEMS…] --to DIR`: the published archives of a dataset, from the lists
shipped in manifests/downloads/ (each names its source), fetched as they are published (ingest reads them
in place, adapters/archives.py).

Every archive is asked for (HEAD, or one byte where a host refuses HEAD) before any is fetched, so a mistyped
item, URL or mirror, or a missing archive, stops the run before a byte lands. Each is written to `NAME.part`
and renamed only once its length (and the checksum, where the list gives one) is right: a partial file is
never taken for a complete one. An interrupted transfer resumes with an HTTP Range request, in this run (a
dropped connection is retried) or the next.
"""
from __future__ import annotations

import hashlib
import http.client
import os
import socket
import sys
import time
import tomllib
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Callable

from .. import manifests
from ..core.errors import InputError, UnknownName, UsageError

LISTS = manifests.ROOT / "downloads"
CHUNK = 1 << 20
RETRIES = 5  # dropped connections per archive before giving up
BACKOFF = 0.2  # seconds before the first retry, doubling (at most 5)
TIMEOUT = 60.0


@dataclass(frozen=True)
class Archive:
    item: str
    url: str
    size: int | None = None  # bytes, where the list gives it
    sha256: str | None = None
    md5: str | None = None

    @property
    def name(self) -> str:
        return PurePosixPath(self.url.split("?", 1)[0]).name


def datasets() -> list[str]:
    return sorted(p.stem for p in LISTS.glob("*.toml"))


def load_list(dataset: str | None = None, path: Path | None = None) -> dict:
    """A download list (manifests/downloads/DATASET.toml, or `path`)."""
    if path is None:
        if dataset not in datasets():
            raise UnknownName(f"no download list for {dataset!r}; lists ship for: {', '.join(datasets())}")
        path = LISTS / f"{dataset}.toml"
    try:
        return tomllib.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read the download list: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, f"not a TOML download list: {exc}") from None


def archives_of(spec: dict, mirror: str | None = None) -> dict[str, Archive]:
    """Item -> Archive of a list, under `mirror` in place of the publisher's base URL where given."""
    base = (mirror or spec["base_url"]).rstrip("/") + "/"
    entries: dict[str, dict] = {}
    if "urls_from" in spec:
        for line in (manifests.ROOT / spec["urls_from"]).read_text().split():
            rel = line.removeprefix(spec["base_url"])
            entries[PurePosixPath(rel).name.removesuffix(".zip").removesuffix("_sync")] = {"path": rel}
    for item, value in spec.get("archives", {}).items():
        entries[item] = value if isinstance(value, dict) else {"path": value}
    return {item: Archive(item, base + e["path"], e.get("size"), e.get("sha256"), e.get("md5"))
            for item, e in entries.items()}


def select(spec: dict, found: dict[str, Archive], items: list[str], split: str | None) -> list[Archive]:
    """The archives the items name (all of them with neither items nor a split)."""
    if split is not None:
        items = [*items, *_split_items(spec, split)]
    if not items:
        return list(found.values())
    unknown = [i for i in items if i not in found]
    if unknown:
        raise UsageError(f"{', '.join(unknown)}: not in the {spec['dataset']} download list; it has "
                         f"{', '.join(sorted(found)[:12])}{', …' if len(found) > 12 else ''}")
    return [found[i] for i in dict.fromkeys(items)]


def _split_items(spec: dict, split: str) -> list[str]:
    if split in spec.get("splits", {}):
        return list(spec["splits"][split])
    if split not in spec.get("split_lists", []):
        known = [*spec.get("splits", {}), *spec.get("split_lists", [])]
        raise UsageError(f"--split {split}: {spec['dataset']} knows {', '.join(known) or 'no split'}")
    drives: set[str] = set()
    for path in sorted((manifests.ROOT / "splits" / split).glob("*_files.txt")):
        drives.update(line.split()[0].rsplit("/", 1)[-1].removesuffix("_sync") for line in path.read_text().splitlines()
                      if line.strip())
    return sorted({f"{d[:10]}_calib" for d in drives}) + sorted(drives)


# --- HTTP ------------------------------------------------------------------------------------------------


def _request(url: str, method: str = "GET", start: int = 0, end: int | None = None):
    """The response (None where a host refuses HEAD); an HTTP error or no connection is an InputError."""
    req = urllib.request.Request(url, method=method, headers={"User-Agent": "simvodis-data"})
    if start or end is not None:
        req.add_header("Range", f"bytes={start}-{'' if end is None else end}")
    try:
        return urllib.request.urlopen(req, timeout=TIMEOUT)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and start:
            return exc  # the part already holds everything: the caller checks
        if exc.code in (405, 501) and method == "HEAD":
            return None  # HEAD not allowed (some hosts, signed URLs): the caller asks for one byte instead
        raise InputError(url, f"HTTP {exc.code} {exc.reason}") from None
    except (urllib.error.URLError, OSError, http.client.HTTPException) as exc:
        reason = getattr(exc, "reason", exc)
        raise InputError(url, f"cannot connect: {reason}") from None


def remote_size(archive: Archive) -> int | None:
    """The archive's length as its host says (HEAD, or a one-byte range request where HEAD is refused or
    gives no length), checked against the list's."""
    head = _request(archive.url, "HEAD")
    size = None
    if head is not None:
        with head:
            size = _digits(head.headers.get("Content-Length"))
    if size is None:
        with _request(archive.url, end=0) as resp:  # 206 "bytes 0-0/SIZE"; a host ignoring ranges says 200
            whole = resp.headers.get("Content-Range", "").rpartition("/")[2]
            size = _digits(whole) if resp.status == 206 else _digits(resp.headers.get("Content-Length"))
    if size is not None and archive.size is not None and size != archive.size:
        raise InputError(archive.url, f"is {size} bytes, the download list says {archive.size}")
    return size if size is not None else archive.size


def _digits(text: str | None) -> int | None:
    return int(text) if text and text.isdigit() else None


def fetch(archive: Archive, folder: Path, size: int | None, progress: Callable[[int], None] = lambda n: None) -> Path:
    """Download one archive into `folder` (resuming its .part), checked; returns the complete file."""
    dest, part = folder / archive.name, folder / (archive.name + ".part")
    if dest.is_file() and (size is None or dest.stat().st_size == size):
        _check_sum(archive, dest)
        progress(dest.stat().st_size)
        return dest
    tries = 0
    progress(part.stat().st_size if part.exists() else 0)
    while True:
        have = part.stat().st_size if part.exists() else 0
        if size is not None and have == size:
            break
        if size is not None and have > size:  # not a prefix of this archive: start again
            part.unlink()
            have = 0
        try:
            got = _transfer(archive.url, part, have, progress)
        except (ConnectionError, socket.timeout, http.client.HTTPException):  # dropped mid-body: resume
            got = None
        if got == "done" and size is None:
            break
        if got == "done":
            continue  # the loop's own check compares the length
        tries += 1
        if tries > RETRIES:
            now = part.stat().st_size if part.exists() else 0
            raise InputError(archive.url, f"connection closed early {tries} times; {now} of "
                                          f"{size if size is not None else '?'} bytes are in {part} (run again to resume)")
        time.sleep(min(BACKOFF * 2 ** tries, 5.0))
    _check_sum(archive, part)
    os.replace(part, dest)
    return dest


def _transfer(url: str, part: Path, have: int, progress: Callable[[int], None]) -> str | None:
    """Append the rest of `url` from byte `have` to `part`: "done" when the response ended where it said it
    would, None when it was cut short (the caller resumes)."""
    resp = _request(url, start=have)
    with resp:
        status = getattr(resp, "status", None) or resp.getcode()
        if status == 416:
            return "done"
        if have and status != 206:  # the host ignored the range: everything again
            part.unlink(missing_ok=True)
            progress(-have)
            have = 0
        length = resp.headers.get("Content-Length")
        expected = int(length) if length and length.isdigit() else None
        written = 0
        with part.open("ab") as out:
            while True:
                try:
                    block = resp.read(CHUNK)
                except http.client.IncompleteRead as exc:
                    out.write(exc.partial)
                    progress(len(exc.partial))
                    return None
                if not block:
                    break
                out.write(block)
                written += len(block)
                progress(len(block))
            out.flush()
            os.fsync(out.fileno())
    return "done" if expected is None or written == expected else None


def _check_sum(archive: Archive, path: Path) -> None:
    for algo in ("sha256", "md5"):
        want = getattr(archive, algo)
        if not want:
            continue
        digest = hashlib.new(algo)
        with path.open("rb") as f:
            for block in iter(lambda: f.read(CHUNK), b""):
                digest.update(block)
        if digest.hexdigest() != want.lower():
            if path.suffix == ".part":
                path.unlink()  # the bytes are wrong, not missing: a resume would keep them
            raise InputError(archive.url, f"{algo} {digest.hexdigest()} differs from the download list's {want}: "
                                          "the file was not kept")


# --- the command -----------------------------------------------------------------------------------------


def download(dataset: str, items: list[str], to: Path, split: str | None = None, mirror: str | None = None,
             dry_run: bool = False, jobs: int = 4, list_file: Path | None = None, progress: bool = True,
             echo: Callable[[str], None] = print) -> list[Path]:
    """Fetch the archives into `to` (see the module's doc); with `dry_run`, print them and their total size."""
    if jobs < 1:
        raise UsageError(f"--jobs {jobs}: at least 1")
    spec = load_list(dataset, list_file)
    spec.setdefault("dataset", dataset)
    chosen = select(spec, archives_of(spec, mirror), items, split)
    with ThreadPoolExecutor(max_workers=jobs) as pool:  # every archive asked for before any is fetched
        sizes = list(pool.map(remote_size, chosen))
    total = sum(s for s in sizes if s is not None)
    unknown = sum(s is None for s in sizes)
    if dry_run:
        for archive, size in zip(chosen, sizes):
            echo(f"{archive.url}  {'?' if size is None else f'{size / 1e9:.3f} GB'}")
        echo(f"{len(chosen)} archives, {total / 1e9:.3f} GB{f' (+{unknown} of unknown size)' if unknown else ''}")
        return []
    to = Path(to).expanduser()
    to.mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    with tqdm(total=total or None, unit="B", unit_scale=True, disable=not progress, file=sys.stderr,
              desc=f"download {dataset}") as bar:
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            futures = [pool.submit(fetch, a, to, s, bar.update) for a, s in zip(chosen, sizes)]
            done = [f.result() for f in futures]
    echo(f"{len(done)} archives in {to} ({sum(p.stat().st_size for p in done) / 1e9:.3f} GB)")
    return done
