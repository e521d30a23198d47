"""First batch from process start: `TripletStream(mix).loader(num_workers=2)` in a fresh interpreter.

    python benchmarks/stream_first_batch.py [--work DIR] [--triplets 64] [--repeats 3] [--contexts spawn,forkserver,fork]

Each run is a new `python -c` process that imports the stream, opens the mix, builds the loader with the given
multiprocessing context and takes one batch (batch 8, shuffle and augmentation on); the clock starts at the
parent's Popen, so interpreter start and imports count, as they do for a user. The child reports when its
imports, the stream and the first batch were done; the whole command's wall time (worker shutdown and
interpreter exit included) is measured too. Contexts run alternating, /proc/loadavg recorded at each run.
  forked      workers.worker_context(fork_here=True) as the child's first statement: the server is a fork of
              the child after it imported torch, cv2, zarr and the stream (what `simvodis-data train` does)
  early       workers.worker_context() as the child's first statement: a fresh interpreter preloading those
              modules, whose imports overlap the child's own
  default     the same server, started at loader() (a script that does not call worker_context first)
  spawn       fresh interpreters: each worker imports torch, the stream, cv2 itself (the default until 2026-12-18)
  forkserver  pipeline/forkserver.py's context() preloading the same modules, started at loader()
  fork        workers forked from the trainer's own process (a reference: the loader does not default to it)
The mix is benchmarks/peers.py's (rendered 640x192 triplets, the mix's codec), made once in --work.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CHILD = """
import json, sys, time
PRELOAD = ["torch", "cv2", "zarr", "simvodis_data.pipeline.stream.loader"]
if sys.argv[2] in ("early", "forked"):  # first thing, as `simvodis-data train` does
    from simvodis_data.pipeline.stream import workers
    workers.worker_context(fork_here=sys.argv[2] == "forked")
from simvodis_data.pipeline.stream.loader import TripletStream
t_import = time.time()
ds = TripletStream(sys.argv[1], shuffle=True, seed=0, augment=True, batch_size=8)
t_stream = time.time()
context = sys.argv[2]
if context == "forkserver":
    from simvodis_data.pipeline import forkserver
    context = forkserver.context(PRELOAD)
kw = {} if context in ("default", "early", "forked") else {"multiprocessing_context": context}
batch = next(iter(ds.loader(num_workers=2, **kw)))
t_first = time.time()
assert batch["frames"].shape[0] == 8
print(json.dumps({"import": t_import, "stream": t_stream, "first": t_first}), flush=True)
ds.close()
"""


def loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def one(mix: Path, context: str) -> dict:
    load = loadavg()
    start = time.time()
    out = subprocess.run([sys.executable, "-c", CHILD, str(mix), context], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout
    end = time.time()
    t = json.loads(out.strip().splitlines()[-1])
    return {"context": context, "load": load, "imports": t["import"] - start, "stream": t["stream"] - t["import"],
            "loader_to_first": t["first"] - t["stream"], "first_batch": t["first"] - start, "command": end - start}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", default=None, help="folder holding (or to hold) the mix, as benchmarks/peers.py's --work")
    p.add_argument("--triplets", type=int, default=64)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--contexts", default="forked,early,default,spawn,fork")
    args = p.parse_args(argv)
    work = Path(args.work or tempfile.mkdtemp(prefix="first-batch-"))
    mix = work / "mix"
    if not (mix / "mix.json").exists():
        from benchmarks.peers import make_mix

        make_mix(work, args.triplets, 4)
    contexts = args.contexts.split(",")
    runs = []
    for r in range(args.repeats):
        for c in contexts[r % len(contexts):] + contexts[:r % len(contexts)]:
            runs.append(one(mix, c))
            print(json.dumps(runs[-1]), flush=True)
    print("\n| context | first batch from process start | imports | stream open | loader() to first batch "
          "| whole command | load average of each run |\n| --- | ---: | ---: | ---: | ---: | ---: | --- |")
    for c in contexts:
        rs = [r for r in runs if r["context"] == c]
        med = {k: statistics.median(r[k] for r in rs) for k in ("first_batch", "imports", "stream", "loader_to_first",
                                                                 "command")}
        print(f"| {c} | {med['first_batch']:.2f} s | {med['imports']:.2f} s | {med['stream']:.2f} s "
              f"| {med['loader_to_first']:.2f} s | {med['command']:.2f} s | {'; '.join(r['load'] for r in rs)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
