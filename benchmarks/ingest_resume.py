"""Ingest resume after kill -9 (issue 13 item 7): the rerun after a kill at ~60 % of the shards, against a clean
run, the same rerun of the code before per-shard done markers (a git worktree of it, `--before`), and the floor.

    python benchmarks/ingest_resume.py [--sequences 5] [--frames 64] [--before /work/main]

Each command is the real CLI in a fresh process (`--scheduler threads --workers 2`, 640x192), SIGKILLed by
tests/kill_at.py in the middle of a shard file. The floor is what a rerun cannot avoid: a rerun with nothing left
to do (killed while writing ingest.json: start-up, discovery, manifests) plus the missing share of the clean run's
shard work.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from simvodis_data.pipeline.fixtures.tum import write_tum  # noqa: E402

ARGS = ["--triplet-dt", "0.1", "--scheduler", "threads", "--workers", "2", "--quiet"]


def timed(cmd: list[str], code_root: Path, expect: int) -> float:
    env = {**os.environ, "PYTHONPATH": str(code_root)}
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=code_root, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if res.returncode != expect:
        raise SystemExit(f"{' '.join(cmd)}: exit {res.returncode}, expected {expect}\n{res.stderr[-2000:]}")
    return seconds


def ingest_cmd(raw: Path, out: Path) -> list[str]:
    return ["ingest", "tum", str(raw), "--out", str(out), *ARGS]


def killed_then_rerun(code_root: Path, point: str, raw: Path, out: Path) -> tuple[float, float]:
    kill = [sys.executable, str(code_root / "tests" / "kill_at.py"), point, *ingest_cmd(raw, out)]
    t_kill = timed(kill, code_root, -9)
    return t_kill, timed([sys.executable, "-m", "simvodis_data.pipeline.cli", *ingest_cmd(raw, out)], code_root, 0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sequences", type=int, default=5)
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--before", type=Path, default=None, help="a checkout of the code before this change")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="simvodis-resume-") as tmp:
        tmp = Path(tmp)
        one = write_tum(tmp / "render", frames=a.frames, freiburg=1, name="r")
        raw = tmp / "raw"
        for k in range(a.sequences):
            shutil.copytree(one, raw / f"rgbd_dataset_freiburg1_s{k}")
        shards = a.sequences * -(-a.frames // 32) * 2  # rgb and depth files
        at = round(0.6 * shards)
        load = lambda: open("/proc/loadavg").read().split()[0]
        print(f"{a.sequences} sequences x {a.frames} frames, {shards} shard files; kill at shard file {at} "
              f"({at / shards:.0%}); load {load()} at the start")
        clean = timed([sys.executable, "-m", "simvodis_data.pipeline.cli", *ingest_cmd(raw, tmp / "clean")], ROOT, 0)
        _, nothing = killed_then_rerun(ROOT, "ingest.json:1", raw, tmp / "nothing")
        t_kill, rerun = killed_then_rerun(ROOT, f"shard:{at}", raw, tmp / "new")
        rows = [("clean run", clean), ("killed run (until the kill)", t_kill), ("rerun, this code", rerun),
                ("rerun with nothing left (fixed cost)", nothing)]
        if a.before:
            _, old = killed_then_rerun(a.before, str(at), raw, tmp / "old")
            rows.append(("rerun, code before (--before)", old))
        floor = nothing + (1 - at / shards) * (clean - nothing)
        rows.append(("floor: fixed cost + missing share of the clean run", floor))
        for name, seconds in rows:
            print(f"{name:52s} {seconds:6.1f} s  {seconds / clean:5.2f} x clean  {seconds / floor:5.2f} x floor")
        print(f"load {load()} at the end")


if __name__ == "__main__":
    main()
