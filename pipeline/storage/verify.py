"""`verify`: every byte of a store or mix checked against its record.

Each array is read through checked.Reader (each chunk present, of its size, passing its CRC32C); its checksum
is recomputed against what ingest.json / mix.json record (docs/FORMAT.md: sha256 over the per-shard sha256
digests of the raw items), and each damaged, missing or extra file is named.
"""
from __future__ import annotations

import hashlib
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import zarr

from . import checked, contents, location, shards
from ...core.errors import InputError

WHOLE = ("timestamp", "pose")  # a store's arrays whose checksum is the sha256 of all their bytes, not per shard


@dataclass
class Report:
    """What `verify` found: one line per damaged, missing or extra file, and what it read. `notes` name files
    beside the arrays that are not part of the store or mix (extra, not fatal)."""
    path: str
    kind: str  # "store" | "mix"
    problems: list[str] = field(default_factory=list)
    files: int = 0
    bytes: int = 0
    seconds: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        rate = self.bytes / 1e6 / max(self.seconds, 1e-9)
        state = "ok" if self.ok else f"{len(self.problems)} problem(s)"
        return (f"{self.path}: {self.kind} {state}; {self.files} files, {self.bytes / 1e6:.1f} MB checked in "
                f"{self.seconds:.2f} s ({rate:.0f} MB/s)")


def verify(path: str, storage_options: dict | None = None, progress: bool = True) -> Report:
    """Check every file of a store (DATA/<dataset>) or a mix against its ingest.json / mix.json: each array's
    chunks (present, CRC32C) and checksum, then every file against the `files` record (contents.py)."""
    t0 = time.time()
    folder = location.Folder(path, storage_options)
    if folder.exists("mix.json"):
        report, info, arrays = _mix_arrays(folder)
        kind = contents.MIX
    elif folder.exists("ingest.json"):
        report, info, arrays = _store_arrays(folder)
        kind = contents.STORE
    else:
        raise InputError(folder.url, "holds neither ingest.json nor mix.json: not a complete store or mix")
    files = contents.recorded(info, folder.url_of(kind.record))
    from tqdm import tqdm

    total = 2 * sum(e["size"] for e in files.values()) if files else 0  # every shard is read twice: chunks, file
    with tqdm(total=total, unit="B", unit_scale=True, desc=f"verify {folder.url}", disable=not progress,
              file=sys.stderr) as bar:
        mismatched = []
        for rel, arr, want in arrays:
            for n in _check_array(report, arr, rel, want, mismatched):
                bar.update(n)
        if files is None:
            _unrecorded(folder, kind, report, arrays)
        else:
            found = contents.check(folder, kind, files, deep=True, named=[p.split(": ", 1)[0] for p in report.problems],
                                   progress=bar.update)
            report.problems += found.problems
            report.notes += found.notes
            report.files, report.bytes = found.files, found.bytes
        named = [p.split(": ", 1)[0] for p in report.problems]
        # an array whose items differ although every shard reads back whole: named by its file where the record
        # tells which one changed, else by the array
        report.problems += [line for url, line in mismatched if not any(n.startswith(url + "/") for n in named)]
        bar.update(max(bar.total - bar.n, 0))
    report.seconds = time.time() - t0
    return report


def _unrecorded(folder: location.Folder, kind: contents.Kind, report: Report, arrays: list) -> None:
    """A store or mix written before `files` was recorded: its tables and metadata cannot be checked (said), and
    the extra files are those no recorded array holds."""
    report.problems.append(f"{folder.url_of(kind.record)}: records no `files` (written before they were "
                           f"recorded), so its tables and zarr.json cannot be checked; rewrite it with this version")
    root = folder.path_of(kind.arrays)
    sizes = {p[len(root) + 1:]: int(d.get("size") or 0)
             for p, d in folder.fs.find(root, detail=True).items()} if folder.exists(kind.arrays) else {}
    expected = {"zarr.json"}
    for rel, arr, _ in arrays:
        expected |= {f"{rel}/zarr.json", *(f"{rel}/{arr.key(s)}" for s in range(arr.shards))} | _parents(rel)
    report.files += sum(1 for rel in sizes if rel in expected)
    report.bytes += sum(n for rel, n in sizes.items() if rel in expected)
    report.problems += [f"{folder.url_of(kind.arrays, rel)}: extra file (no array of the {kind.record} holds it)"
                        for rel in sorted(set(sizes) - expected)]


def _parents(rel: str) -> set[str]:
    parts = rel.split("/")
    return {"/".join(parts[:k]) + "/zarr.json" for k in range(1, len(parts))}


def _check_array(report: Report, arr: checked.Reader, rel: str, want: str, mismatched: list):
    """Read every shard of `arr`, naming each that fails; then its checksum against `want` (a mismatch goes to
    `mismatched` as (array url, line)). Yields the bytes of each shard's items."""
    digests, whole, failed = [], hashlib.sha256(), False
    as_whole = rel.rsplit("/", 1)[-1] in WHOLE and report.kind == "store"
    for s in range(arr.shards):
        try:
            items = np.ascontiguousarray(arr.shard(s))
        except InputError as exc:
            report.problems.append(str(exc))
            failed, items = True, None
        yield 0 if items is None else items.nbytes
        if items is not None and as_whole:
            whole.update(items)
        elif items is not None:
            digests.append(hashlib.sha256(items).hexdigest())
    if failed:
        return
    got = "sha256:" + (whole.hexdigest() if as_whole else hashlib.sha256("".join(digests).encode()).hexdigest())
    if got != want:
        record = "mix.json" if report.kind == "mix" else "ingest.json"
        mismatched.append((arr.url, f"{arr.url}: its items do not match the checksum {record} records ({want}, read "
                                    f"{got}); every shard reads back whole, so one was replaced"))


def _open(folder: location.Folder, *parts: str) -> zarr.Group:
    url = folder.url_of(*parts)
    return zarr.open_group(url, mode="r", **location.zarr_options(url, folder.options))


def _store_arrays(folder: location.Folder) -> tuple[Report, dict, list]:
    """(report, ingest.json, [(path in store.zarr, Reader, recorded checksum)]) of a store; missing arrays noted."""
    info = location.json_object(folder.read("ingest.json"), folder.url_of("ingest.json"))
    report, arrays = Report(folder.url, "store"), []
    root = _open(folder, "store.zarr") if folder.exists("store.zarr", "zarr.json") else None
    for seq, entry in sorted((info.get("sequences") or {}).items()):
        if root is None or seq not in root:
            report.problems.append(f"{folder.url_of('store.zarr', seq)}: missing (ingest.json lists the sequence)")
            continue
        group = root[seq]
        for name, want in sorted((entry.get("checksums") or {}).items()):
            where = folder.url_of("store.zarr", seq, name)
            if name not in group:
                report.problems.append(f"{where}: missing (ingest.json records its checksum)")
                continue
            if group[name].shape[0] != entry.get("frames"):
                report.problems.append(f"{where}: holds {group[name].shape[0]} frames, ingest.json says {entry.get('frames')}")
                continue
            arrays.append((f"{seq}/{name}", checked.Reader(where, folder.options, arr=group[name]), want))
    return report, info, arrays


def _mix_arrays(folder: location.Folder) -> tuple[Report, dict, list]:
    """(report, mix.json, [(name, Reader, recorded checksum)]) of a mix; missing arrays noted."""
    from .mix_folder import read_mix_json  # bounded: mix.json sizes the manifest check

    info, report, arrays = read_mix_json(folder.url, folder.options), Report(folder.url, "mix"), []
    group = _open(folder, "triplets.zarr") if folder.exists("triplets.zarr", "zarr.json") else None
    for name, want in sorted((info.get("checksums") or {}).items()):
        where = folder.url_of("triplets.zarr", name)
        if group is None or name not in group:
            report.problems.append(f"{where}: missing (mix.json records its checksum)")
        elif group[name].shape[0] != info.get("triplets"):
            report.problems.append(f"{where}: holds {group[name].shape[0]} triplets, mix.json says {info.get('triplets')}")
        else:
            arrays.append((name, checked.Reader(where, folder.options, arr=group[name]), want))
    _check_manifest(folder, info, report)
    return report, info, arrays


def _check_manifest(folder: location.Folder, info: dict, report: Report) -> None:
    """manifest.parquet has no checksum of its own: it must read and hold mix.json's triplets, in order."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        index = pq.read_table(pa.BufferReader(folder.read("manifest.parquet")), columns=["index"]).column(0)
    except FileNotFoundError:
        report.problems.append(f"{folder.url_of('manifest.parquet')}: missing")
        return
    except (OSError, pa.ArrowInvalid, KeyError) as exc:
        report.problems.append(f"{folder.url_of('manifest.parquet')}: cannot be read ({' '.join(str(exc).split())})")
        return
    if not np.array_equal(index.to_numpy(), np.arange(info.get("triplets", -1))):
        report.problems.append(f"{folder.url_of('manifest.parquet')}: its index is not 0..{info.get('triplets')}-1")


def check_sources(data: str, datasets: list[str], storage_options: dict | None = None,
                  progress: bool = True) -> list[Report]:
    """`mix --verify`: verify each source store; their problems printed one a line, then InputError (nothing mixed)."""
    reports = [verify(location.join(data, ds), storage_options, progress) for ds in dict.fromkeys(datasets)]
    bad = [r for r in reports if not r.ok]
    for r in bad:
        for line in r.problems:
            print(line, file=sys.stderr)
    if bad:
        n = sum(len(r.problems) for r in bad)
        raise InputError(bad[0].path, f"{n} damaged, missing or extra file(s) in the sources (listed above); "
                                      "nothing was mixed")
    return reports


# --- the mix's K against what mix.json records -------------------------------------------------------------------


class KCheck:
    """Every mix row's K against the K mix.json records for the row's sequence (`sources.<dataset>.K`), for a
    reader that cannot reach the source stores (the stream). Exact: both are the same float32 values."""

    def __init__(self, mix_url: str, sources: dict, triplets: int, options: dict | None = None):
        import pyarrow as pa
        import pyarrow.parquet as pq

        folder = location.Folder(mix_url, options)
        where = folder.url_of("manifest.parquet")
        try:
            table = pq.read_table(pa.BufferReader(folder.read("manifest.parquet")), columns=["dataset", "sequence"])
        except (OSError, pa.ArrowInvalid, KeyError) as exc:
            raise InputError(where, f"cannot read dataset/sequence ({' '.join(str(exc).split())})") from None
        if table.num_rows != triplets:
            raise InputError(where, f"holds {table.num_rows} rows, mix.json says {triplets} triplets")
        keys = [f"{d}/{q}" for d, entry in sorted(sources.items()) for q in sorted(entry.get("K", {}))]
        self.names = keys
        self.Ks = np.array([sources[k.split("/", 1)[0]]["K"][k.split("/", 1)[1]] for k in keys], np.float32)
        if self.Ks.shape[1:] != (3, 3):
            raise InputError(folder.url_of("mix.json"), "sources[...].K is not a 3x3 matrix per sequence")
        rows = np.char.add(np.char.add(table.column(0).to_numpy(zero_copy_only=False).astype(str), "/"),
                           table.column(1).to_numpy(zero_copy_only=False).astype(str))
        self.codes = np.searchsorted(np.array(keys), rows) if keys else np.zeros(len(rows), np.int64)
        found = (self.codes < len(keys)) & (np.array(keys + [""])[np.minimum(self.codes, len(keys))] == rows)
        if not found.all():
            raise InputError(where, f"row {int(np.argmin(found))} is of {rows[int(np.argmin(found))]}, whose K "
                                    "mix.json does not record")

    def check(self, start: int, Ks: np.ndarray, file: str) -> None:
        """Rows start .. start + len(Ks) of the mix's K: InputError naming `file` where one is not the recorded K."""
        want = self.Ks[self.codes[start:start + len(Ks)]]
        bad = ~(Ks == want).all(axis=(1, 2))
        if bad.any():
            k = int(np.argmax(bad))
            shown = lambda K: np.round(K.astype(np.float64), 6).tolist()  # float32 values without their noise
            raise InputError(file, f"row {start + k} holds K {shown(Ks[k])}, not the K mix.json records for "
                                   f"{self.names[self.codes[start + k]]} ({shown(want[k])})")


def mix_K_check(mix_url: str, info: dict, options: dict | None = None) -> KCheck | None:
    """The KCheck of a mix; None for a mix whose mix.json records no K (written before it did)."""
    sources = info.get("sources") or {}
    if not isinstance(sources, dict) or not all(isinstance(e, dict) and "K" in e for e in sources.values()) \
            or not sources:
        return None
    return KCheck(mix_url, sources, int(info["triplets"]), options)
