"""Mixes (pipeline/mix/): weights, frames, K, seeded order, leakage guard, schedulers, resume, sizes, S3, CLI.

Sources are generated TUM sequences ingested at 64x32. Other "datasets" are copies of that store under
other folder names, edited where the test needs what no ingest of TUM writes (test frames beside train frames,
a KITTI drive name and the test scene its adapter records); the rest of each copy is the ingested store, unchanged.
"""
from __future__ import annotations

import json
import shutil
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import zarr
from typer.testing import CliRunner

import synthetic_sources as synth

from simvodis_data.adapters.base import InputError
from simvodis_data.pipeline import mix as mixmod
from simvodis_data.pipeline.cli.main import app
from simvodis_data.pipeline.ingest.run import IngestOptions, ingest
from simvodis_data.pipeline.cli.inspect import inspect_mix
from simvodis_data.pipeline.mix import LeakageError, materialize, mix, plan_mix
from simvodis_data.pipeline.ingest.normalize import make_plan, transform_K
from simvodis_data.pipeline.mix.recipes import load_recipe, target_counts, variant, variants

SIZE = (64, 32)
EIGEN_DRIVE = "2011_09_26_drive_0002_sync_image_02"


def _ingest(raws: list[Path], out: Path, size=SIZE, split: str = "train") -> Path:
    ingest("tum", raws, out, IngestOptions(size=size, triplet_dt=0.1, split=split, scheduler="threads"), progress=False)
    return out / "tum"


def _later_frames(seq: Path, dst: Path, skip: int) -> Path:
    """Another TUM sequence without rendering one: the frames after the first `skip`, as an undistorted fr3
    camera (so frame k here is frame k + skip there, and its stored pixels differ)."""
    shutil.copytree(seq, dst)
    for name in ("rgb.txt", "depth.txt"):
        lines = (seq / name).read_text().splitlines(keepends=True)
        head = [ln for ln in lines if ln.startswith("#")]
        (dst / name).write_text("".join(head + [ln for ln in lines if not ln.startswith("#")][skip:]))
    return dst


def _copy_dataset(src: Path, dst: Path, rename: dict[str, str] | None = None) -> Path:
    """A copy of an ingested folder under another dataset name (and, optionally, other sequence names)."""
    shutil.copytree(src, dst)
    info = json.loads((dst / "ingest.json").read_text())
    for old, new in (rename or {}).items():
        (dst / "store.zarr" / old).rename(dst / "store.zarr" / new)
        info["sequences"][new] = info["sequences"].pop(old)
        for name in ("frames.parquet", "triplets.parquet"):
            t = pq.read_table(dst / name).to_pandas()
            t["sequence"] = t["sequence"].replace(old, new)
            pq.write_table(pa.Table.from_pandas(t, preserve_index=False), dst / name)
    (dst / "ingest.json").write_text(json.dumps(info))
    synth.rerecord(dst)  # renamed folders, rewritten tables: recorded as an ingest under these names would
    return dst


def _mark_test_scene(folder: Path, sequence: str, why: str) -> Path:
    """A sequence its adapter calls a test scene, as ingest records it (the KITTI adapter does so for Eigen drives)."""
    info = json.loads((folder / "ingest.json").read_text())
    info["sequences"][sequence].update(test_scene=True, test_scene_reason=why)
    (folder / "ingest.json").write_text(json.dumps(info))
    return folder


def _mark_test(folder: Path, sequence: str, first: int) -> None:
    """Frames from `first` on become test frames (as the NYU or 7-Scenes adapters mark their test sets)."""
    f = pq.read_table(folder / "frames.parquet").to_pandas()
    f.loc[(f.sequence == sequence) & (f.frame >= first), "split"] = "test"
    pq.write_table(pa.Table.from_pandas(f, preserve_index=False), folder / "frames.parquet")
    t = pq.read_table(folder / "triplets.parquet").to_pandas()
    t = t[~((t.sequence == sequence) & (t.next >= first))]
    pq.write_table(pa.Table.from_pandas(t, preserve_index=False), folder / "triplets.parquet")
    synth.rerecord(folder)


@pytest.fixture(scope="session")
def data(tum_sequence, tmp_path_factory) -> Path:
    """DATA/ with tum (2 sequences), scannet (a clean copy), nyu (test frames in one sequence),
    kitti (the sequence named as an Eigen test drive) and valset (a sequence ingested as val)."""
    root = tmp_path_factory.mktemp("mixdata")
    extra = _later_frames(tum_sequence, root / "raw" / "rgbd_dataset_freiburg3_mixextra", 12)
    data = root / "data"
    tum = _ingest([tum_sequence, extra], data)
    _copy_dataset(tum, data / "scannet")
    _mark_test(_copy_dataset(tum, data / "nyu"), tum_sequence.name, 30)
    _mark_test_scene(_copy_dataset(tum, data / "kitti", {tum_sequence.name: EIGEN_DRIVE}), EIGEN_DRIVE,
                     "Eigen test drive 2011_09_26_drive_0002")
    shutil.move(_ingest([extra], root / "val", split="val"), data / "valset")
    shutil.move(_ingest([extra], root / "big", size=(96, 48)), data / "big")
    return data


def recipe_file(folder: Path, text: str, name: str = "r.toml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(text)
    return folder / name


def run(recipe, data, out, **kw):
    kw.setdefault("scheduler", "threads")
    kw.setdefault("shard_triplets", 8)
    return mix(recipe, data, out, progress=False, **kw)


def read_mix(out: Path):
    m = pq.read_table(out / "manifest.parquet").to_pandas()
    g = zarr.open_group(str(out / "triplets.zarr"), mode="r")
    return m, g["rgb"][:], g["K"][:], json.loads((out / "mix.json").read_text())


def ident(m) -> Counter:
    return Counter(zip(m.dataset, m.sequence, m.prev, m.center, m.next))


def source_triplets(data: Path, dataset: str, split: str = "train") -> set:
    t = pq.read_table(data / dataset / "triplets.parquet").to_pandas()
    t = t[t.split == split]
    return set(zip([dataset] * len(t), t.sequence, t.prev, t.center, t.next))


@pytest.fixture(scope="session")
def weighted(data, tmp_path_factory):
    """tum: the generated desk sequence twice, 5 chosen of the other; scannet: 1.5 times; nyu-free."""
    root = tmp_path_factory.mktemp("weighted")
    desk = data.joinpath("tum", "store.zarr")
    names = sorted(p.name for p in desk.iterdir() if p.is_dir())
    text = f"""name = "w"
[[source]]
dataset = "tum"
sequences = ["{names[0]}"]
repeat = 2
[[source]]
dataset = "tum"
sequences = ["*mixextra"]
choose = 5
[[source]]
dataset = "scannet"
repeat = 1.5
"""
    out = root / "mix"
    summary = run(recipe_file(root, text), data, out, seed=7)
    return out, summary, names


def test_every_triplet_as_often_as_its_weight_says(weighted, data):
    out, summary, names = weighted
    m, rgb, _, info = read_mix(out)
    counts = ident(m)
    tum = source_triplets(data, "tum")
    desk = {t for t in tum if t[1] == names[0]}
    other = tum - desk
    assert all(counts[t] == 2 for t in desk)
    chosen = [t for t in other if counts[t]]
    assert len(chosen) == 5 and all(counts[t] == 1 for t in chosen)
    scan = source_triplets(data, "scannet")
    scan_counts = [counts[t] for t in scan]
    assert sorted(set(scan_counts)) == [1, 2] and sum(scan_counts) == round(1.5 * len(scan))
    assert set(counts) <= tum | scan
    assert len(m) == info["triplets"] == rgb.shape[0] == 2 * len(desk) + 5 + round(1.5 * len(scan))
    assert info["counts"]["datasets"] == {"scannet": round(1.5 * len(scan)), "tum": 2 * len(desk) + 5}
    assert list(m["index"]) == list(range(len(m))) and list(m["shard"]) == [i // 8 for i in range(len(m))]
    assert summary["shards"] == -(-len(m) // 8) and rgb.shape[1:] == (3, SIZE[1], SIZE[0], 3)


def test_frames_and_K_equal_the_sources(weighted, data):
    out, _, _ = weighted
    m, rgb, K, _ = read_mix(out)
    for r in m.itertuples():
        g = zarr.open_group(str(data / r.dataset / "store.zarr" / r.sequence), mode="r")
        np.testing.assert_array_equal(rgb[r.index], g["rgb"][[r.prev, r.center, r.next]])
        np.testing.assert_array_equal(K[r.index], np.array(g.attrs["K"], np.float32))
    assert K.dtype == np.float32 and rgb.dtype == np.uint8


def test_store_layout_follows_the_contract(weighted):
    out, _, _ = weighted
    rgb = zarr.open_array(str(out / "triplets.zarr" / "rgb"), mode="r")
    W, H = SIZE
    assert rgb.chunks == (1, 3, H, W, 3) and rgb.shards == (8, 3, H, W, 3) and rgb.attrs["shard_triplets"] == 8
    assert zarr.open_array(str(out / "triplets.zarr" / "K"), mode="r").chunks == (8, 3, 3)
    assert pq.read_schema(out / "manifest.parquet").names == mixmod.MANIFEST_COLUMNS
    assert not (out / "partial").exists()
    info = json.loads((out / "mix.json").read_text())
    assert info["size"] == [W, H] and info["shard_triplets"] == 8 and info["seed"] == 7
    assert set(info["sources"]) == {"tum", "scannet"} and info["sources"]["tum"]["ingest_json"].startswith("sha256:")


@pytest.mark.slow
def test_same_seed_same_bytes_other_seed_other_order(weighted, data, tmp_path):
    out, _, _ = weighted
    again = tmp_path / "again"
    run(load_recipe(next(out.parent.glob("*.toml"))), data, again, seed=7)
    assert (again / "manifest.parquet").read_bytes() == (out / "manifest.parquet").read_bytes()
    assert json.loads((again / "mix.json").read_text())["checksums"] == json.loads((out / "mix.json").read_text())["checksums"]
    other = plan_mix(load_recipe(next(out.parent.glob("*.toml"))), data, seed=8).manifest
    first = pq.read_table(out / "manifest.parquet").to_pandas()
    assert list(zip(other.sequence, other.center)) != list(zip(first.sequence, first.center))
    assert sorted(ident(other).values()) == sorted(ident(first).values())  # the same weights, drawn anew


@pytest.mark.slow
def test_local_cluster_equals_threads(weighted, data, tmp_path):
    out, _, _ = weighted
    summary = run(load_recipe(next(out.parent.glob("*.toml"))), data, tmp_path / "cluster", seed=7, scheduler=None,
                  workers=2)
    assert (tmp_path / "cluster" / "manifest.parquet").read_bytes() == (out / "manifest.parquet").read_bytes()
    assert summary["checksums"] == json.loads((out / "mix.json").read_text())["checksums"]


@pytest.mark.slow
def test_existing_scheduler_address_same_result(weighted, data, tmp_path):
    from distributed import LocalCluster

    out, _, _ = weighted
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        summary = run(load_recipe(next(out.parent.glob("*.toml"))), data, tmp_path / "addr", seed=7,
                      scheduler=cluster.scheduler_address)
    assert summary["checksums"] == json.loads((out / "mix.json").read_text())["checksums"]
    assert (tmp_path / "addr" / "manifest.parquet").read_bytes() == (out / "manifest.parquet").read_bytes()


def test_leakage_guard_refuses_test_scenes(data, tmp_path):
    for dataset, scene, why in (("nyu", "rgbd_dataset_freiburg1_gen", "test frames"),
                                ("kitti", EIGEN_DRIVE, "Eigen test drive 2011_09_26_drive_0002")):
        r = recipe_file(tmp_path, f'name = "leak"\n[[source]]\ndataset = "tum"\n[[source]]\ndataset = "{dataset}"\n')
        with pytest.raises(LeakageError) as err:
            run(r, data, tmp_path / "out")
        assert f"{dataset}/{scene}" in str(err.value) and why in str(err.value)
        assert not (tmp_path / "out" / "mix.json").exists()
    r = recipe_file(tmp_path, 'drop_test_scenes = true\n[[source]]\ndataset = "nyu"\n[[source]]\ndataset = "kitti"\n')
    summary = run(r, data, tmp_path / "dropped")
    m = pq.read_table(tmp_path / "dropped" / "manifest.parquet").to_pandas()
    assert set(m.sequence) == {"rgbd_dataset_freiburg3_mixextra"}
    assert summary["dropped_test_scenes"] == ["kitti/" + EIGEN_DRIVE, "nyu/rgbd_dataset_freiburg1_gen"]


@pytest.mark.slow
def test_store_without_scene_facts_is_refused_in_one_line(data, tmp_path):
    """A store ingested before ingest recorded test scenes cannot be guarded: re-ingest it, the error says."""
    old = _copy_dataset(data / "tum", tmp_path / "data" / "tum")
    info = json.loads((old / "ingest.json").read_text())
    for entry in info["sequences"].values():
        for key in ("test_scene", "test_scene_reason", "derived_from"):
            del entry[key]
    (old / "ingest.json").write_text(json.dumps(info))
    r = recipe_file(tmp_path, '[[source]]\ndataset = "tum"\n')
    with pytest.raises(InputError, match=r"tum/ingest.json: sequence .* has no test_scene: the store predates scene "
                                         r"facts; re-ingest it \(`simvodis-data ingest tum ") as err:
        plan_mix(load_recipe(r), tmp_path / "data")
    assert "\n" not in str(err.value)


TOY = '''
"""A dataset with a test split of its own, unknown to the mix: scenes 1 and 3 are its benchmark's."""
import numpy as np

from simvodis_data.adapters.base import Camera, FrameData, FrameRef, SequenceSource, fixed_triplet_dt

NAME, VERSION, ENVIRONMENT, DEFAULT_TRIPLET_DT = "toyscenes", "1", "indoor", 0.1
READS, DEPTH_COST, OPTIONS = "nothing: frames are made up", "none", ()
default_triplet_dt = fixed_triplet_dt(DEFAULT_TRIPLET_DT)


def discover(paths, options):
    K = np.array([[40.0, 0, 31.5], [0, 40.0, 15.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (4, 12, 32, 64, 3), dtype=np.uint8)
    return [SequenceSource(f"scene{s}", str(paths[0]), Camera(K, (64, 32)), "indoor", 10.0,
                           [FrameRef(i / 10, f"scene{s}#{i}", key=i) for i in range(12)],
                           lambda ref, s=s: FrameData(images[s, ref.key]),
                           test_scene="toy benchmark test scene" if s % 2 else None) for s in range(4)]
'''


def test_a_new_dataset_with_its_own_test_scenes_needs_no_change_in_the_mix(tmp_path, monkeypatch):
    import textwrap

    from simvodis_data import adapters
    (tmp_path / "plugins").mkdir()
    (tmp_path / "plugins" / "toyscenes.py").write_text(textwrap.dedent(TOY))
    monkeypatch.setattr(adapters, "__path__", [*adapters.__path__, str(tmp_path / "plugins")])
    adapters._registry.cache_clear()
    try:
        ingest("toyscenes", [tmp_path], tmp_path / "data",
               IngestOptions(size=(64, 32), triplet_dt=0.1, min_motion=(0.0, 0.0), scheduler="threads"), progress=False)
    finally:
        adapters._registry.cache_clear()
    r = recipe_file(tmp_path, '[[source]]\ndataset = "toyscenes"\n')
    with pytest.raises(LeakageError) as err:
        plan_mix(load_recipe(r), tmp_path / "data")
    assert "toyscenes/scene1: toy benchmark test scene" in str(err.value) and "toyscenes/scene3" in str(err.value)
    assert "scene0" not in str(err.value)
    r = recipe_file(tmp_path, 'drop_test_scenes = true\n[[source]]\ndataset = "toyscenes"\n', "drop.toml")
    plan = plan_mix(load_recipe(r), tmp_path / "data")
    assert set(plan.manifest.sequence) == {"scene0", "scene2"} and plan.dropped == ["toyscenes/scene1", "toyscenes/scene3"]


@pytest.mark.slow
def test_val_mix_takes_val_triplets_only(data, tmp_path):
    r = recipe_file(tmp_path, '[[source]]\ndataset = "tum"\n[[source]]\ndataset = "valset"\n')
    train = plan_mix(load_recipe(r), data, split="train").manifest
    val = run(r, data, tmp_path / "val", split="val")
    m = pq.read_table(tmp_path / "val" / "manifest.parquet").to_pandas()
    assert set(train.dataset) == {"tum"} and set(m.dataset) == {"valset"} and val["split"] == "val"
    assert set(ident(m)) == source_triplets(data, "valset", "val")


@pytest.mark.slow
def test_sizes_must_agree_or_be_resized(data, tmp_path):
    r = recipe_file(tmp_path, '[[source]]\ndataset = "tum"\n[[source]]\ndataset = "big"\n')
    with pytest.raises(ValueError, match="different sizes.*64x32, 96x48"):
        plan_mix(load_recipe(r), data)
    run(r, data, tmp_path / "resized", size=SIZE)
    m, rgb, K, info = read_mix(tmp_path / "resized")
    assert info["resized"] and rgb.shape[1:] == (3, SIZE[1], SIZE[0], 3)
    r0 = m[m.dataset == "big"].iloc[0]
    g = zarr.open_group(str(data / "big" / "store.zarr" / r0.sequence), mode="r")
    want = cv2.resize(g["rgb"][r0.center], SIZE, interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(rgb[r0["index"], 1], want)
    np.testing.assert_allclose(K[r0["index"]], transform_K(np.array(g.attrs["K"]), make_plan((96, 48), SIZE, "resize")),
                               rtol=1e-6)


def test_missing_dataset_names_what_to_ingest(data):
    with pytest.raises(FileNotFoundError) as err:
        plan_mix(variant("a"), data.parent / "empty")
    for ds in ("kitti", "malaga", "scannet", "nyu", "tum"):
        assert f"variant a needs {data.parent / 'empty' / ds}, which does not exist: run `simvodis-data ingest {ds}" in str(err.value)
    with pytest.raises(FileNotFoundError, match=r"variant o needs .*/malaga, which does not exist: run `simvodis-data ingest malaga"):
        plan_mix(variant("o"), data)


@pytest.mark.slow
def test_interrupted_mix_resumes_keeping_verified_shards(weighted, data, tmp_path, monkeypatch):
    out, _, _ = weighted
    recipe = load_recipe(next(out.parent.glob("*.toml")))
    target = tmp_path / "resume"
    real = materialize.build_mix_shard

    def dies_at_3(task):
        if task.shard == 3:
            raise KeyboardInterrupt("interrupted")
        return real(task)

    monkeypatch.setattr(materialize, "build_mix_shard", dies_at_3)
    with pytest.raises(KeyboardInterrupt):
        run(recipe, data, target, seed=7, workers=1)
    monkeypatch.setattr(materialize, "build_mix_shard", real)
    assert not (target / "mix.json").exists()
    done = {p.name for p in (target / "partial" / "done").iterdir()}
    assert {f"{s:07d}.json" for s in range(3)} <= done and "0000003.json" not in done
    shard0 = target / "triplets.zarr" / "rgb" / "c" / "0" / "0" / "0" / "0" / "0"
    shard0.write_bytes(b"\0" * 100)  # a damaged finished shard must be rebuilt, not kept
    summary = run(recipe, data, target, seed=7, workers=1)
    assert summary["resumed"] and summary["kept_shards"] == len(done) - 1
    assert summary["checksums"] == json.loads((out / "mix.json").read_text())["checksums"]
    assert (target / "manifest.parquet").read_bytes() == (out / "manifest.parquet").read_bytes()


@pytest.mark.slow
def test_complete_mix_is_kept_unless_overwrite(weighted, data, tmp_path):
    out, _, _ = weighted
    recipe = load_recipe(next(out.parent.glob("*.toml")))
    with pytest.raises(FileExistsError, match="complete mix"):
        run(recipe, data, out, seed=7)
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="other files"):
        run(recipe, data, tmp_path, seed=7)


def test_recipes_shipped_and_checked(tmp_path):
    table = {"k": {"kitti"}, "o": {"kitti", "malaga"}, "r": {"tum"}, "i": {"scannet", "nyu", "tum"},
             "a": {"kitti", "malaga", "scannet", "nyu", "tum"}}
    assert set(variants()) == set(table)
    for name, datasets in table.items():
        v = variant(name)
        assert {s.dataset for s in v.sources} == datasets and all(s.weight == "repeat" and s.value == 1 for s in v.sources)
    bad = {
        "x = 1\n[[source]]\ndataset = 'tum'\n": "unknown key",
        "[[source]]\ndataset = 'tum'\nrepeat = 2\nchoose = 3\n": "not repeat and choose",
        "[[source]]\ndataset = 'tum'\nproportion = 0.5\n": "sum to 1",
        "[[source]]\ndataset = 'tum'\nchoose = 2.5\n": "integer",
        "[[source]]\ndataset = 'tum'\nrepeat = -1\n": ">= 0",
        "[[source]\ndataset = 'tum'\n": "not a valid TOML",
        "name = 'empty'\n": "no \\[\\[source\\]\\]",
    }
    for text, message in bad.items():
        with pytest.raises(InputError, match=message) as err:
            load_recipe(recipe_file(tmp_path, text))
        assert str(tmp_path / "r.toml") in str(err.value) and "\n" not in str(err.value)


def test_target_counts():
    from simvodis_data.pipeline.mix.recipes import RecipeSource

    s = [RecipeSource("a", None, "repeat", 2.0), RecipeSource("b", None, "choose", 30.0, replace=True),
         RecipeSource("c", None, "proportion", 0.5)]
    assert target_counts(s, [10, 7, 4]) == [20, 30, 50]  # fixed 50 = the other half
    p = [RecipeSource("a", None, "proportion", 0.25), RecipeSource("b", None, "proportion", 0.75)]
    assert target_counts(p, [100, 60]) == [40, 120]  # as long as everything once, rebalanced
    with pytest.raises(ValueError, match="has none"):
        target_counts([RecipeSource("a", None, "choose", 3.0)], [0])


@pytest.mark.slow
def test_proportions_in_a_mix(data, tmp_path):
    r = recipe_file(tmp_path, '[[source]]\ndataset = "tum"\nproportion = 0.75\n[[source]]\ndataset = "scannet"\nproportion = 0.25\n')
    m = plan_mix(load_recipe(r), data, seed=3).manifest
    n = len(source_triplets(data, "tum")) + len(source_triplets(data, "scannet"))
    assert len(m) == n and (m.dataset == "tum").sum() == round(0.75 * n) and (m.dataset == "scannet").sum() == round(0.25 * n)


@pytest.mark.slow
def test_bad_source_is_one_line_error(data, tmp_path):
    bad = tmp_path / "data"
    shutil.copytree(data / "tum", bad / "tum")
    t = pq.read_table(bad / "tum" / "triplets.parquet").to_pandas()
    t.loc[0, "next"] = 10_000
    pq.write_table(pa.Table.from_pandas(t, preserve_index=False), bad / "tum" / "triplets.parquet")
    synth.rerecord(bad / "tum")  # a table that its record vouches for, bad all the same
    with pytest.raises(InputError, match="triplets.parquet: triplet .* points past") as err:
        plan_mix("r", bad)
    assert "\n" not in str(err.value)


@pytest.mark.slow
def test_cli_mix_and_inspect(data, tmp_path):
    runner = CliRunner()
    out = tmp_path / "cli"
    res = runner.invoke(app, ["mix", "--variant", "r", "--data", str(data), "--out", str(out), "--scheduler", "threads",
                              "--shard-triplets", "4", "--seed", "2", "--quiet"])
    assert res.exit_code == 0, res.output
    n = len(source_triplets(data, "tum"))
    assert f"{n} triplets (tum {n})" in res.output
    res = runner.invoke(app, ["inspect", str(out)])
    assert res.exit_code == 0 and f"{n} train triplets" in res.output and "bytes/triplet" in res.output
    assert "indoor" in res.output and f"{-(-n // 4)} shards of 4" in res.output
    leak = recipe_file(tmp_path, '[[source]]\ndataset = "nyu"\n')
    res = runner.invoke(app, ["mix", "--recipe", str(leak), "--data", str(data), "--out", str(tmp_path / "x"),
                              "--scheduler", "threads", "--quiet"])
    assert res.exit_code == 2 and "error: recipe r would put 1 test scene" in res.output
    assert not (tmp_path / "x" / "mix.json").exists()
    res = runner.invoke(app, ["mix", "--variant", "nope", "--out", str(tmp_path / "y")])
    assert res.exit_code == 2 and "unknown variant" in res.output


@pytest.mark.slow
def test_s3_sources_and_output(s3, data, tmp_path):
    fs, options = s3
    fs.put(str(data / "tum"), "mixes/data/tum", recursive=True)
    local = run("r", data, tmp_path / "local", seed=7, shard_triplets=16)
    summary = mix("r", "s3://mixes/data", "s3://mixes/mix", seed=7, scheduler="threads", shard_triplets=16,
                  storage_options=options, progress=False)
    assert summary["checksums"] == local["checksums"] and summary["triplets"] == local["triplets"]
    assert fs.cat_file("mixes/mix/manifest.parquet") == (tmp_path / "local" / "manifest.parquet").read_bytes()
    g = zarr.open_group("s3://mixes/mix/triplets.zarr", mode="r", storage_options=options)
    np.testing.assert_array_equal(g["rgb"][:], zarr.open_group(str(tmp_path / "local" / "triplets.zarr"), mode="r")["rgb"][:])
    assert not fs.exists("mixes/mix/partial") and "bytes/triplet" in inspect_mix("s3://mixes/mix", options)
