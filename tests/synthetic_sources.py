"""DATA/<dataset>/ folders of random frames written with plain Zarr (no project code), for mix tests.

Independent of the renderer, the adapters and the store's own writer: the frames come from a seeded generator
and Zarr writes the shards (Zarr's bytes are the store's; tests/test_shards.py checks that), so a mix cut from
these sources depends only on the mix's planning and its read and write paths. tests/data/mix_before.json
holds what pipeline/mix.py made from them before its shard path changed (see `make_reference`).
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec

# The store's codec as docs/FORMAT.md states it (written out here, not imported: the format is the contract).
STORE_CODECS = [BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle"), Crc32cCodec()]
SOURCES = {"tum": ((32, 16), [21, 40]), "big": ((48, 24), [13])}  # dataset: ((W, H), frames per sequence)
RECIPE = """name = "before"
[[source]]
dataset = "tum"
repeat = 2
[[source]]
dataset = "big"
choose = 7
"""
MIX = {"seed": 3, "shard_triplets": 8, "size": (32, 16)}
REFERENCE = Path(__file__).resolve().parent / "data" / "mix_before.json"


def write_sources(data: Path, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    for dataset, ((W, H), lengths) in SOURCES.items():
        folder = data / dataset
        root = zarr.open_group(str(folder / "store.zarr"), mode="w")
        frames, trips, seqs = [], [], {}
        for i, n in enumerate(lengths):
            name = f"{dataset}_seq{i}"
            rgb = rng.integers(1, 256, (n, H, W, 3), dtype=np.uint8)  # never all zero: every chunk is stored
            g = root.create_group(name)
            arr = g.create_array("rgb", shape=rgb.shape, dtype="uint8", chunks=(1, H, W, 3), shards=(32, H, W, 3),
                                 compressors=STORE_CODECS, fill_value=0)
            arr[:] = rgb
            K = [[20.0 + i, 0, (W - 1) / 2], [0, 21.0, (H - 1) / 2 + 0.25], [0, 0, 1]]
            # docs/FORMAT.md: sha256 of the concatenated hex sha256 digests of each 32-frame shard's raw bytes
            shard_digests = "".join(hashlib.sha256(rgb[s:s + 32].tobytes()).hexdigest() for s in range(0, n, 32))
            digest = "sha256:" + hashlib.sha256(shard_digests.encode()).hexdigest()
            g.attrs.update({"K": K, "size": [W, H], "frames": n, "environment": "indoor",
                            "checksums": {"rgb": digest}})
            frames.append(pa.table({"dataset": [dataset] * n, "sequence": [name] * n, "frame": np.arange(n),
                                    "timestamp": np.arange(n) / 10.0, "source_rgb": [""] * n,
                                    "split": ["train"] * n}))
            c = np.arange(1, n - 1)
            trips.append(pa.table({"dataset": [dataset] * len(c), "sequence": [name] * len(c), "prev": c - 1,
                                   "center": c, "next": c + 1, "dt_prev": np.full(len(c), 0.1),
                                   "dt_next": np.full(len(c), 0.1), "split": ["train"] * len(c),
                                   "environment": ["indoor"] * len(c)}))
            seqs[name] = {"frames": n, "checksums": {"rgb": digest}, "test_scene": False, "test_scene_reason": None,
                          "derived_from": []}
        pq.write_table(pa.concat_tables(frames), folder / "frames.parquet")
        pq.write_table(pa.concat_tables(trips), folder / "triplets.parquet")
        (folder / "ingest.json").write_text(json.dumps({"format_version": 1, "dataset": dataset, "sequences": seqs,
                                                        "files": record_files(folder)}))
    return data


def record_files(folder: Path) -> dict:
    """ingest.json's `files` as docs/FORMAT.md states it: size and sha256 of each table and of every file
    under store.zarr/, by path in the folder (computed here from the files, not by the project's writer)."""
    paths = [folder / "frames.parquet", folder / "triplets.parquet", *(p for p in (folder / "store.zarr").rglob("*")
                                                                       if p.is_file())]
    return {p.relative_to(folder).as_posix(): {"size": p.stat().st_size,
                                               "sha256": hashlib.sha256(p.read_bytes()).hexdigest()}
            for p in sorted(paths)}


def rerecord(folder: Path) -> None:
    """After a test edited a store's files as another ingest would have written them: record them anew."""
    info = json.loads((folder / "ingest.json").read_text())
    (folder / "ingest.json").write_text(json.dumps({**info, "files": record_files(folder)}))


def sources_with_recipe(root: Path) -> tuple[Path, Path]:
    """(DATA, recipe file) under `root`: the sources and RECIPE, as the mix tests run them."""
    (root / "r.toml").write_text(RECIPE)
    return write_sources(root / "data"), root / "r.toml"


def source_frames(data: Path) -> dict[tuple[str, str], np.ndarray]:
    """Every source sequence's frames, read through Zarr."""
    out = {}
    for dataset in SOURCES:
        root = zarr.open_group(str(data / dataset / "store.zarr"), mode="r")
        for name in root.group_keys():
            out[(dataset, name)] = root[name]["rgb"][:]
    return out


def make_reference(folder: Path) -> dict:
    """Mix the sources with pipeline/mix/ as it is and keep its manifest and checksums (how the fixture was made)."""
    from simvodis_data.pipeline.mix import mix

    data = write_sources(folder / "data")
    (folder / "before.toml").write_text(RECIPE)
    summary = mix(folder / "before.toml", data, folder / "mix", scheduler="threads", progress=False, **MIX)
    manifest = pq.read_table(folder / "mix" / "manifest.parquet").to_pandas()
    return {"checksums": summary["checksums"], "triplets": summary["triplets"], "shards": summary["shards"],
            "manifest": {c: manifest[c].tolist() for c in manifest.columns}}


if __name__ == "__main__":
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        ref = make_reference(Path(tmp))
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    ref = {"made_by": f"pipeline/mix.py at commit {commit} (tests/synthetic_sources.py make_reference)", **ref}
    REFERENCE.write_text("{\n" + ",\n".join(f" {json.dumps(k)}: {json.dumps(v)}" for k, v in ref.items()) + "\n}\n")
    print(f"wrote {REFERENCE}: {ref['triplets']} triplets", file=sys.stderr)
