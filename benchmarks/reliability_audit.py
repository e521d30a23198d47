"""The third outside audit's cases (issue 37) rerun through the real CLI, each a fresh process on its own small
generated inputs, with a verdict a case: clean or not, and why not.

Clean is what the issue asks: a refusal is exit 2 and exactly one stderr line, `error: ` and the file or option it
is about, no traceback, and nothing of the refused work left (the old last.pt, store or file as it was, no temp
file); a case where success is right (--on-error skip, infer's size) exits 0 with its check passing. The inputs:
a generated 40-frame TUM sequence ingested at 64x32 and mixed, a resnet18 run of one step (random weights, CPU),
a fake official release at 128x64 (pipeline/fixtures/official.py), a 12-image folder, a 0.8 s clip. The full disk
is a tmpfs (root only; else that case is skipped saying why).

    python benchmarks/reliability.py --audit [--workdir /tmp]
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from simvodis_data.pipeline.fixtures import processes

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = ROOT / "tests" / "data" / "official" / "layouts.json"  # the official files' keys and shapes (facts)
TRAIN = ("--backbone", "resnet18", "--no-pretrained", "--pose-kernels", "3,3,3,3", "--workers", "0",
         "--device", "cpu", "--batch-size", "2", "--quiet")
SIZE = (128, 64)  # the fake release's trained size (W, H): not the infer default 640x192, so the check can fail


@dataclass
class Ran:
    code: int
    lines: list[str]  # stderr, stripped, one per line
    stdout: str
    seconds: float


def cli(*args, cwd: Path | None = None, timeout: float = 600, quiet: bool = False) -> Ran:
    """The real CLI in a fresh interpreter (one thread, its own session)."""
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "simvodis_data.pipeline.cli", *map(str, args),
                           *(["--quiet"] if quiet else [])], capture_output=True, text=True, timeout=timeout,
                          cwd=cwd, env=dict(os.environ, OMP_NUM_THREADS="1"), start_new_session=True)
    return Ran(done.returncode, done.stderr.strip().splitlines(), done.stdout, time.perf_counter() - start)


def refused(ran: Ran, *names: str) -> list[str]:
    """Why `ran` is not one clean refusal naming each of `names` (empty: clean)."""
    why = [] if ran.code == 2 else [f"exit {ran.code}"]
    if any("Traceback" in line for line in ran.lines):
        why.append("a traceback")
    if len(ran.lines) != 1:
        why.append(f"{len(ran.lines)} stderr lines")
    elif not ran.lines[0].startswith("error: "):
        why.append("the line is not `error: ...`")
    why += [f"does not name {n!r}" for n in names if not any(n in line for line in ran.lines[:1])]
    return why


def succeeded(ran: Ran) -> list[str]:
    return [] if ran.code == 0 and not ran.lines else [f"exit {ran.code}, {len(ran.lines)} stderr lines"]


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def tree(folder: Path) -> dict[str, str]:
    """sha256 of every file under `folder` (a store, a run, a release): what "left as it was" compares."""
    return {str(p.relative_to(folder)): sha(p) for p in sorted(folder.rglob("*")) if p.is_file()}


def temps(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*") if p.name.endswith((".tmp", ".partial")) or ".tmp" in p.name)


def steps_logged(run: Path) -> int:
    try:
        return len((run / "metrics.jsonl").read_text().splitlines())
    except OSError:
        return 0


class Inputs:
    """The generated inputs every case starts from, made once (each case copies what it changes)."""

    def __init__(self, work: Path):
        from simvodis_data.pipeline.fixtures.official import fake_release
        from simvodis_data.pipeline.fixtures.tum import write_tum

        self.work = work
        self.seq = write_tum(work / "raw", frames=40, freiburg=1, name="gen")
        self.data, self.mix, self.run = work / "data", work / "mix", work / "run"
        for args in (("ingest", "tum", self.seq, "--out", self.data, "--size", "64x32", "--triplet-dt", "0.1"),
                     ("mix", "--variant", "r", "--data", self.data, "--out", self.mix, "--scheduler", "threads"),
                     ("train", "--mix", self.mix, "--out", self.run, "--max-steps", "1", *TRAIN)):
            ran = cli(*args, quiet=args[0] != "train")
            assert ran.code == 0, f"{args[0]} of the inputs failed: {ran.lines[-3:]}"
        self.layout = json.loads(LAYOUT.read_text())
        self.release = work / "release"
        self.files = fake_release(self.layout, self.release, height=SIZE[1], width=SIZE[0])

    def release_with(self, name: str, **changes: dict) -> Path:
        """A copy of the release whose files `changes` names get those entries; the others are links to the
        release's own (its 170 MB encoder is written once)."""
        import torch

        where = self.work / f"release_{name}"
        where.mkdir()
        for part in ("encoder", "depth", "pose"):
            if part in changes:
                torch.save(dict(self.files[part], **changes[part]), where / f"{part}.pth")
            else:
                (where / f"{part}.pth").symlink_to(self.release / f"{part}.pth")
        return where

    def run_copy(self, name: str) -> Path:
        """The one-step run, its files linked (train writes by temp and rename, so the original stays whole)."""
        where = self.work / f"run_{name}"
        shutil.copytree(self.run, where, copy_function=os.link)
        return where


Case = tuple[str, Callable[[Inputs], list[str]]]  # (what, run it: why it is not clean)


# --- tracebacks instead of one line --------------------------------------------------------------------------

def _train_flag(args: tuple, *names: str) -> Callable[[Inputs], list[str]]:
    def case(inp: Inputs) -> list[str]:
        out = inp.work / f"flag_{abs(hash(args))}"
        why = refused(cli("train", "--mix", inp.mix, "--out", out, *TRAIN, *args), *names)
        return why + (["the run folder was made"] if out.exists() else [])
    return case


def _out_is_a_file(inp: Inputs) -> list[str]:
    target = inp.work / "notes.txt"
    target.write_text("mine")
    why = refused(cli("train", "--mix", inp.mix, "--out", target, *TRAIN), str(target))
    return why + ([] if target.read_text() == "mine" else ["the file was changed"])


def _hostile_resume(field: str, value, *names: str) -> Callable[[Inputs], list[str]]:
    def case(inp: Inputs) -> list[str]:
        run = inp.run_copy(f"hostile_{field}")
        body = json.loads((run / "run.json").read_text())
        (body if field == "workers" else body["config"])[field] = value
        (run / "run.json").unlink()  # a link to the original run's: write a file of its own
        (run / "run.json").write_text(json.dumps(body))
        before = tree(run)
        why = refused(cli("train", "--resume", run, "--quiet"), *names)
        return why + ([] if tree(run) == before else ["the run's files changed"]) + \
            ([f"left {temps(run)}"] if temps(run) else [])
    return case


def _mount(where: Path, options: str) -> str | None:
    """A tmpfs at `where`; the reason it could not be mounted, or None."""
    where.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True, text=True)
    return (done.stderr.strip() or f"mount exit {done.returncode}") if done.returncode else None


def _full_disk_checkpoint(inp: Inputs) -> list[str]:
    """One step's run fills most of an 80 MB disk (last.pt is 57 MB); its resume cannot write a second."""
    disk = inp.work / "full"
    why = _mount(disk, "size=80m")
    if why:
        return [f"skipped: cannot mount a tmpfs ({why})"]
    try:
        run = disk / "run"
        first = cli("train", "--mix", inp.mix, "--out", run, "--max-steps", "1", *TRAIN)
        if first.code:
            return [f"the first step's run failed: {first.lines[-1:]}"]
        before = sha(run / "checkpoints" / "last.pt")
        why = refused(cli("train", "--resume", run, "--max-steps", "2", "--quiet"), str(run), "no space left")
        if sha(run / "checkpoints" / "last.pt") != before:
            why.append("last.pt changed")
        return why + ([f"left {temps(disk)}"] if temps(disk) else [])
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def _train_until(inp: Inputs, run: Path, steps: int, workers: int) -> subprocess.Popen:
    """A long run logging every step, once `steps` are logged (stdout and stderr to files in the work folder)."""
    flags = [a for a in TRAIN if a != "--quiet"]
    flags[flags.index("--workers") + 1] = str(workers)
    log = inp.work / f"{run.name}.stderr"
    proc = subprocess.Popen([sys.executable, "-m", "simvodis_data.pipeline.cli", "train", "--mix", str(inp.mix),
                             "--out", str(run), *flags, "--epochs", "50", "--log-every", "1", "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=log.open("w"), start_new_session=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    deadline = time.monotonic() + 300
    while steps_logged(run) < steps and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    return proc


def _ended(proc: subprocess.Popen, log: Path, timeout: float = 300) -> Ran:
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    return Ran(proc.returncode, log.read_text().strip().splitlines(), "", 0.0)


def _gone(pids: set[int], names: set[str], within: float = 20.0) -> list[str]:
    left, shm = processes.outlived(pids, names, within)
    return ([f"{len(left)} processes alive {within:g} s on"] if left else []) + \
        ([f"{len(names)} /dev/shm entries left"] if shm else [])


def _worker_killed(inp: Inputs) -> list[str]:
    """kill -9 of the one DataLoader worker (the workers' server's child) after step 2."""
    import torch

    run = inp.work / "run_worker"
    proc = _train_until(inp, run, 2, workers=1)
    parents = processes.parents()
    kids = processes.descendants(proc.pid, parents)
    workers = {p for p in kids if parents.get(p) != proc.pid}  # grandchildren: forked by the workers' server
    if proc.poll() is not None or not workers:
        proc.kill()
        return [f"no worker to kill (train exit {proc.poll()}, {len(kids)} children)"]
    for pid in workers:
        os.kill(pid, signal.SIGKILL)
    ran = _ended(proc, inp.work / "run_worker.stderr")
    why = refused(ran, str(run), "checkpointed at step")
    try:
        step = torch.load(run / "checkpoints" / "last.pt", weights_only=True, mmap=True)["step"]
        why += [] if step >= 2 and f"step {step}" in " ".join(ran.lines) else [f"last.pt holds step {step}, "
                                                                                "not the one said"]
    except (OSError, RuntimeError, KeyError) as err:
        why.append(f"no loadable last.pt ({type(err).__name__})")
    return why + _gone(kids, set())


def _import(inp: Inputs, release: Path, out: Path, *names: str) -> list[str]:
    why = refused(cli("import-weights", "simvodis", release, "--out", out), *names)
    return why + (["--out was written"] if out.is_file() else []) + \
        ([f"left {[p.name for p in out.parent.glob(f'.{out.name}*')]}"] if list(out.parent.glob(f".{out.name}*"))
         else [])


def _depth_weight(inp: Inputs) -> str:
    return next(k for k, _ in inp.layout["depth"] if k.endswith("weight"))


def _int64_depth(inp: Inputs) -> list[str]:
    key = _depth_weight(inp)
    where = inp.release_with("int64", depth={key: inp.files["depth"][key].long()})
    return _import(inp, where, inp.work / "int64.pt", "depth.pth", "int64")


def _import_to_folder(inp: Inputs) -> list[str]:
    folder = inp.work / "a_folder"
    folder.mkdir()
    why = refused(cli("import-weights", "simvodis", inp.release, "--out", folder), str(folder), "is a folder")
    return why + ([] if not any(folder.iterdir()) else ["the folder got files"])


def _page(target: str | Callable[[Inputs], Path], *names: str) -> Callable[[Inputs], list[str]]:
    def case(inp: Inputs) -> list[str]:
        page = target(inp) if callable(target) else target
        return refused(cli("inspect", inp.data / "tum", "--html", "--page", page, "--quiet"), *names)
    return case


def _demo_to_a_file(inp: Inputs) -> list[str]:
    target = inp.work / "demo_file"
    target.write_text("mine")
    why = refused(cli("demo", "--out", target), str(target), "not a folder")
    return why + ([] if target.read_text() == "mine" else ["the file was changed"])


def _newline(command: str) -> Callable[[Inputs], list[str]]:
    """An error line about a path holding a newline and an escape sequence: one line, the characters escaped."""
    def case(inp: Inputs) -> list[str]:
        odd = inp.work / "a\nb\x1b[2J"
        args = {"eval trajectory": ("eval", "trajectory", odd / "est.txt", odd / "gt.txt"),
                "inspect": ("inspect", odd),
                "ingest": ("ingest", "tum", odd, "--out", inp.work / "nl_data", "--quiet"),
                "train --mix": ("train", "--mix", odd, "--out", inp.work / "nl_run", *TRAIN),
                "import-weights": ("import-weights", "simvodis", odd, "--out", inp.work / "nl.pt")}[command]
        return refused(cli(*args), "a\\nb\\x1b[2J")
    return case


TRACEBACKS: list[Case] = [
    ("train --device cuda:7 (no CUDA here)", _train_flag(("--device", "cuda:7"), "--device cuda:7", "no CUDA")),
    ("train --device gpu", _train_flag(("--device", "gpu"), "--device", "'gpu'")),
    ("train --backbone evil", _train_flag(("--backbone", "evil"), "--backbone", "'evil'")),
    ("train --out naming a file", _out_is_a_file),
    *[(f"--resume, run.json {field}: {json.dumps(value)}", _hostile_resume(field, value, *names))
      for field, value, names in (("batch_size", "x", ("run.json", "batch_size")), ("lr", "abc", ("run.json", "lr")),
                                  ("epochs", None, ("run.json", "epochs")), ("workers", -5, ("run.json", "workers")),
                                  ("log_every", 0, ("run.json", "log_every")), ("device", "cuda:7", ("cuda:7",)),
                                  ("backbone", "evil", ("run.json", "backbone")))],
    ("full disk during a checkpoint (80 MB tmpfs)", _full_disk_checkpoint),
    ("DataLoader worker killed -9 after step 2", _worker_killed),
    ("import-weights: an int64 tensor in depth.pth", _int64_depth),
    ("import-weights --out a folder", _import_to_folder),
    ("inspect --html --page http://127.0.0.1:9/qa.html (nothing listens)", _page("http://127.0.0.1:9/qa.html",
                                                                                 "127.0.0.1:9")),
    ("inspect --html --page /proc/self/x.html", _page("/proc/self/x.html", "/proc/self/x.html")),
    ("inspect --html --page a folder", _page(lambda inp: inp.work, "is a folder")),
    ("demo --out FILE", _demo_to_a_file),
    ("train --storage-options '{bad'", _train_flag(("--storage-options", "{bad"), "--storage-options", "JSON")),
    *[(f"a path with a newline: {command}", _newline(command))
      for command in ("eval trajectory", "inspect", "ingest", "train --mix", "import-weights")],
]


# --- consistency, and what was left from the last round ------------------------------------------------------

def _unreadable_folder(inp: Inputs) -> Path:
    """12 images, the 6th cut to 40 bytes (its header cannot be read)."""
    import cv2
    import numpy as np

    raw = inp.work / "walk"
    if not raw.is_dir():
        raw.mkdir()
        rng = np.random.default_rng(0)
        for k in range(12):
            cv2.imwrite(str(raw / f"frame_{k:02d}.png"), rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
        bad = raw / "frame_05.png"
        bad.write_bytes(bad.read_bytes()[:40])
    return raw


def _unreadable_tum(inp: Inputs) -> Path:
    """The TUM sequence with its 6th listed colour image cut the same way."""
    seq = inp.work / "tum_cut" / inp.seq.name
    if not seq.is_dir():
        shutil.copytree(inp.seq, seq)
        listed = [line.split()[1] for line in (seq / "rgb.txt").read_text().splitlines() if not line.startswith("#")]
        bad = seq / listed[5]
        bad.write_bytes(bad.read_bytes()[:40])
    return seq


def _ingest_cut(dataset: str, skip: bool) -> Callable[[Inputs], list[str]]:
    def case(inp: Inputs) -> list[str]:
        if dataset == "folder":
            # --intrinsics, not --fov: with --fov ingest warns that K is approximate (a second line, by design)
            raw, name = _unreadable_folder(inp), "frame_05"
            extra = ("--fps", "10", "--intrinsics", "50,50,32,24", "--size", "32x16")
        else:
            raw, extra, name = _unreadable_tum(inp), ("--size", "64x32"), ".png"
        out = inp.work / f"cut_{dataset}_{skip}"
        ran = cli("ingest", dataset, raw, "--out", out, *extra, "--triplet-dt", "0.1", "--scheduler", "threads",
                  *(["--on-error", "skip"] if skip else []), quiet=True)
        if not skip:
            return refused(ran, name) + (["ingest.json written"] if (out / dataset / "ingest.json").exists() else [])
        why = succeeded(ran)
        if not why:
            counts = json.loads((out / dataset / "ingest.json").read_text())["counts"]
            why += [] if counts["skipped_frames"] == 1 else [f"skipped {counts['skipped_frames']} frames, not 1"]
        return why
    return case


def _official_refusal(name: str, part: str, what: str, change) -> Callable[[Inputs], list[str]]:
    def case(inp: Inputs) -> list[str]:
        key, value = change(inp)
        return _import(inp, inp.release_with(name, **{part: {key: value}}), inp.work / f"{name}.pt", f"{part}.pth",
                       what)
    return case


def _infer_takes_the_imported_size(inp: Inputs) -> list[str]:
    """import-weights of the 128x64 release, then infer on a video with no --size: frames at 128x64."""
    from simvodis_data.pipeline.fixtures.video import make_clip, write_video

    imported = inp.work / "simvodis.pt"
    why = succeeded(cli("import-weights", "simvodis", inp.release, "--out", imported))
    if why:
        return ["import: " + w for w in why]
    video = write_video(inp.work / "clip.mp4", make_clip([("move", 0.8)], fps=10.0, size=(160, 120)))
    out = inp.work / "infer"
    why = succeeded(cli("infer", video, "--checkpoint", imported, "--out", out, "--intrinsics", "100,100,80,60",
                        "--triplet-dt", "0.2", "--device", "cpu", "--quiet"))
    if not why:
        images = json.loads((out / "detections.json").read_text())["images"]
        sizes = {(i["width"], i["height"]) for i in images}
        why += [] if sizes == {SIZE} else [f"frames at {sorted(sizes)}, not {SIZE}"]
    return why


def _half(inp: Inputs):
    return "vo_conv2.0.weight", inp.files["pose"]["vo_conv2.0.weight"].half()


def _one_by_one(inp: Inputs):
    return "vo_conv2.0.weight", inp.files["pose"]["vo_conv2.0.weight"][..., :1, :1].contiguous()


def _all_nan(inp: Inputs):
    import torch

    key = _depth_weight(inp)
    return key, torch.full_like(inp.files["depth"][key], math.nan)


CONSISTENCY: list[Case] = [
    ("ingest folder, 1 unreadable image of 12", _ingest_cut("folder", skip=False)),
    ("ingest folder --on-error skip, the same", _ingest_cut("folder", skip=True)),
    ("ingest tum, 1 unreadable colour image", _ingest_cut("tum", skip=False)),
    ("ingest tum --on-error skip, the same", _ingest_cut("tum", skip=True)),
    ("import-weights: 1x1 pose kernels", _official_refusal("one", "pose", "1x1 kernel", _one_by_one)),
    ("import-weights: float16 pose weights", _official_refusal("half", "pose", "float16", _half)),
    ("import-weights: all-NaN depth weights", _official_refusal("nan", "depth", "NaN", _all_nan)),
]
LEFT: list[Case] = [("infer on a video takes --size from an imported release", _infer_takes_the_imported_size)]


# --- data lost, left running, exit 0 with a wrong result, hangs ----------------------------------------------

def _kept(folder: Path, ran_and_names) -> list[str]:
    before = tree(folder)
    why = refused(*ran_and_names())
    return why + ([] if tree(folder) == before else [f"{folder.name}: files changed"])


def _overwrite_from(source: Callable[[Inputs], Path], what: str) -> Callable[[Inputs], list[str]]:
    def case(inp: Inputs) -> list[str]:
        data = inp.work / f"keep_{what}"
        shutil.copytree(inp.data, data)
        raw = source(inp)  # the old store compared (README: the new one is built in DATA/.tum.new, resumable)
        return _kept(data / "tum", lambda: (cli("ingest", "tum", raw, "--out", data, "--size", "64x32", "--triplet-dt", "0.1",
                                        "--overwrite", quiet=True), raw.name if what == "missing" else ".png"))
    return case


def _mix_overwrite(inp: Inputs) -> list[str]:
    mix = inp.work / "keep_mix"
    shutil.copytree(inp.mix, mix)
    return _kept(mix, lambda: (cli("mix", "--variant", "r", "--data", inp.work / "nothing", "--out", mix,
                                   "--overwrite", quiet=True), "nothing"))


def _page_on_ingest_json(inp: Inputs) -> list[str]:
    data = inp.work / "page_data"
    shutil.copytree(inp.data, data)
    page = data / "tum" / "ingest.json"
    return _kept(data, lambda: (cli("inspect", data / "tum", "--html", "--page", page, "--quiet"), "not a QA page"))


def _demo_over_a_home(inp: Inputs) -> list[str]:
    home = inp.work / "simvodis"
    for part in ("data/tum/ingest.json", "mixes/r/mix.json", "runs/demo/run.json"):
        (home / part).parent.mkdir(parents=True)
        (home / part).write_text("{}")
    return _kept(home, lambda: (cli("demo", "--out", home), "did not write"))


def _import_over_its_source(inp: Inputs) -> list[str]:
    target = inp.release / "encoder.pth"
    return _kept(inp.release, lambda: (cli("import-weights", "simvodis", inp.release, "--out", target),
                                       "a file this import reads"))


def _train_into_a_foreign_folder(inp: Inputs) -> list[str]:
    folder = inp.work / "foreign"
    folder.mkdir()
    for name in ("x.pt.tmp", "val.jsonl", "metrics.jsonl"):
        (folder / name).write_text(f"the user's {name}\n")
    return _kept(folder, lambda: (cli("train", "--mix", inp.mix, "--out", folder, *TRAIN), str(folder)))


def _killed_parent(inp: Inputs) -> list[str]:
    """kill -9 of `train --workers 2` after step 2: its workers' server, workers and tracker end with it."""
    run = inp.work / "run_killed"
    proc = _train_until(inp, run, 2, workers=2)
    kids = processes.descendants(proc.pid)
    names = processes.shared_memory(kids | {proc.pid})
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    if len(kids) < 3:
        return [f"only {len(kids)} children before the kill (the server, 2 workers and the tracker expected)"]
    return _gone(kids, names)


def _second_writer(inp: Inputs) -> list[str]:
    run = inp.work / "run_twice"
    first = _train_until(inp, run, 2, workers=0)
    try:
        if first.poll() is not None:
            return [f"the first train ended early (exit {first.returncode})"]
        lines = (run / "metrics.jsonl").read_text()
        why = refused(cli("train", "--mix", inp.mix, "--out", run, *TRAIN, "--seed", "5"), str(run))
        steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
        return why + ([] if steps == sorted(set(steps)) and (run / "metrics.jsonl").read_text().startswith(lines)
                      else [f"metrics.jsonl steps {steps}"])
    finally:
        os.killpg(first.pid, signal.SIGKILL)
        first.wait()


def _resume_elsewhere(inp: Inputs) -> list[str]:
    """A run started with a relative --mix, resumed from another folder: the same mix, by its absolute path."""
    run = inp.work / "run_relative"
    ran = cli("train", "--mix", inp.mix.name, "--out", run.name, "--max-steps", "1", *TRAIN, cwd=inp.work)
    if ran.code:
        return [f"the first train: exit {ran.code}"]
    why = [] if json.loads((run / "run.json").read_text())["mix"] == str(inp.mix) else ["run.json's mix not absolute"]
    ran = cli("train", "--resume", run, "--max-steps", "2", "--quiet", cwd="/")
    return why + succeeded(ran)


def _refused_keeps_run_json(inp: Inputs) -> list[str]:
    recipe = inp.work / "ten.toml"
    recipe.write_text('name = "ten"\n[[source]]\ndataset = "tum"\nchoose = 10\n')
    other = inp.work / "mix_ten"
    ran = cli("mix", "--recipe", recipe, "--data", inp.data, "--out", other, "--scheduler", "threads", quiet=True)
    if ran.code:
        return [f"the 10-triplet mix: exit {ran.code} {ran.lines[-1:]}"]
    run = inp.run_copy("other_mix")
    return _kept(run, lambda: (cli("train", "--mix", other, "--out", run, *TRAIN), str(run)))


def _epochs_zero(inp: Inputs) -> list[str]:
    run = inp.work / "run_zero"
    ran = cli("train", "--mix", inp.mix, "--out", run, "--epochs", "0", *[a for a in TRAIN if a != "--quiet"])
    said = [w.rstrip(".") for w in ran.stdout.split() if w.endswith((".pt", ".pt."))]
    return succeeded(ran) + ([] if said and all(Path(p).is_file() for p in said) else [f"checkpoint said {said}"])


def _scaled_estimate(inp: Inputs) -> list[str]:
    gt = inp.seq / "groundtruth.txt"
    est = inp.work / "est_1e160.txt"
    rows = [line.split() for line in gt.read_text().splitlines() if line.strip() and not line.startswith("#")]
    est.write_text("".join(" ".join([r[0], *(repr(float(v) * 1e160) for v in r[1:4]), *r[4:]]) + "\n" for r in rows))
    ran = cli("eval", "trajectory", est, gt, "--align", "sim3", "--out", inp.work / "eval_1e160")
    if ran.code == 2:
        return refused(ran, "est_1e160.txt")
    rmse = json.loads((inp.work / "eval_1e160" / "metrics.json").read_text())["ape"]["rmse"] if ran.code == 0 else None
    return succeeded(ran) + ([] if rmse is not None and rmse < 1e-6 else [f"APE rmse {rmse}"])


def _huge_trained_size(inp: Inputs) -> list[str]:
    where = inp.release_with("huge", encoder={"height": 32000000, "width": 32000000})
    return _import(inp, where, inp.work / "huge.pt", "encoder.pth", "8192")


def _not_regular(make: Callable[[Inputs], Path], *names: str) -> Callable[[Inputs], list[str]]:
    def case(inp: Inputs) -> list[str]:
        return refused(cli("eval", "trajectory", make(inp), inp.seq / "groundtruth.txt", timeout=60), *names)
    return case


def _fifo(inp: Inputs) -> Path:
    fifo = inp.work / "fifo"
    os.mkfifo(fifo)
    return fifo


DATA_LOST: list[Case] = [
    ("ingest --overwrite from a folder that does not exist", _overwrite_from(lambda i: i.work / "nothing", "missing")),
    ("ingest --overwrite from a sequence with one cut PNG", _overwrite_from(_unreadable_tum, "cut")),
    ("mix --overwrite from data that does not exist", _mix_overwrite),
    ("inspect --html --page DATA/tum/ingest.json", _page_on_ingest_json),
    ("demo --out a folder holding data/, mixes/, runs/", _demo_over_a_home),
    ("import-weights --out REL/encoder.pth", _import_over_its_source),
    ("train --out a folder with the user's .pt.tmp, val.jsonl, metrics.jsonl", _train_into_a_foreign_folder),
]
LEFT_RUNNING: list[Case] = [("kill -9 of train --workers 2 after step 2", _killed_parent)]
WRONG_RESULT: list[Case] = [
    ("a second train into a running one's --out", _second_writer),
    ("--resume from another folder (a relative --mix)", _resume_elsewhere),
    ("a refused train (another mix) keeps run.json", _refused_keeps_run_json),
    ("train --epochs 0: the checkpoint it names", _epochs_zero),
    ("eval trajectory, estimate = ground truth x 1e160, sim3", _scaled_estimate),
    ("import-weights, height = width = 32000000", _huge_trained_size),
]
HANGS: list[Case] = [
    ("eval trajectory /dev/zero", _not_regular(lambda i: Path("/dev/zero"), "/dev/zero", "not a regular file")),
    ("eval trajectory FIFO", _not_regular(_fifo, "fifo", "not a regular file")),
]
GROUPS: list[tuple[str, list[Case]]] = [
    ("Data lost", DATA_LOST), ("Left running", LEFT_RUNNING), ("Exit 0, wrong result", WRONG_RESULT),
    ("Hangs and unbounded reads", HANGS), ("Tracebacks instead of one line", TRACEBACKS),
    ("Consistency", CONSISTENCY), ("Also left from the last round", LEFT)]


def run_audit(workdir: Path, only: str | None = None) -> None:
    """Every case, a table a group and the summary; `only` (TEXT,TEXT,...) picks the groups or cases whose name
    holds one of them."""
    import tempfile

    work = Path(tempfile.mkdtemp(prefix="audit_", dir=workdir))
    start, load = time.perf_counter(), os.getloadavg()[0]
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load average {load:.1f} at the start")
    try:
        inp = Inputs(work)
        print(f"inputs made in {time.perf_counter() - start:.0f} s\n")
        summary = []
        for group, cases in GROUPS:
            picks = None if only is None else only.split(",")
            cases = [c for c in cases if picks is None or any(p in group or p in c[0] for p in picks)]
            if not cases:
                continue
            print(f"#### {group}\n\n| case | verdict | s |\n| --- | --- | ---: |")
            clean = skipped = 0
            for what, case in cases:
                t = time.perf_counter()
                try:
                    why = case(inp)
                except Exception as err:  # the harness's own failure is a verdict too, not the end of the audit
                    why = [f"the harness: {type(err).__name__}: {str(err)[:150]}"]
                clean += not why
                skipped += bool(why) and why[0].startswith("skipped")
                verdict = "clean" if not why else "" if why[0].startswith("skipped") else "NOT CLEAN: "
                said = "; ".join(why).replace("|", "/").replace("\n", "\\n")
                print(f"| {what} | {verdict}{said} | {time.perf_counter() - t:.1f} |", flush=True)
            summary.append((group, len(cases) - skipped, clean))
            print()
        print("#### Summary\n\n| group | tried | clean | not clean |\n| --- | ---: | ---: | ---: |")
        for group, tried, clean in summary:
            print(f"| {group} | {tried} | {clean} | {tried - clean} |")
        tried, clean = sum(s[1] for s in summary), sum(s[2] for s in summary)
        print(f"| **all** | **{tried}** | **{clean}** | **{tried - clean}** |")
        print(f"\n{time.perf_counter() - start:.0f} s wall, load average {os.getloadavg()[0]:.1f} at the end")
    finally:
        shutil.rmtree(work, ignore_errors=True)
