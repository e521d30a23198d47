"""Hostile files tried against the real CLI: exit code, wall time and the ingest process's own peak RSS.

Crafts every file of pipeline/fixtures/hostile.py (the same ones tests/test_hostile.py refuses), runs
`simvodis-data ingest` on each in a fresh process (address space capped at 4 GiB), and prints a Markdown table.
The first row is the floor of any refusal: the CLI refusing a folder that does not exist (interpreter start and
imports).

    python benchmarks/reliability.py [--workdir /tmp]
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from simvodis_data.pipeline.fixtures.hostile import craft_all, measure_ingest  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()))
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="hostile_", dir=args.workdir))
    try:
        cases = craft_all(work / "files")
        rows = [("(floor) a folder that does not exist", ("tum", str(work / "nothing")), None)]
        rows += [(c.what, c.args, c) for c in cases.values()]
        print(f"load average {os.getloadavg()[0]:.1f}\n")
        print("| file | size | exit | wall s | peak RSS MiB | error line |")
        print("| --- | ---: | ---: | ---: | ---: | --- |")
        for what, cli_args, case in rows:
            run = measure_ingest(cli_args, work / "out")
            line = run.stderr.strip().splitlines()
            text = line[0].replace(str(work / "files") + "/", "") if len(line) == 1 else f"{len(line)} lines!"
            size = _size(Path(cli_args[1])) if case else 0
            shown = f"{size / 1e6:.1f} MB" if size >= 1e6 else f"{size / 1e3:.1f} kB"
            print(f"| {what} | {shown} | {run.code} | {run.seconds:.2f} | {run.peak_rss / 2**20:.0f} | "
                  f"`{text[:110]}` |", flush=True)
            shutil.rmtree(work / "out", ignore_errors=True)
        print(f"\nload average {os.getloadavg()[0]:.1f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _size(path: Path) -> int:
    """Bytes on disk of the hostile input (a sparse file counts what it claims, as a reader sees it)."""
    if path.is_file():
        return path.stat().st_size
    return max((p.stat().st_size for p in path.rglob("*") if p.is_file()), default=0)


if __name__ == "__main__":
    main()
