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
