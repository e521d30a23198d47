"""Every byte checked: reads of stored frames that never return fill values, and `verify` of a whole store or mix.

Zarr reads a missing shard or chunk file as the fill value (zeros): a complete-looking hole. `read` reads a store
array through pipeline/shards.ShardReader (each chunk present, of its size, passing its CRC32C) or, for a
layout that module does not read, through Zarr after checking the file is there; damage is an InputError naming
the file. `verify` recomputes every array's checksum against what ingest.json / mix.json record (docs/FORMAT.md:
sha256 over the per-shard sha256 digests of the raw items) and names each damaged, missing or extra file.
"""
from __future__ import annotations

import hashlib
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import zarr

from simvodis_data.pipeline import contents, location, shards
from simvodis_data.pipeline.errors import InputError

WHOLE = ("timestamp", "pose")  # a store's arrays whose checksum is the sha256 of all their bytes, not per shard


class Array:
    """Checked reads of one Zarr array sharded (or chunked) along axis 0, a shard's items at a time."""

    def __init__(self, arr: zarr.Array, url: str, options: dict | None = None):
        self.arr, self.url, self.name = arr, url.rstrip("/"), arr.path or url
        self.fs, self.root = location.fs_of(self.url, options)
        self.length = arr.shape[0]
        self.step = (arr.shards or arr.chunks)[0]
        try:
            self.reader = shards.ShardReader(self.fs, self.root, shards.layout(arr), self.length)
        except shards.NotNative:
            self.reader = None

    @property
    def shards(self) -> int:
        return -(-self.length // self.step)

    def key(self, shard: int) -> str:
        return shards.shard_key(self.arr, shard)

    def file(self, shard: int) -> str:
        return location.join(self.url, self.key(shard))

    def _fail(self, shard: int, item: int | None, why: str) -> InputError:
        lo, hi = shard * self.step, min((shard + 1) * self.step, self.length) - 1
        at = "" if item is None else f": item {item} cannot be read"
        return InputError(self.file(shard), f"array {self.name}, shard {shard} (items {lo}-{hi}){at}: the file {why}")

    def read(self, items: np.ndarray) -> np.ndarray:
        """Items at the positions `items` (int array), checked."""
        items = np.asarray(items, np.int64).reshape(-1)
        if self.reader is not None:
            out = np.empty((len(items),) + self.reader.lay.chunk_shape, self.reader.lay.dtype)
            try:
                return self.reader.read_many(items, out)
            except shards.Damaged as e:
                raise self._fail(e.shard, e.item, e.why) from None
        for shard in np.unique(items // self.step):
            if not self.fs.exists(location.join(self.root, self.key(int(shard)))):
                raise self._fail(int(shard), None, "is missing")
        try:
            return self.arr.get_orthogonal_selection((items,))
        except Exception as exc:  # whatever Zarr's codecs raise on damaged bytes (CRC32C, decompression)
            shard = int(items[0] // self.step) if len(items) else 0
            raise self._fail(shard, None, f"cannot be decoded ({type(exc).__name__}: {' '.join(str(exc).split())})") \
                from None

    def shard(self, shard: int) -> np.ndarray:
        return self.read(np.arange(shard * self.step, min((shard + 1) * self.step, self.length)))


_ARRAYS: dict[tuple[int, str], tuple[zarr.Group, Array]] = {}


def _array(group: zarr.Group, name: str) -> Array:
    """The checked reader of group[name], kept while the group is in use (its shard indexes are read once); the
    entry holds the group, so its id is not reused for another group meanwhile."""
    key = (id(group), name)
    if key not in _ARRAYS or _ARRAYS[key][0] is not group:
        from simvodis_data.pipeline.store import store_url  # here: store.read_depth reads through this module

        root, options = store_url(group.store)
        base = location.join(root, group.path) if group.path else root
        if len(_ARRAYS) > 64:
            _ARRAYS.clear()
        _ARRAYS[key] = (group, Array(group[name], location.join(base, name), options))
    return _ARRAYS[key][1]


def read(group: zarr.Group, name: str, index) -> np.ndarray:
    """group[name][index] for an int, a slice or an int array along axis 0, every chunk checked: never fill
    values for a frame the store holds. InputError naming the shard file otherwise."""
    arr = _array(group, name)
    if isinstance(index, slice):
        return arr.read(np.arange(arr.length)[index])
    if np.ndim(index) == 0:
        i = int(index)
        return arr.read(np.array([i + arr.length if i < 0 else i]))[0]
    return arr.read(np.asarray(index))


# --- verify -------------------------------------------------------------------------------------------------------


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


def _check_array(report: Report, arr: Array, rel: str, want: str, mismatched: list):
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
    """(report, ingest.json, [(path in store.zarr, Array, recorded checksum)]) of a store; missing arrays noted."""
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
            arrays.append((f"{seq}/{name}", Array(group[name], where, folder.options), want))
    return report, info, arrays


def _mix_arrays(folder: location.Folder) -> tuple[Report, dict, list]:
    """(report, mix.json, [(name, Array, recorded checksum)]) of a mix; missing arrays noted."""
    from simvodis_data.pipeline.mix.folder import read_mix_json  # bounded: mix.json sizes the manifest check

    info, report, arrays = read_mix_json(folder.url, folder.options), Report(folder.url, "mix"), []
    group = _open(folder, "triplets.zarr") if folder.exists("triplets.zarr", "zarr.json") else None
    for name, want in sorted((info.get("checksums") or {}).items()):
        where = folder.url_of("triplets.zarr", name)
        if group is None or name not in group:
            report.problems.append(f"{where}: missing (mix.json records its checksum)")
        elif group[name].shape[0] != info.get("triplets"):
            report.problems.append(f"{where}: holds {group[name].shape[0]} triplets, mix.json says {info.get('triplets')}")
        else:
            arrays.append((name, Array(group[name], where, folder.options), want))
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
