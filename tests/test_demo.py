"""README's first command: `simvodis-data demo` runs every stage on generated data and leaves each stage's output."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_the_demo_runs_every_stage_and_leaves_their_outputs(tmp_path):
    res = subprocess.run([sys.executable, "-m", "simvodis_data.pipeline.cli", "demo", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    for stage in range(1, 8):
        assert f"[{stage}/7]" in res.stdout
    ingest = json.loads((tmp_path / "data" / "tum" / "ingest.json").read_text())
    mix = json.loads((tmp_path / "mixes" / "r" / "mix.json").read_text())
    assert ingest["counts"]["triplets"] > 0 and mix["triplets"] > 0
    assert (tmp_path / "runs" / "demo" / "checkpoints" / "last.pt").is_file()
    for metrics in ("depth", "trajectory"):
        assert json.loads((tmp_path / "eval" / metrics / "metrics.json").read_text())
    assert (tmp_path / "infer" / "trajectory.tum").is_file() and (tmp_path / "infer" / "preview.mp4").is_file()
    assert not (tmp_path / "infer.partial").exists()


def _fake_stages(seen: list, fail: bool = False):
    def stages(root, frames, steps, echo):
        (root / "output.bin").write_bytes(b"x" * 1024)
        seen.append(root)
        if fail:
            raise KeyboardInterrupt
        return root
    return stages


def test_the_temporary_demo_folder_is_removed_unless_kept(tmp_path, monkeypatch):
    import tempfile

    from simvodis_data.pipeline.cli import demo

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    seen, lines = [], []
    monkeypatch.setattr(demo, "_stages", _fake_stages(seen))
    demo.run_demo(None, echo=lines.append)
    assert not seen[-1].exists() and str(seen[-1]) in lines[-1]
    demo.run_demo(None, echo=lines.append, keep=True)
    assert (seen[-1] / "output.bin").is_file() and str(seen[-1]) in lines[-1]
    monkeypatch.setattr(demo, "_stages", _fake_stages(seen, fail=True))
    with pytest.raises(KeyboardInterrupt):  # Ctrl-C half way: the folder goes too
        demo.run_demo(None, echo=lines.append)
    assert not seen[-1].exists()


def test_a_given_demo_folder_is_kept(tmp_path, monkeypatch):
    from simvodis_data.pipeline.cli import demo

    seen = []
    monkeypatch.setattr(demo, "_stages", _fake_stages(seen))
    (tmp_path / "mine").mkdir()
    demo.run_demo(tmp_path / "mine", echo=lambda line: None)
    assert (tmp_path / "mine" / "output.bin").is_file()


def test_the_demo_writes_only_into_a_folder_it_made_or_an_empty_one(tmp_path, monkeypatch):
    from conftest import cli
    from simvodis_data.pipeline.cli import demo

    seen: list = []
    monkeypatch.setattr(demo, "_stages", _fake_stages(seen))
    home = tmp_path / "simvodis"  # README's layout: a store, a mix and a run of the user's
    for part in ("data/tum/ingest.json", "mixes/r/mix.json", "runs/demo/run.json"):
        (home / part).parent.mkdir(parents=True)
        (home / part).write_text("{}")
    (tmp_path / "file").write_text("mine")
    for out, why in ((home, "holds files the demo did not write"), (tmp_path / "file", "is not a folder")):
        res = cli("demo", "--out", out)
        lines = res.stderr.strip().splitlines()
        assert res.exit_code == 2 and len(lines) == 1 and why in lines[0], res.output
    assert not seen and sorted(p.name for p in home.iterdir()) == ["data", "mixes", "runs"]
    assert cli("demo", "--out", tmp_path / "new").exit_code == 0
    assert cli("demo", "--out", tmp_path / "new").exit_code == 0  # its own folder: a rerun may write there again
    assert len(seen) == 2
