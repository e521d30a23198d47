"""The trainer's data_wait_frac with the real stream: a short `simvodis-data train` on CPU (resnet18, no
pretrained weights), read back from the run's metrics.jsonl.

    python benchmarks/stream_wait.py [--work DIR] [--size 128x40] [--frames 90] [--steps 30] [--workers 2] [--batch 4]

The mix is made the way the demo makes its own: a generated room rendered in TUM RGB-D's layout
(pipeline/fixtures), ingested at --size, mixed as variant r. Training runs as a user runs it, in its own process
(`simvodis-data train ... --max-steps STEPS --log-every 5`); every logged window's data_wait_frac (time waiting
for the next batch / time of the window's steps) and examples_per_s are printed, with the load average at the
start and at the end of the run.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from simvodis_data.pipeline.cli.demo import demo_mix  # noqa: E402


def loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", default=None, help="working folder (its mix is reused)")
    p.add_argument("--size", default="128x40")
    p.add_argument("--frames", type=int, default=90)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--batch", type=int, default=4)
    args = p.parse_args(argv)
    W, H = (int(v) for v in args.size.split("x"))
    work = Path(args.work or tempfile.mkdtemp(prefix="stream-wait-"))
    mix = work / "mixes" / "r"
    if not (mix / "mix.json").exists():
        demo_mix(work, args.frames, (W, H), echo=lambda line: None, progress=False)
    run = work / "run"
    shutil.rmtree(run, ignore_errors=True)
    load0, t = loadavg(), time.time()
    subprocess.run([sys.executable, "-m", "simvodis_data.pipeline.cli", "train", "--mix", str(mix), "--out", str(run),
                    "--backbone", "resnet18", "--no-pretrained", "--device", "cpu", "--workers", str(args.workers),
                    "--batch-size", str(args.batch), "--max-steps", str(args.steps), "--epochs", "1000",
                    "--log-every", "5", "--quiet"], check=True, cwd=ROOT)
    wall, load1 = time.time() - t, loadavg()
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    triplets = json.loads((mix / "mix.json").read_text())["triplets"]
    print(f"{triplets} triplets at {W}x{H}, batch {args.batch}, {args.workers} workers, {args.steps} steps in "
          f"{wall:.0f} s; load average {load0} at the start, {load1} at the end")
    print("| step | epoch | data_wait_frac | examples/s |\n| ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['step']} | {r['epoch']} | {100 * r['data_wait_frac']:.2f} % | {r['examples_per_s']:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
