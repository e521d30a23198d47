"""The same recipe on the same frames, trained by the code of several commits: which change stopped the learning.

    python benchmarks/learning_bisect.py --out /tmp/bisect a480f4c 4f60f9b HEAD

Renders generated corridors (`corridor_scene`, TUM RGB-D's layout) once with this checkout's fixtures, then for
every commit unpacks that commit's tree (`git archive`, no checkout) as the package `simvodis_data` and runs its
own `ingest tum --size 128x40`, `mix --variant r`, `train` (issue 33's recipe) and `eval depth --split tum` on
them. The best constant depth after median scaling is scored once, by this checkout. Prints one row a commit
and writes bisect.json. `--train-args` adds options to every commit's train (one that lacks an option fails).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

REPO = Path(__file__).resolve().parent.parent
RECIPE = ["--backbone", "resnet18", "--no-pretrained", "--finetune-encoder", "--pose-level", "p3",
          "--pose-kernels", "3,3,3,3", "--batch-size", "4", "--lr", "1e-4", "--workers", "1", "--device", "cpu"]


def _walk(root: str, seed: int, name: str, frames: int) -> str:
    from simvodis_data.pipeline.fixtures.tum import write_tum

    return str(write_tum(root, frames=frames, freiburg=1 + seed % 3, name=name, seed=seed, layout="corridor"))


def render(raw: Path, frames: int) -> tuple[list[str], str]:
    if (raw / "done").exists():
        return sorted(str(p) for p in (raw / "train").iterdir()), str(next((raw / "test").iterdir()))
    with ProcessPoolExecutor(2) as pool:
        train = [pool.submit(_walk, str(raw / "train"), s, f"walk{s}", frames) for s in (1, 2)]
        held = pool.submit(_walk, str(raw / "test"), 503, "heldout", frames)
        out = [t.result() for t in train], held.result()
    (raw / "done").write_text("")
    return out


def unpack(commit: str, where: Path) -> Path:
    """The commit's tree as the package simvodis_data under where/ (the repository's root is the package)."""
    package = where / "simvodis_data"
    if not package.exists():
        package.mkdir(parents=True)
        archive = subprocess.run(["git", "-C", str(REPO), "archive", commit], check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(package)], input=archive, check=True)
    return where


def run(env: dict, log: Path, *argv) -> None:
    argv = [str(a) for a in argv]
    with open(log, "a") as out:
        out.write("$ simvodis-data " + " ".join(argv) + "\n")
        out.flush()
        done = subprocess.run([sys.executable, "-m", "simvodis_data.pipeline.cli", *argv], env=env, stdout=out,
                              stderr=subprocess.STDOUT, cwd=log.parent)
    if done.returncode:
        raise RuntimeError(f"simvodis-data {' '.join(argv[:2])} failed (exit {done.returncode}); see {log}")


def figures(folder: Path) -> dict:
    m = json.loads((folder / "metrics.json").read_text())["metrics"]
    return {"abs_rel": m["abs_rel"], "a1": m["a1"]}


def photometric(run_dir: Path) -> list[float]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return [round(r["photometric"], 4) for r in rows]


def one_commit(commit: str, out: Path, train: list[str], held: str, args) -> dict:
    if commit == ".":  # this checkout as it stands, uncommitted changes included
        label, env = args.label or "checkout", dict(os.environ)
    else:
        label = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", commit], check=True,
                               capture_output=True, text=True).stdout.strip()
    where = out / (args.label or label)
    where.mkdir(parents=True, exist_ok=True)
    if commit != ".":
        env = {**os.environ, "PYTHONPATH": str(unpack(commit, where / "tree"))}
    log = where / "log.txt"
    started = time.perf_counter()
    if not (where / "mix").exists():
        run(env, log, "ingest", "tum", *train, "--out", where / "data", "--size", args.size, "--split", "train",
            "--quiet")
        run(env, log, "ingest", "tum", held, "--out", where / "test", "--size", args.size, "--split", "test",
            "--quiet")
        run(env, log, "mix", "--variant", "r", "--data", where / "data", "--out", where / "mix", "--quiet")
    run(env, log, "train", "--mix", where / "mix", "--out", where / "run", *RECIPE, "--max-steps", args.steps,
        "--seed", args.seed, *args.train_args.split(), "--quiet")
    run(env, log, "eval", "depth", "--run", where / "run", "--data", where / "test", "--split", "tum", "--out",
        where / "eval", "--quiet")
    return {"commit": args.label or label, **figures(where / "eval"), "photometric": photometric(where / "run"),
            "seconds": round(time.perf_counter() - started)}


def precise_bn(where: Path, batches: int) -> dict:
    """The alternative to a faster momentum: the run's last checkpoint with every trainable BatchNorm's running
    statistics recomputed over `batches` training batches at its final weights (train mode, no gradient, a plain
    average), saved beside it and scored the same way. Run by this checkout's code (checkpoints of 4f60f9b on)."""
    import torch

    from simvodis_data.core.run_folder import last_checkpoint
    from simvodis_data.model.checkpoint import load_trained
    from simvodis_data.pipeline.stream.loader import TripletStream

    path = last_checkpoint(where / "run")
    trained = load_trained(path)
    model = trained.model.train()
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # a cumulative average: every batch weighs the same
    stream = TripletStream(where / "mix", shuffle=True, seed=1, augment=True, batch_size=trained.config.batch_size)
    with torch.no_grad():
        for i, batch in enumerate(stream.loader(num_workers=0)):
            if i == batches:
                break
            model(batch["frames"].contiguous(), detect=False)
    state = torch.load(path, map_location="cpu", weights_only=True)
    buffers = {k: v for k, v in model.state_dict().items() if k in state["model"]}
    state["model"].update(buffers)
    out = path.with_name(f"precise_bn_{batches}.pt")
    torch.save(state, out)
    env = dict(os.environ)
    run(env, where / "log.txt", "eval", "depth", "--checkpoint", out, "--data", where / "test", "--split", "tum",
        "--out", where / f"eval_precise_{batches}", "--quiet")
    return figures(where / f"eval_precise_{batches}")


def constant(out: Path, held: str, args) -> dict:
    import pyarrow.parquet as pq

    data = out / "constant-data"
    if not data.exists():
        cli_args = ["ingest", "tum", held, "--out", str(data), "--size", args.size, "--split", "test", "--quiet"]
        subprocess.run([sys.executable, "-m", "simvodis_data.pipeline.cli", *cli_args], check=True)
    n = pq.read_table(data / "tum" / "frames.parquet", columns=["sequence"]).num_rows
    w, h = (int(v) for v in args.size.split("x"))
    np.save(out / "constant.npy", np.ones((n, h, w), np.float32))
    subprocess.run([sys.executable, "-m", "simvodis_data.pipeline.cli", "eval", "depth", "--split", "tum", "--data",
                    str(data), "--predictions", str(out / "constant.npy"), "--out", str(out / "constant"), "--quiet"],
                   check=True)
    return figures(out / "constant")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("commits", nargs="+", help="commits to train with (anything git rev-parse takes; '.': this "
                                              "checkout with its uncommitted changes)")
    p.add_argument("--label", default=None, help="name of the (single) row and its folder, for reruns of '.'")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--size", default="128x40")
    p.add_argument("--frames", type=int, default=90, help="frames of each of the three walks (30 Hz)")
    p.add_argument("--steps", type=int, default=304)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--train-args", default="", help="extra train options for every commit, one string")
    p.add_argument("--precise-bn", type=int, default=0,
                   help="also score each run's last checkpoint with its BatchNorm statistics recomputed over this "
                        "many training batches (`precise_bn`); --score-only: only that, on runs already trained")
    p.add_argument("--score-only", action="store_true", help="train nothing: --precise-bn on the runs in --out")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    train, held = render(args.out / "raw", args.frames)
    rows = [{"commit": "constant", **constant(args.out, held, args)}]
    print(f"{'constant':>10}  abs_rel {rows[0]['abs_rel']:.3f}  a1 {rows[0]['a1']:.3f}", flush=True)
    for commit in args.commits:
        if args.score_only:
            where = args.out / (args.label or commit)
            print(f"{where.name:>10}  precise BN over {args.precise_bn} batches: {precise_bn(where, args.precise_bn)}")
            continue
        row = one_commit(commit, args.out, train, held, args)
        if args.precise_bn:
            row["precise_bn"] = precise_bn(args.out / row["commit"], args.precise_bn)
        rows.append(row)
        print(f"{row['commit']:>10}  abs_rel {row['abs_rel']:.3f}  a1 {row['a1']:.3f}  "
              f"({row['abs_rel'] / rows[0]['abs_rel']:.2f} x constant)  photometric {row['photometric'][0]} -> "
              f"{row['photometric'][-1]}  {row['seconds']} s", flush=True)
        (args.out / "bisect.json").write_text(json.dumps({"recipe": RECIPE, "args": vars(args) | {
            "out": str(args.out)}, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
