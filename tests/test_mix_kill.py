"""Kill -9 harness for `simvodis-data mix` (issue 13): the real CLI in a subprocess, SIGKILLed at 8 points (the
plan, the first and a later shard file, a shard's done marker, the manifest, mix.json), then rerun: the rerun
takes over the dead run's lock with one warning and ends with the clean run's mix, by checksums, manifest and
`verify`."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

import synthetic_sources as synth
from conftest import cli
from simvodis_data.pipeline.storage.verify import verify

pytestmark = pytest.mark.slow  # a kill harness (the two-minute tier is `-m "not slow"`)

ROOT = Path(__file__).resolve().parents[1]
# (kill_at.py spec, what is being written when the process dies, (rerun resumed, shards it kept))
POINTS = [("plan.json:1", "partial/plan.json, the first file of a run", (False, 0)),
          ("/c/:1", "the first shard file", (True, 0)),
          ("/c/:4", "a shard file half way through the run", (True, 3)),
          ("chunk:2", "shard 1's K chunk, its rgb shard written", (True, 1)),
          ("0000002.json:1", "shard 2's done marker", (True, 2)),
          ("plan.json:2", "the plan, re-stamped with the run id", (True, 0)),
          ("manifest.parquet:1", "manifest.parquet, every shard written", (True, 16)),
          ("mix.json:1", "mix.json, partial/ already removed", (False, 0))]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("mix_kill")
    (root / "r.toml").write_text(synth.RECIPE)
    data = synth.write_sources(root / "data")
    args = ["mix", "--recipe", root / "r.toml", "--data", data, "--scheduler", "threads", "--workers", "1",
            "--shard-triplets", "8", "--size", "32x16", "--seed", "3", "--quiet"]
    clean = root / "clean"
    assert cli(*args, "--out", clean).exit_code == 0
    return [str(a) for a in args], clean


def what_it_holds(out: Path) -> tuple:
    info = json.loads((out / "mix.json").read_text())
    manifest = pq.read_table(out / "manifest.parquet").to_pandas()
    return info["checksums"], info["triplets"], {c: manifest[c].tolist() for c in manifest.columns}


@pytest.mark.parametrize("spec, point, kept", POINTS, ids=[p[0] for p in POINTS])
def test_a_mix_killed_at_any_point_reruns_to_the_clean_mix(setup, tmp_path, spec, point, kept):
    args, clean = setup
    out = tmp_path / "mix"
    killed = subprocess.run([sys.executable, str(ROOT / "tests" / "kill_at.py"), spec, *args, "--out", str(out)],
                            cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert killed.returncode == -9, (point, killed.stderr)
    assert not (out / "mix.json").exists() and Path(f"{out}.lock").exists()  # nothing complete; the lock left behind
    res = cli(*args, "--out", out)
    assert res.exit_code == 0, (point, res.output)
    assert [line for line in res.stderr.splitlines() if "took over the stale lock" in line], res.stderr
    assert what_it_holds(out) == what_it_holds(clean), point
    info = json.loads((out / "mix.json").read_text())
    assert (info["resumed"], info["kept_shards"]) == kept, point  # what a kill there costs
    report = verify(str(out), progress=False)
    assert report.ok, report.problems
    assert not Path(f"{out}.lock").exists()
    assert not [p for p in out.rglob("*") if p.name.endswith((".tmp", ".partial"))]
