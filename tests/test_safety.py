"""Nothing lost: ingest removes only what it wrote, and refuses a target holding anything else."""
from __future__ import annotations

import json
import shutil

import pytest

from simvodis_data.pipeline.ingest.run import IngestOptions, ingest
from conftest import cli


def _ingest_cli(source, out, *more):
    return cli("ingest", "tum", source, "--out", out, "--triplet-dt", "0.1", "--quiet", *more)


@pytest.mark.slow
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


@pytest.mark.slow
def test_a_user_file_in_partial_is_never_deleted(tum_sequence, tmp_path):
    partial = tmp_path / "tum" / "partial"
    partial.mkdir(parents=True)
    (partial / "todo.md").write_text("mine")
    res = _ingest_cli(tum_sequence, tmp_path)
    assert res.exit_code == 2 and "partial/todo.md" in res.stderr
    assert (partial / "todo.md").read_text() == "mine"


@pytest.mark.slow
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
    from simvodis_data.core import durable

    path = durable.write_text(tmp_path / "ingest.json", "{}")
    assert path.read_text() == "{}" and [p.name for p in tmp_path.iterdir()] == ["ingest.json"]
    tmp = durable.temp_name(tmp_path / "ingest.json")
    assert tmp.parent == tmp_path and durable.temp_of(tmp.name) == "ingest.json" and durable.temp_of("notes.tmp") is None
    assert durable.temp_name(path) != tmp  # unique per call: two writers never share one


@pytest.mark.slow
def test_a_crash_left_temp_of_ingest_is_not_a_user_file(tum_sequence, tmp_path):
    from simvodis_data.core import durable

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
    from simvodis_data.core.errors import UsageError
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
    from simvodis_data.core.errors import InputError, UsageError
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


@pytest.mark.slow
def test_workers_is_checked_by_the_python_api_too(tum_sequence, tmp_path):
    from simvodis_data.core.errors import UsageError
    from simvodis_data.pipeline.mix import mix

    with pytest.raises(UsageError, match="--workers must be at least 1, got 0"):
        ingest("tum", [tum_sequence], tmp_path, IngestOptions(workers=0), progress=False)
    with pytest.raises(UsageError, match="--workers must be at least 1, got -1"):
        mix("r", tmp_path, tmp_path / "m", workers=-1, progress=False)


# --- issue 24 item 3: faults of the machine are one line -------------------------------------------------------


import contextlib  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
from pathlib import Path  # noqa: E402


@contextlib.contextmanager
def small_disk(where: Path, size: str = "8m", options: str = ""):
    """A tmpfs of `size` at `where` (root only; the test is skipped where mounting is not permitted)."""
    where.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}{options}", "tmpfs", str(where)],
                          capture_output=True)
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def fill(disk: Path, leave: int) -> None:
    """Fill a small disk, leaving `leave` bytes free."""
    free = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
    (disk / "ballast").write_bytes(b"\0" * max(free - leave, 0))


def one_line(res) -> str:
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), res.output
    return lines[0]


@pytest.mark.slow
def test_ingest_and_mix_on_a_full_disk_are_one_line_and_leave_nothing(tum_sequence, tum_store, tmp_path):
    with small_disk(tmp_path / "disk", "2m") as disk:
        line = one_line(_ingest_cli(tum_sequence, disk / "data"))
        assert line.startswith(f"error: {disk / 'data' / 'tum'}") and "no space left on the device" in line, line
        assert sorted(p.name for p in disk.iterdir()) == []  # what it wrote is gone: the disk is as it was
        res = cli("mix", "--variant", "r", "--data", tum_store.parent, "--out", disk / "mix", "--scheduler",
                  "threads", "--quiet")
        line = one_line(res)  # refused before any work: the mix knows its size
        assert line.startswith(f"error: {disk / 'mix'}: no space left on the device for this mix: it needs about ")
        assert sorted(p.name for p in disk.iterdir()) == []


@pytest.mark.slow
def test_ingest_refuses_up_front_where_its_estimate_does_not_fit(tum_sequence, tmp_path, monkeypatch):
    """Issue 24 item 3: ingest knows its size before the work; the disk's free space is faked in-process."""
    from simvodis_data.pipeline.ingest import write as ingest_shards
    from simvodis_data.pipeline.storage import location

    sized = []
    real = ingest_shards.needed_bytes
    monkeypatch.setattr(ingest_shards, "needed_bytes", lambda *a: sized.append(real(*a)) or sized[-1])
    monkeypatch.setattr(location, "free_bytes", lambda folder: 10**6)
    line = one_line(_ingest_cli(tum_sequence, tmp_path / "data"))
    assert line == (f"error: {tmp_path / 'data' / 'tum'}: no space left on the device (needs about "
                    f"{sized[0] / 1e6:.0f} MB, 1.0 MB free); free some space and run the same command again")
    assert not (tmp_path / "data").exists()  # nothing left behind, not even the DATA folder it made
    monkeypatch.setattr(location, "free_bytes", lambda folder: None)  # an object store: not checked, not sized
    assert _ingest_cli(tum_sequence, tmp_path / "data").exit_code == 0 and len(sized) == 1
    written = sum(p.stat().st_size for p in (tmp_path / "data" / "tum" / "store.zarr").rglob("*")
                  if p.is_file() and p.name != "zarr.json")
    assert abs(sized[0] / written - 1) < 0.03, (sized[0], written)  # within a few %


@pytest.mark.slow
def test_a_mix_that_fills_the_disk_midway_leaves_nothing(tum_store, tmp_path, monkeypatch):
    from simvodis_data.pipeline.mix import materialize

    monkeypatch.setattr(materialize, "_space_needed", lambda *a: 10**9)  # an estimate the disk passed, then wrong
    with small_disk(tmp_path / "disk", "4m") as disk:
        res = cli("mix", "--variant", "r", "--data", tum_store.parent, "--out", disk / "mix", "--scheduler",
                  "threads", "--quiet")
        assert "no space left on the device (needs about 1000 MB" in one_line(res)
        assert sorted(p.name for p in disk.iterdir()) == []


def test_a_read_only_folder_an_unknown_protocol_and_a_lock_folder_are_one_line(tum_sequence, tum_store, tmp_path):
    with small_disk(tmp_path / "ro", "1m", ",ro") as ro:
        assert "is on a read-only file system" in one_line(_ingest_cli(tum_sequence, ro / "data"))
        line = one_line(cli("mix", "--variant", "r", "--data", tum_store.parent, "--out", ro / "mix", "--quiet"))
        assert line == f"error: {ro / 'mix.lock'}: is on a read-only file system: give an --out that can be written"
    for args in (("ingest", "tum", tum_sequence, "--out", "bogus://bucket/data", "--quiet"),
                 ("mix", "--variant", "r", "--data", tum_store.parent, "--out", "bogus://bucket/mix", "--quiet"),
                 ("mix", "--variant", "r", "--data", "bogus://bucket/data", "--out", tmp_path / "m", "--quiet"),
                 ("train", "--mix", "bogus://bucket/mix", "--out", tmp_path / "run", "--quiet")):
        assert "unknown storage protocol 'bogus'" in one_line(cli(*args)), args
    (tmp_path / "locked" / "tum.lock").mkdir(parents=True)
    assert one_line(_ingest_cli(tum_sequence, tmp_path / "locked")) == (
        f"error: {tmp_path / 'locked' / 'tum.lock'}: is a folder where the lock file goes: move it away")


def test_s3_without_credentials_is_one_line(tum_store, tmp_path, monkeypatch):
    pytest.importorskip("s3fs")
    for name in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_PROFILE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "none"))
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "none"))
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")  # no wait on the instance metadata service
    options = '{"client_kwargs": {"endpoint_url": "http://127.0.0.1:9"}}'  # nothing listens: no request may be needed
    res = cli("mix", "--variant", "r", "--data", tum_store.parent, "--out", "s3://bucket/mix", "--quiet",
              "--storage-options", options)
    assert one_line(res) == ("error: s3://bucket/mix: no credentials for this object store: set them (environment, "
                             "config file) or pass --storage-options")


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """A tiny trained run and a 3 s clip to infer on (as tests/test_infer.py makes them)."""
    from simvodis_data.model.train import train
    from simvodis_data.pipeline.fixtures.video import make_clip, write_video
    from simvodis_data.pipeline.cli.training import save_run
    from test_train import _batches, _config

    folder = tmp_path_factory.mktemp("run")
    config = _config(folder, epochs=1, max_steps=1)
    save_run(folder, "MIX", None, 0, config)
    train(config, lambda epoch, state: _batches(1))
    clip = make_clip([("move", 3.0)], fps=10.0, size=(256, 192), environment="indoor")
    path = write_video(tmp_path_factory.mktemp("clip") / "walk.mp4", clip)
    K = clip.K
    return folder, path, ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))


def _infer_args(small_run, out):
    run, clip, intrinsics = small_run
    return ["infer", clip, "--run", run, "--out", out, "--intrinsics", intrinsics, "--size", "128x64",
            "--environment", "indoor", "--max-detections", "1", "--batch-size", "1", "--quiet"]


@pytest.mark.slow
def test_infer_on_a_full_disk_stops_at_the_first_failed_write(small_run, tmp_path, monkeypatch):
    """Issue 24: 23 x `libpng error: Write Error`, the failure only after all the compute, OUT.partial left."""
    from simvodis_data.pipeline.infer import run as infer_module

    pushed = []
    real = infer_module.FeatureWindow.push
    monkeypatch.setattr(infer_module.FeatureWindow, "push", lambda self, *a: pushed.append(1) or real(self, *a))
    with small_disk(tmp_path / "disk", "8m") as disk:
        fill(disk, 160_000)  # room for OUT.partial's first files, not for the ten frames'
        res = cli(*_infer_args(small_run, disk / "out"))
        line = one_line(res)
        assert "no space left on the device" in line and "libpng" not in res.output, res.output
        assert sorted(p.name for p in disk.iterdir()) == ["ballast"]  # no OUT, no OUT.partial
    assert len(pushed) < 10  # stopped at the writer's first failure, not after every frame's compute


@pytest.mark.slow
def test_infer_and_eval_into_a_read_only_folder_or_a_url_are_one_line(small_run, tum_sequence, tmp_path):
    """Found by benchmarks/reliability.py --faults: tracebacks, and eval wrote `--out bogus://b/e` into ./bogus:."""
    gt = tum_sequence / "groundtruth.txt"
    for command, args in (("infer", _infer_args(small_run, "bogus://b/out")),
                          ("eval", ["eval", "trajectory", gt, gt, "--out", "s3://bucket/eval"])):
        scheme = str(args[args.index("--out") + 1]).split(":")[0]
        assert f"{command} writes to a local folder, not to a {scheme}:// URL" in one_line(cli(*args))
    assert not Path("bogus:").exists() and not Path("s3:").exists()
    res = cli("eval", "trajectory", gt, gt, "--out", f"file://{tmp_path / 'local'}")
    assert res.exit_code == 0 and (tmp_path / "local" / "metrics.json").is_file()
    with small_disk(tmp_path / "ro", "1m", ",ro") as ro:
        line = one_line(cli(*_infer_args(small_run, ro / "out")))
        assert line == f"error: {ro / 'out.partial'}: is on a read-only file system: give an --out that can be written"
        line = one_line(cli("eval", "trajectory", gt, gt, "--out", ro / "eval"))
        assert line == f"error: {ro / 'eval'}: is on a read-only file system: give an --out that can be written"


@pytest.mark.slow
def test_infer_killed_just_before_its_rename_is_finished_by_a_rerun(small_run, tmp_path, monkeypatch):
    """The marker stays in OUT.partial until after the rename: a run killed in between is redone, not refused."""
    from simvodis_data.pipeline.infer import run as infer_module

    def killed():
        raise KeyboardInterrupt

    monkeypatch.setattr(infer_module.os, "sync", killed)  # the step right before the rename
    res = cli(*_infer_args(small_run, tmp_path / "out"))
    assert res.exit_code != 0, res.output  # killed: no OUT
    assert (tmp_path / "out.partial").is_dir() and not (tmp_path / "out").exists()
    monkeypatch.undo()
    res = cli(*_infer_args(small_run, tmp_path / "out"))
    assert res.exit_code == 0, res.output
    assert (tmp_path / "out" / "summary.json").is_file() and not (tmp_path / "out.partial").exists()
    assert not (tmp_path / "out" / infer_module.MARKER).exists()


# --- issue 24 item 2: confinement by resolved path --------------------------------------------------------------


def _listed(seq: Path, listing: str, line: int) -> Path:
    entry = (seq / listing).read_text().splitlines()[line - 1].split()[1]
    return seq / entry


@pytest.mark.slow
def test_a_symlink_out_of_the_dataset_is_refused(tum_sequence, tmp_path):
    """Issue 24: `ln -sf OUTSIDE/secret.png rgb/<name on line 6 of rgb.txt>` was ingested, exit 0."""
    secret = tmp_path / "outside" / "secret.png"
    secret.parent.mkdir()
    for listing in ("rgb.txt", "depth.txt"):
        seq = shutil.copytree(tum_sequence, tmp_path / listing / tum_sequence.name)
        frame = _listed(seq, listing, 6)
        shutil.copy(frame, secret)
        frame.unlink()
        frame.symlink_to(secret)
        line = one_line(_ingest_cli(seq, tmp_path / listing / "data"))
        assert line.startswith(f"error: {frame}: resolves to {secret}, outside its sequence's folder"), line
        assert not (tmp_path / listing / "data" / "tum" / "ingest.json").exists()
    seq = shutil.copytree(tum_sequence, tmp_path / "listing" / tum_sequence.name)
    shutil.move(seq / "rgb.txt", tmp_path / "outside" / "rgb.txt")  # a listing file out of the dataset, linked in
    (seq / "rgb.txt").symlink_to(tmp_path / "outside" / "rgb.txt")
    assert "outside the dataset folders given" in one_line(_ingest_cli(seq, tmp_path / "listing" / "data"))


def test_a_frame_linked_to_a_sibling_sequence_is_refused(tmp_path):
    """Issue 24 item 2: the resolved file must lie inside the resolved sequence folder, not merely the input."""
    from simvodis_data.pipeline.fixtures.tum import write_tum

    a, b = (write_tum(tmp_path / "tum", frames=8, freiburg=1, name=n) for n in ("a", "b"))
    frame, sibling = _listed(a, "rgb.txt", 6), _listed(b, "rgb.txt", 6)  # line 6: the third frame
    frame.unlink()
    frame.symlink_to(sibling)
    line = one_line(_ingest_cli(tmp_path / "tum", tmp_path / "data", "--allow-no-triplets"))
    assert line.startswith(f"error: {frame}: resolves to {sibling}, outside its sequence's folder ({a}"), line
    frame.unlink()
    frame.symlink_to(os.path.relpath(a / "rgb" / "kept.png", frame.parent))  # a link within the sequence is fine
    shutil.copy(sibling, a / "rgb" / "kept.png")
    assert _ingest_cli(tmp_path / "tum", tmp_path / "data", "--allow-no-triplets").exit_code == 0


@pytest.mark.slow
def test_a_symlinked_dataset_folder_on_the_command_line_is_fine(tum_sequence, tmp_path):
    link = tmp_path / "links" / tum_sequence.name
    link.parent.mkdir()
    link.symlink_to(tum_sequence, target_is_directory=True)
    res = _ingest_cli(link, tmp_path / "data", "--workers", "2")  # the local cluster: checked in worker processes
    assert res.exit_code == 0, res.output


@pytest.mark.slow
def test_overwrite_refuses_a_foreign_file_deep_inside_the_store(tum_sequence, tmp_path):
    """Issue 24 item 6: a file placed inside store.zarr/ was deleted by --overwrite (the check stopped at the top)."""
    ingest("tum", [tum_sequence], tmp_path, IngestOptions(triplet_dt=0.1), progress=False)
    mine = tmp_path / "tum" / "store.zarr" / "notes" / "mine.txt"
    mine.parent.mkdir()
    mine.write_text("mine")
    res = _ingest_cli(tum_sequence, tmp_path, "--overwrite")
    assert "store.zarr/notes/mine.txt, which ingest did not write" in one_line(res)
    assert mine.read_text() == "mine" and (tmp_path / "tum" / "ingest.json").is_file()
