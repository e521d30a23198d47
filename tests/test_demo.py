"""README's first command: `simvodis-data demo` runs every stage on generated data and leaves each stage's output."""
from __future__ import annotations

import json
import subprocess
import sys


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
