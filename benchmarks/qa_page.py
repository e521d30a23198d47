"""What `inspect --html` costs against the ingest that made the store, and how fast the CLI answers a mistake.

    python benchmarks/qa_page.py                 # a 600-frame generated TUM sequence, 640x192
    python benchmarks/qa_page.py --frames 300 --repeat 3

1. The page: a generated TUM RGB-D sequence (depth and pose) is ingested with the default options (`ingest tum`,
   threads); then the QA page of the store is written (`write_page`), each --repeat times, alternating; the
   fastest of each is kept. The issue's goal: the page costs under 10 % of the ingest.
2. The CLI: `simvodis-data infer` into an existing OUT and with a video that has no intrinsics, `train` without
   --mix, and `--help` of infer, each a fresh process (the fastest of --repeat). Goals: a usage error in under
   2 s on the 2-core machine, --help in under 1 s.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from simvodis_data.core.run_folder import last_checkpoint
from simvodis_data.pipeline.ingest.run import IngestOptions, ingest
from simvodis_data.pipeline.cli.qa_page import write_page
from simvodis_data.pipeline.fixtures.tum import write_tum
from simvodis_data.pipeline.fixtures.video import make_clip, write_video


def page_against_ingest(root: Path, frames: int, repeat: int) -> dict:
    seq = write_tum(root / "raw", frames=frames, freiburg=1, name="bench")
    ingests, pages = [], []
    for _ in range(repeat):
        start = time.perf_counter()
        ingest("tum", [seq], root / "data", IngestOptions(overwrite=True, scheduler="threads"), progress=False)
        ingests.append(time.perf_counter() - start)
        start = time.perf_counter()
        write_page(root / "data" / "tum", str(root / "qa.html"), progress=False)
        pages.append(time.perf_counter() - start)
    return {"frames": frames, "ingest_s": min(ingests), "page_s": min(pages), "share": min(pages) / min(ingests),
            "page_mb": (root / "qa.html").stat().st_size / 2 ** 20}


def cli_answers(root: Path, repeat: int) -> dict:
    video = write_video(root / "clip" / "walk.mp4", make_clip([("move", 1.0)], fps=10.0, size=(160, 120)))
    run = root / "run"
    last_checkpoint(run).parent.mkdir(parents=True)
    last_checkpoint(run).write_bytes(b"never loaded: every case fails before the model")
    (root / "out").mkdir()
    cases = {"infer into an existing OUT": ["infer", video, "--run", run, "--out", root / "out", "--intrinsics",
                                            "100,100,80,60"],
             "infer, a video without intrinsics": ["infer", video, "--run", run, "--out", root / "new"],
             "train without --mix": ["train", "--out", root / "r"],
             "infer --help": ["infer", "--help"]}
    found = {}
    for name, args in cases.items():
        times = []
        for _ in range(repeat):
            start = time.perf_counter()
            subprocess.run([sys.executable, "-m", "simvodis_data.pipeline.cli", *map(str, args)], capture_output=True)
            times.append(time.perf_counter() - start)
        found[name] = min(times)
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        page = page_against_ingest(Path(tmp), args.frames, args.repeat)
        print(f"QA page of a {page['frames']}-frame TUM store: {page['page_s']:.2f} s, ingest {page['ingest_s']:.2f} s:"
              f" {page['share']:.1%} of the ingest (goal < 10 %); page {page['page_mb']:.1f} MB")
        cli = cli_answers(Path(tmp), args.repeat)
        for name, seconds in cli.items():
            goal = 1.0 if "help" in name else 2.0
            print(f"{name}: {seconds:.2f} s (goal < {goal:g} s)")
        print(json.dumps({"page": page, "cli": cli}))


if __name__ == "__main__":
    main()
