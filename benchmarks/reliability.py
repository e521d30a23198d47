"""Hostile files tried against the real CLI: exit code, wall time and the ingest process's own peak RSS.

Crafts every file of pipeline/fixtures/hostile.py (the same ones tests/test_hostile.py refuses), runs
`simvodis-data ingest` on each in a fresh process (address space capped at 4 GiB), and prints a Markdown table.
The first row is the floor of any refusal: the CLI refusing a folder that does not exist (interpreter start and
imports).

With --faults, faults of the machine instead (`fault_groups`): ingest, mix and verify of a generated 40-frame TUM
sequence (64x32) through the real CLI, each a fresh process, under an unknown storage protocol, a read-only
folder and a full disk (small tmpfs mounts: root only, else that group is skipped saying why), and SIGTERM and
SIGKILL at fixed times into an ingest and a mix, each followed by a rerun of the same command whose `files` record
(size and sha256 of every file, pipeline/contents.py) must equal a clean run's.

With --audit, the third outside audit's cases (issue 37) instead: benchmarks/reliability_audit.py, a table a group
and a summary (cases tried, clean, not clean); --only TEXT,... runs the groups or cases whose name holds one of them.

    python benchmarks/reliability.py [--workdir /tmp] [--faults | --audit [--only TEXT]]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from simvodis_data.pipeline.fixtures.hostile import craft_all, measure_ingest  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()))
    ap.add_argument("--faults", action="store_true", help="faults of the machine instead of hostile files")
    ap.add_argument("--audit", action="store_true", help="issue 37's audit cases instead of hostile files")
    ap.add_argument("--only", help="with --audit: only the groups or cases whose name holds one of these (comma-separated)")
    args = ap.parse_args()
    if args.audit:
        from reliability_audit import run_audit  # beside this script

        return run_audit(args.workdir, args.only)
    if args.faults:
        return fault_groups(args.workdir)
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


# --- faults of the machine ------------------------------------------------------------------------------------


def _cli(*args, wait: float | None = None, sig: int | None = None, quiet: bool = True) -> tuple[int, list[str]]:
    """The CLI in a fresh process (its own process group); with `sig`, sent to the group `wait` s after start."""
    proc = subprocess.Popen([sys.executable, "-m", "simvodis_data.pipeline.cli", *map(str, args),
                             *(["--quiet"] if quiet else [])],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    if sig is not None:
        time.sleep(wait)
        if proc.poll() is None:
            os.killpg(proc.pid, sig)
    _, err = proc.communicate()
    return proc.returncode, err.strip().splitlines()


def _ended(code: int, lines: list[str], again: int, said: list[str], same: bool) -> str:
    """How a killed run and its rerun ended, in a table cell."""
    first = "finished before the signal" if code == 0 else f"exit {code}, {len(lines)} line(s)"
    rerun = "" if code == 0 else f"; rerun exit {again}" + (f" `{said[0][:80]}`" if said else "")
    return f"{'clean' if same else 'NOT CLEAN'}: {first}{rerun}; files {'equal to' if same else 'differ from'} a clean run's"


def _record(folder: Path, name: str) -> dict:
    return json.loads((folder / name).read_text())["files"]


def _mount(where: Path, options: str) -> str | None:
    """A tmpfs at `where`; the reason it could not be mounted, or None."""
    where.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True, text=True)
    return done.stderr.strip() or f"mount exit {done.returncode}" if done.returncode else None


def _on_small_disks(work: Path, who: str, full: str, cases: list, rows: list, one_line) -> None:
    """Each case (name, run(disk) -> (exit code, lines), the disks it is for: "ro", "full") on a read-only tmpfs
    and on a full one of `full` bytes; then what was left on each."""
    for key, group, options, expect in (("ro", "read-only folder", "size=1m,ro", "read-only file system"),
                                        ("full", "full disk", f"size={full}", "no space left on")):
        disk = work / f"{key}_{who.split(',')[0]}"
        why = _mount(disk, options)
        if why:
            rows.append((group, who, f"skipped: cannot mount a tmpfs ({why})"))
            continue
        try:
            for what, run, disks in cases:
                if key in disks:
                    one_line(group, what, run(disk), expect)
            left = sorted(p.name for p in disk.iterdir())
            rows.append((group, f"left on the disk by {who}", "clean: nothing" if not left else f"NOT CLEAN: {left}"))
        finally:
            subprocess.run(["umount", "-l", str(disk)], check=False)


def _outputs(folder: Path) -> dict[str, str]:
    """sha256 of every file an infer wrote, but its JSON (which holds wall times)."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.suffix != ".json"}


def infer_and_eval_faults(work: Path, seq: Path, mix: Path, one_line) -> list[tuple[str, str, str]]:
    """infer (a generated clip, an untrained resnet18 run) and eval trajectory under the same faults."""
    from simvodis_data.pipeline.fixtures.video import make_clip, write_video

    rows: list[tuple[str, str, str]] = []
    run, data, mix = work / "run", work / "data_128", work / "mix_128"  # the pose branch wants frames over 64x32
    for args in (("ingest", "tum", seq, "--out", data, "--size", "128x48", "--triplet-dt", "0.1"),
                 ("mix", "--variant", "r", "--data", data, "--out", mix, "--scheduler", "threads")):
        code, lines = _cli(*args)
        assert code == 0, f"{args[0]} at 128x48 failed: {lines[-1:]}"
    code, lines = _cli("train", "--mix", mix, "--out", run, "--backbone", "resnet18", "--no-pretrained",
                       "--pose-level", "p3", "--pose-kernels", "3,3,3,3", "--max-steps", 0, "--workers", 0,
                       "--device", "cpu")
    assert code == 0, f"the untrained run failed: {lines[-1:]}"
    video = write_video(work / "clip.mp4", make_clip([("move", 2.0)], fps=10.0, size=(160, 120)))
    infer = lambda out, **kw: _cli("infer", video, "--run", run, "--out", out, "--intrinsics", "100,100,80,60", **kw)
    gt = seq / "groundtruth.txt"
    evaluate = lambda out: _cli("eval", "trajectory", gt, gt, "--out", out, quiet=False)  # it has no bar to silence
    code, lines = infer(work / "clean_infer")
    assert code == 0, f"the clean infer failed: {lines[-1:]}"
    want = _outputs(work / "clean_infer")
    # infer and eval write with OpenCV and matplotlib: a URL is refused as one, whatever its protocol
    one_line("unknown protocol", "infer --out", infer("bogus://b/i"), "infer writes to a local folder")
    one_line("unknown protocol", "eval trajectory --out", evaluate("bogus://b/e"), "eval writes to a local folder")
    # eval's outputs are a few kB: a full disk is not reached, so eval is tried on the read-only one only
    _on_small_disks(work, "infer, eval", "64k", [("infer", lambda disk: infer(disk / "infer"), ("ro", "full")),
                                                  ("eval trajectory", lambda disk: evaluate(disk / "eval"), ("ro",))],
                    rows, one_line)
    for sig, name in ((signal.SIGTERM, "SIGTERM"), (signal.SIGKILL, "SIGKILL")):
        out = work / f"{name}_infer"
        code, lines = infer(out, wait=6.0, sig=sig)
        again, said = infer(out) if code else (0, [])  # a finished OUT: a rerun is refused, by design
        same = again == 0 and out.is_dir() and _outputs(out) == want
        rows.append((name, "infer, 6 s in", _ended(code, lines, again, said, same)))
    return rows


def fault_groups(workdir: Path) -> None:
    from simvodis_data.pipeline.fixtures.tum import write_tum

    work = Path(tempfile.mkdtemp(prefix="faults_", dir=workdir))
    rows: list[tuple[str, str, str]] = []
    size = ("--size", "64x32", "--triplet-dt", "0.1")
    try:
        seq = write_tum(work / "raw", frames=40, freiburg=1, name="gen")
        ingest = lambda out, **kw: _cli("ingest", "tum", seq, "--out", out, *size, **kw)
        clean = work / "clean"
        code, _ = ingest(clean)
        mix = lambda data, out, **kw: _cli("mix", "--variant", "r", "--data", data, "--out", out, "--scheduler",
                                           "threads", **kw)
        code2, _ = mix(clean, work / "clean_mix")
        assert code == code2 == 0, "the clean runs failed"
        want, want_mix = _record(clean / "tum", "ingest.json"), _record(work / "clean_mix", "mix.json")

        def one_line(group: str, what: str, result: tuple[int, list[str]], expect: str) -> None:
            code, lines = result
            ok = code == 2 and len(lines) == 1 and expect in lines[0]
            rows.append((group, what, f"{'clean' if ok else 'NOT CLEAN'}: exit {code}, "
                                      f"{len(lines)} line(s): `{(lines or [''])[0][:90]}`"))

        for what, args in (("ingest --out", ("ingest", "tum", seq, "--out", "bogus://b/d", *size)),
                           ("mix --out", ("mix", "--variant", "r", "--data", clean, "--out", "bogus://b/m")),
                           ("mix --data", ("mix", "--variant", "r", "--data", "bogus://b/d", "--out", work / "m0")),
                           ("verify", ("verify", "bogus://b/d/tum"))):
            one_line("unknown protocol", what, _cli(*args), "unknown storage protocol 'bogus'")
        _on_small_disks(work, "ingest, mix", "256k", [("ingest", lambda disk: ingest(disk / "data"), ("ro", "full")),
                                                       ("mix", lambda disk: mix(clean, disk / "mix"), ("ro", "full"))],
                        rows, one_line)
        for sig, name in ((signal.SIGTERM, "SIGTERM"), (signal.SIGKILL, "SIGKILL")):
            for wait in (1.5, 3.0):
                out = work / f"{name}_{wait}"
                code, lines = ingest(out, wait=wait, sig=sig)
                again, said = ingest(out) if code else (0, [])  # a finished run: a rerun is refused, by design
                same = again == 0 and _record(out / "tum", "ingest.json") == want
                rows.append((name, f"ingest, {wait:g} s in", _ended(code, lines, again, said, same)))
                mix_out = work / f"{name}_{wait}_mix"
                code, lines = mix(clean, mix_out, wait=wait, sig=sig)
                again, said = mix(clean, mix_out) if code else (0, [])
                if again == 2 and said and "already holds a complete mix" in said[0]:  # done before the signal
                    again = 0
                same = again == 0 and _record(mix_out, "mix.json") == want_mix
                rows.append((name, f"mix, {wait:g} s in", _ended(code, lines, again, said, same)))
        code, lines = _cli("verify", clean / "tum")
        rows.append(("verify", "the clean store", f"{'clean' if code == 0 else 'NOT CLEAN'}: exit {code}"))
        rows += infer_and_eval_faults(work, seq, work / "clean_mix", one_line)
        print(f"load average {os.getloadavg()[0]:.1f}\n\n| group | case | how it ended |\n| --- | --- | --- |")
        for row in rows:
            print("| " + " | ".join(row) + " |")
        print(f"\n{sum(r[2].startswith('clean') for r in rows)} of {len(rows)} clean; load average "
              f"{os.getloadavg()[0]:.1f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
