"""Nothing lost: ingest removes only what it wrote, and refuses a target holding anything else."""
from __future__ import annotations

import json
import shutil

import pytest

from simvodis_data.pipeline.ingest import IngestOptions, ingest
from conftest import cli


def _ingest_cli(source, out, *more):
    return cli("ingest", "tum", source, "--out", out, "--triplet-dt", "0.1", "--quiet", *more)


def test_overwrite_keeps_a_raw_dataset_and_user_files_in_the_target(tum_sequence, tmp_path):
    """The reproduction: a raw TUM tree and a notes file under DATA/tum/ survive `ingest --overwrite`."""
    target = tmp_path / "data" / "tum"
    raw = shutil.copytree(tum_sequence, target / tum_sequence.name)
    (target / "notes.txt").write_text("mine")
    res = _ingest_cli(raw, tmp_path / "data", "--overwrite")
    assert res.exit_code == 2
    line = res.stderr.strip()
    assert len(line.splitlines()) == 1 and "inside the output folder" in line and str(raw) in line
    assert (raw / "rgb.txt").is_file() and (target / "notes.txt").read_text() == "mine"
    res = _ingest_cli(tum_sequence, tmp_path / "data", "--overwrite")  # an input elsewhere: the notes still stop it
    assert res.exit_code == 2 and "notes.txt" in res.stderr and "did not write" in res.stderr
    assert (target / "notes.txt").read_text() == "mine" and (raw / "rgb.txt").is_file()
    assert not (target / "ingest.json").exists()


def test_a_user_file_in_partial_is_never_deleted(tum_sequence, tmp_path):
    partial = tmp_path / "tum" / "partial"
    partial.mkdir(parents=True)
    (partial / "todo.md").write_text("mine")
    res = _ingest_cli(tum_sequence, tmp_path)
    assert res.exit_code == 2 and "partial/todo.md" in res.stderr
    assert (partial / "todo.md").read_text() == "mine"


def test_overwrite_replaces_only_what_ingest_wrote(tum_sequence, tmp_path):
    info = ingest("tum", [tum_sequence], tmp_path, IngestOptions(triplet_dt=0.1), progress=False)
    target = tmp_path / "tum"
    (target / "preview.png").write_bytes(b"old preview")
    (target / "partial").mkdir()  # an interrupted earlier overwrite's leftovers
    (target / "partial" / "gone.frames.parquet").write_bytes(b"")
    again = ingest("tum", [tum_sequence], tmp_path, IngestOptions(triplet_dt=0.1, overwrite=True), progress=False)
    assert again["sequences"] == info["sequences"]
    assert sorted(p.name for p in target.iterdir()) == ["frames.parquet", "ingest.json", "store.zarr", "triplets.parquet"]
    assert json.loads((target / "ingest.json").read_text())["counts"] == info["counts"]


@pytest.mark.parametrize("overwrite", [False, True])
def test_an_input_inside_the_target_is_refused(tum_sequence, tmp_path, overwrite):
    raw = shutil.copytree(tum_sequence, tmp_path / "tum" / "raw" / tum_sequence.name)
    with pytest.raises(ValueError, match="inside the output folder"):
        ingest("tum", [raw], tmp_path, IngestOptions(triplet_dt=0.1, overwrite=overwrite), progress=False)
    assert (raw / "rgb.txt").is_file()


def test_durable_writes_are_whole_and_their_temps_known(tmp_path):
    from simvodis_data.pipeline import durable

    path = durable.write_text(tmp_path / "ingest.json", "{}")
    assert path.read_text() == "{}" and [p.name for p in tmp_path.iterdir()] == ["ingest.json"]
    tmp = durable.temp_name(tmp_path / "ingest.json")
    assert tmp.parent == tmp_path and durable.temp_of(tmp.name) == "ingest.json" and durable.temp_of("notes.tmp") is None
    assert durable.temp_name(path) != tmp  # unique per call: two writers never share one


def test_a_crash_left_temp_of_ingest_is_not_a_user_file(tum_sequence, tmp_path):
    from simvodis_data.pipeline import durable

    target = tmp_path / "tum"
    target.mkdir()
    durable.temp_name(target / "ingest.json").write_text("half")
    info = ingest("tum", [tum_sequence], tmp_path, IngestOptions(triplet_dt=0.1, overwrite=True), progress=False)
    assert info["counts"]["frames"] == 40 and (target / "ingest.json").is_file()


# --- issue 24 item 4: numbers that size work are bounded by what exists ----------------------------------------


@pytest.fixture(scope="module")
def synth_data(tmp_path_factory):
    import synthetic_sources as synth

    return synth.write_sources(tmp_path_factory.mktemp("bounded") / "data")


def _recipe(tmp_path, body: str):
    path = tmp_path / "r.toml"
    path.write_text('[[source]]\ndataset = "tum"\n' + body)
    return path


def test_a_choose_above_what_exists_says_how_many_exist(synth_data, tmp_path):
    """Issue 24: choose = 10**12 passed validation and died in a 7.28 TiB MemoryError."""
    from simvodis_data.pipeline.errors import UsageError
    from simvodis_data.pipeline.mix import plan_mix

    with pytest.raises(UsageError, match=r"choose = 1000000000000 is more than the 57 triplets it has in this "
                                         r"split; .*replace = true"):
        plan_mix(_recipe(tmp_path, "choose = 1000000000000\n"), synth_data)
    res = cli("mix", "--recipe", _recipe(tmp_path, "choose = 58\n"), "--data", synth_data, "--out",
              tmp_path / "mix", "--scheduler", "threads", "--quiet")
    assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 1 and "57 triplets" in res.stderr
    plan = plan_mix(_recipe(tmp_path, "choose = 114\nreplace = true\n"), synth_data)
    assert len(plan.manifest) == 114  # with replace: every triplet twice


def test_a_huge_repeat_is_refused_and_the_plan_is_capped(synth_data, tmp_path, monkeypatch):
    """Issue 24: repeat = 1000000 planned 15 M triplets."""
    from simvodis_data.pipeline.errors import InputError, UsageError
    from simvodis_data.pipeline.mix import plan as plan_module
    from simvodis_data.pipeline.mix import plan_mix

    with pytest.raises(InputError, match=r"repeat of 1000000 is more than 1000"):
        plan_mix(_recipe(tmp_path, "repeat = 1000000\n"), synth_data)
    monkeypatch.setattr(plan_module, "MAX_TRIPLETS", 100)  # the cap a mix's stream accepts, made small
    with pytest.raises(UsageError, match=r"asks for 114 triplets \(from 57 available\), more than a mix may hold "
                                         r"\(100\)"):
        plan_mix(_recipe(tmp_path, "repeat = 2\n"), synth_data)


@pytest.mark.parametrize("command", [["ingest", "tum", "NOWHERE", "--out", "OUT", "--workers", "0"],
                                     ["ingest", "video", "NOWHERE", "--out", "OUT", "--workers", "-3"],
                                     ["mix", "--variant", "r", "--data", "OUT", "--out", "OUT/m", "--workers", "-1"],
                                     ["mix", "--variant", "r", "--data", "OUT", "--out", "OUT/m", "--workers", "0"],
                                     ["train", "--mix", "OUT/m", "--out", "OUT/run", "--workers", "-1"]])
def test_workers_is_checked_at_the_option_for_every_command(tmp_path, command):
    args = [str(tmp_path / a) if a in ("NOWHERE", "OUT") else a.replace("OUT", str(tmp_path)) for a in command]
    res = cli(*args)
    assert res.exit_code == 2 and res.stderr.strip().splitlines() == [
        f"error: --workers must be at least {0 if command[0] == 'train' else 1}, got {command[-1]}"], res.output
    assert not list(tmp_path.iterdir())


def test_workers_is_checked_by_the_python_api_too(tum_sequence, tmp_path):
    from simvodis_data.pipeline.errors import UsageError
    from simvodis_data.pipeline.mix import mix

    with pytest.raises(UsageError, match="--workers must be at least 1, got 0"):
        ingest("tum", [tum_sequence], tmp_path, IngestOptions(workers=0), progress=False)
    with pytest.raises(UsageError, match="--workers must be at least 1, got -1"):
        mix("r", tmp_path, tmp_path / "m", workers=-1, progress=False)
