"""What a network trained from our shards learns, on a generated room it never saw, through the user's commands.

    python benchmarks/learn.py --out /tmp/learn                      # CPU: resnet18, 128x40, seed 0
    python benchmarks/learn.py --out /tmp/learn-s1 --seed 1          # the second seed
    python benchmarks/learn.py --out /tmp/learn-256 --size 256x80
    python benchmarks/learn.py --out /tmp/learn-gpu --device cuda    # the paper's R50 network at 640x192

One process tree: render cluttered rooms (TUM RGB-D's layout) and a street (KITTI odometry's layout) with
pipeline/fixtures, ingest them with `simvodis-data ingest`, mix them with `simvodis-data mix --recipe`, train with
`simvodis-data train` (started with --max-steps 0, which saves the initialised network, then resumed segment by
segment with --resume --max-steps N, so every checkpoint of the learning curve is kept), and score every checkpoint
on the held-out room with `simvodis-data eval depth --split tum` and `eval pose --split tum`. Baselines, in the same
run on the same frames: (a) the untrained network (the step-0 checkpoint: the run's own seed and initialisation), (b)
the best constant depth after median scaling (`eval depth --predictions` of ones: median scaling makes every constant
the best one), (c) zero motion (`eval pose --predictions` of identity steps: the same snippet ATE and scale fit).

`--out DIR` keeps everything (raw/, data/, test_data/, mix/, run/, eval/); DIR/learn.json is written last.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

HELD_OUT = "rgbd_dataset_freiburg3_heldout"
RECIPE = """# learn.py: the generated rooms and street, every training triplet once
name = "learn"
description = "generated cluttered rooms (TUM RGB-D layout) and a street (KITTI odometry layout)"
drop_test_scenes = true

[[source]]
dataset = "tum"

[[source]]
dataset = "kitti-odometry"
"""
GOALS = {"abs_rel_vs_constant": 0.4, "abs_rel_vs_untrained": 0.5, "a1_above_constant": 0.3, "ate_vs_zero_motion": 0.5}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, help="folder that keeps everything; learn.json is written last")
    p.add_argument("--device", default="cpu", help="cpu (resnet18) or cuda (the paper's R50 at 640x192)")
    p.add_argument("--size", default=None, help="WIDTHxHEIGHT the stores are ingested at (cpu 128x40, cuda 640x192)")
    p.add_argument("--seed", type=int, default=0, help="training seed: initialisation, stream order, augmentation")
    p.add_argument("--scene-seed", type=int, default=0, help="seed of the rendered scenes (the same for every --seed)")
    p.add_argument("--scenes", choices=("painted", "waves", "corridors"), default="painted",
                   help="painted: lit surfaces in their own colours, the waves modulating them (the default); waves: "
                        "the waves about grey alone on every surface (rounds 1-2); corridors: checkered corridors "
                        "(`corridor_scene`, one per --rooms) and painted streets, held out a corridor of a new seed")
    p.add_argument("--recipe", action="store_true",
                   help="print the training recipe as one line of `simvodis-data train` options (no --mix, --out) and exit")
    p.add_argument("--rooms", type=int, default=3, help="training rooms (TUM layout, 10 Hz)")
    p.add_argument("--streets", type=int, default=1, help="training streets (KITTI odometry layout, 10 Hz)")
    p.add_argument("--frames", type=int, default=120, help="frames of each training scene")
    p.add_argument("--held-out-frames", type=int, default=60, help="frames of the held-out room")
    p.add_argument("--steps", type=int, default=900, help="training steps")
    p.add_argument("--curve", type=int, default=6, help="checkpoints scored along the way (besides step 0)")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--lr", type=float, default=3e-4, help="Adam's rate until the first --lr-step")
    p.add_argument("--lr-step", type=int, default=3,
                   help="epochs at each rate (3 epochs of the default mix: ~350 steps, where the pose has been found)")
    p.add_argument("--lr-gamma", type=float, default=0.1, help="rate factor at each --lr-step")
    p.add_argument("--max-depth", type=float, default=10.0, help="the network's farthest depth, up to scale (100:1 over --min-depth 0.1, "
                                                                     "the rooms' 1-14 m fit it; 100 let far regions run away)")
    p.add_argument("--encoder-norm", choices=("batch", "frozen"), default="batch",
                   help="the random resnet18's normalisation: batch (trainable BatchNorm, the default) or frozen (the "
                        "identity FrozenBatchNorm of random weights: issue 33's and tests/test_learning.py's recipe)")
    p.add_argument("--workers", type=int, default=1, help="DataLoader workers of the training")
    p.add_argument("--train-args", default="", help="extra `simvodis-data train` options, one string")
    p.add_argument("--data-from", type=Path, default=None,
                   help="reuse the rendered, ingested and mixed data of an earlier --out (recipe search); its commands "
                        "are not rerun, and learn.json says so")
    p.add_argument("--pose-frames-step", type=int, default=3,
                   help="eval pose on every Nth held-out frame (3 at 10 Hz: the 1/3 s triplet step it trained on)")
    return p.parse_args(argv)


def network_args(args: argparse.Namespace) -> list[str]:
    if args.device.startswith("cuda"):
        from simvodis_data.model.network import coco_weights_path

        weights = [] if os.path.isfile(coco_weights_path()) else ["--no-pretrained"]
        return ["--backbone", "resnet50", *weights, "--device", args.device]
    # resnet18 has no COCO weights: fine-tuning its random encoder is what learns (a frozen random one cannot)
    # trainable BatchNorm: without it the random encoder's pose stays near zero motion for hundreds of steps
    return ["--backbone", "resnet18", "--no-pretrained", "--finetune-encoder", "--encoder-norm", args.encoder_norm,
            "--pose-level", "p3", "--pose-kernels", "3,3,3,3", "--device", args.device]


class Commands:
    """Runs `simvodis-data` subcommands as child processes and keeps their argument lists for learn.json."""

    def __init__(self, log: Path):
        self.ran: list[list[str]] = []
        self.log = log

    def __call__(self, *argv: str) -> None:
        argv = [str(a) for a in argv]
        self.ran.append(["simvodis-data", *argv])
        started = time.perf_counter()
        with open(self.log, "a") as log:
            log.write("$ simvodis-data " + " ".join(argv) + "\n")
            log.flush()
            done = subprocess.run([sys.executable, "-m", "simvodis_data.pipeline.cli", *argv], stdout=log,
                                  stderr=subprocess.STDOUT)
        if done.returncode:
            sys.exit(f"simvodis-data {' '.join(argv)} failed (exit {done.returncode}); see {self.log}")
        print(f"  {time.perf_counter() - started:6.1f} s  simvodis-data {' '.join(argv[:2])} ...", flush=True)


def _render_room(root: str, frames: int, seed: int, freiburg: int, name: str, layout: str) -> str:
    from simvodis_data.pipeline.fixtures.tum import write_tum

    return str(write_tum(root, frames=frames, freiburg=freiburg, name=name, seed=seed, layout=layout, fps=10.0))


def _render_street(root: str, sequence: str, frames: int, seed: int, painted: bool) -> str:
    from simvodis_data.pipeline.fixtures.kitti import write_kitti_odometry

    # half KITTI's resolution: the rig (K, baselines) is scaled exactly, and rendering costs a quarter
    return str(write_kitti_odometry(root, sequences=(sequence,), frames=frames, size=(620, 188), seed=seed,
                                    painted=painted))


def render(args: argparse.Namespace, raw: Path) -> tuple[list[str], str, str | None]:
    """Training rooms, the held-out room and the street, rendered in two processes."""
    s, painted = args.scene_seed * 1000, args.scenes != "waves"
    layout = {"painted": "painted", "waves": "cluttered", "corridors": "corridor"}[args.scenes]
    with ProcessPoolExecutor(2) as pool:
        rooms = [pool.submit(_render_room, str(raw / "train"), args.frames, s + i + 1, 1 + i % 3, f"room{i}", layout)
                 for i in range(args.rooms)]
        held = pool.submit(_render_room, str(raw / "test"), args.held_out_frames, s + 500, 3, "heldout", layout)
        # KITTI odometry sequences 01, 02, 03, 06, 08 are no test scene (00, 04, 05, 07 are Eigen test drives)
        streets = [pool.submit(_render_street, str(raw / f"street{j}"), ("01", "02", "03", "06", "08")[j],
                               args.frames, s + 700 + j, painted) for j in range(args.streets)]
        return [r.result() for r in rooms], held.result(), [st.result() for st in streets]


def prepare_data(args, run: Commands, out: Path, size: str) -> None:
    raw = out / "raw"
    started = time.perf_counter()
    rooms, held, streets = render(args, raw)
    print(f"rendered {args.rooms} rooms, {args.streets} street(s) and the held-out room in "
          f"{time.perf_counter() - started:.0f} s", flush=True)
    run("ingest", "tum", *rooms, "--out", out / "data", "--size", size, "--split", "train", "--quiet")
    for street in streets:
        run("ingest", "kitti-odometry", street, "--out", out / "data", "--size", size, "--split", "train", "--quiet")
    run("ingest", "tum", held, "--out", out / "test_data", "--size", size, "--split", "test", "--quiet")
    (out / "recipe.toml").write_text(RECIPE if args.streets else RECIPE.split("[[source]]\ndataset = \"kitti")[0])
    run("mix", "--recipe", out / "recipe.toml", "--data", out / "data", "--out", out / "mix", "--seed", args.seed,
        "--scheduler", "threads", "--quiet")


def score(run: Commands, out: Path, checkpoint: Path, name: str, args) -> dict:
    """Held-out depth and pose of one checkpoint, through `eval depth` and `eval pose`."""
    where = out / "eval" / name
    run("eval", "depth", "--split", "tum", "--data", out / "test_data", "--checkpoint", checkpoint, "--out",
        where / "depth", "--device", args.device, "--quiet")
    run("eval", "pose", "--split", "tum", "--data", out / "test_data", "--checkpoint", checkpoint, "--out",
        where / "pose", "--frames-step", args.pose_frames_step, "--device", args.device, "--quiet")
    return {**depth_figures(where / "depth"), **pose_figures(where / "pose")}


def depth_figures(folder: Path) -> dict:
    body = json.loads((folder / "metrics.json").read_text())
    m = body["metrics"]
    return {"abs_rel": m["abs_rel"], "a1": m["a1"], "rmse": m["rmse"], "depth_frames": body["counts"]["evaluated"]}


def pose_figures(folder: Path) -> dict:
    (seq,) = json.loads((folder / "metrics.json").read_text())["sequences"].values()
    return {"ate5": seq["snippet_ate"]["mean"], "ate5_std": seq["snippet_ate"]["std"],
            "ape": seq.get("trajectory", {}).get("ape")}


def baselines(run: Commands, out: Path, args) -> dict:
    """(b) a constant disparity and (c) identity steps for every held-out frame, scored like a network."""
    held = out / "test_data" / "tum"
    import pyarrow.parquet as pq

    frames = pq.read_table(held / "frames.parquet", columns=["sequence"]).num_rows
    w, h = (int(v) for v in args.size.split("x"))
    np.save(out / "eval" / "constant.npy", np.ones((frames, h, w), np.float32))
    run("eval", "depth", "--split", "tum", "--data", out / "test_data", "--predictions", out / "eval" / "constant.npy",
        "--out", out / "eval" / "constant", "--quiet")
    posed = len(range(0, frames, args.pose_frames_step))
    np.save(out / "eval" / "zero_motion.npy", np.broadcast_to(np.eye(4), (posed - 1, 4, 4)).astype(np.float64))
    run("eval", "pose", "--split", "tum", "--data", out / "test_data", "--predictions", out / "eval" / "zero_motion.npy",
        "--out", out / "eval" / "zero_motion", "--frames-step", args.pose_frames_step, "--quiet")
    return {"constant": depth_figures(out / "eval" / "constant"), "zero_motion": pose_figures(out / "eval" / "zero_motion")}


def schedule(steps: int, points: int) -> list[int]:
    return sorted({max(1, round(steps * (i + 1) / points)) for i in range(points)})


def recipe(args: argparse.Namespace) -> list[str]:
    """The training recipe as `simvodis-data train` options, without --mix, --out and the run's length."""
    return [str(a) for a in (*network_args(args), "--batch-size", args.batch_size, "--lr", args.lr, "--lr-step",
                             args.lr_step, "--lr-gamma", args.lr_gamma, "--max-depth", args.max_depth, "--seed",
                             args.seed, "--workers", args.workers, *args.train_args.split())]


def train_and_score(args, run: Commands, out: Path) -> tuple[list[dict], Path]:
    from simvodis_data.core.run_folder import last_checkpoint

    run_dir, kept = out / "run", out / "run" / "curve"
    run("train", "--mix", out / "mix", "--out", run_dir, *recipe(args), "--epochs", 100000, "--max-steps", 0,
        "--log-every", 10, "--quiet")
    kept.mkdir(parents=True, exist_ok=True)
    curve = []
    for step in [0, *schedule(args.steps, args.curve)]:
        if step:
            run("train", "--resume", run_dir, "--max-steps", step, "--quiet")
        checkpoint = kept / f"step_{step:05d}.pt"
        shutil.copyfile(last_checkpoint(run_dir), checkpoint)
        figures = score(run, out, checkpoint, f"step_{step:05d}", args)
        curve.append({"step": step, "checkpoint": str(checkpoint), **figures})
        print(f"step {step:5d}: abs_rel {figures['abs_rel']:.3f}  a1 {figures['a1']:.3f}  ate5 {figures['ate5']:.4f}",
              flush=True)
    return curve, kept / f"step_{args.steps:05d}.pt"


def goals(trained: dict, untrained: dict, base: dict) -> dict:
    const, zero = base["constant"], base["zero_motion"]
    return {
        "abs_rel_vs_constant": {"ratio": trained["abs_rel"] / const["abs_rel"], "goal": GOALS["abs_rel_vs_constant"]},
        "abs_rel_vs_untrained": {"ratio": trained["abs_rel"] / untrained["abs_rel"], "goal": GOALS["abs_rel_vs_untrained"]},
        "a1_above_constant": {"difference": trained["a1"] - const["a1"], "goal": GOALS["a1_above_constant"]},
        "ate_vs_zero_motion": {"ratio": trained["ate5"] / zero["ate5"], "goal": GOALS["ate_vs_zero_motion"]},
    }


def met(g: dict) -> dict[str, bool]:
    return {k: (v["difference"] >= v["goal"]) if "difference" in v else (v["ratio"] <= v["goal"]) for k, v in g.items()}


def losses(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    lines = path.read_text().splitlines() if path.exists() else []  # none for --steps 0
    return [{"step": r["step"], "loss": r["loss"]} for r in map(json.loads, lines) if r.get("step")]


def plot_curve(path: Path, curve: list[dict], loss: list[dict], base: dict, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    axes[0].plot([r["step"] for r in loss], [r["loss"] for r in loss], color="0.3")
    axes[0].set(title="training loss (photometric + smoothness)", xlabel="step")
    steps = [c["step"] for c in curve]
    for ax, key, ref, label in ((axes[1], "abs_rel", base["constant"]["abs_rel"], "best constant (b)"),
                                (axes[2], "ate5", base["zero_motion"]["ate5"], "zero motion (c)")):
        ax.plot(steps, [c[key] for c in curve], "o-", label="trained network")
        ax.axhline(ref, color="tab:red", ls="--", label=label)
        ax.axhline(curve[0][key], color="0.5", ls=":", label="untrained (a)")
        ax.set(title=f"held-out {'abs_rel' if key == 'abs_rel' else '5-frame snippet ATE (m)'}", xlabel="step")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def depth_panel(path: Path, out: Path, checkpoint: Path, device: str, rows: int = 4) -> None:
    """Held-out frames: image, ground truth and prediction (median-scaled), depth on one colour scale per row."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from simvodis_data.pipeline.storage import checked
    from simvodis_data.pipeline.evaluate.predict import Predictor
    from simvodis_data.pipeline.storage.store import open_store, read_depth

    group = open_store(out / "test_data" / "tum")[HELD_OUT]
    n = group["rgb"].shape[0]
    picks = np.linspace(0, n - 1, rows).round().astype(int)
    rgb = [np.asarray(checked.read(group, "rgb", int(i))) for i in picks]
    truth = [read_depth(group, int(i)) for i in picks]
    disp = Predictor.load(checkpoint=checkpoint, device=device).disparities(rgb)
    fig, axes = plt.subplots(rows, 3, figsize=(12, 1.3 * rows + 0.6), squeeze=False)
    for r, (image, gt, d) in enumerate(zip(rgb, truth, disp)):
        pred = 1.0 / np.maximum(cv2.resize(np.asarray(d, np.float32), gt.shape[::-1]), 1e-6)
        valid = gt > 0
        pred *= np.median(gt[valid]) / np.median(pred[valid])
        hi = float(np.percentile(gt[valid], 99))
        axes[r, 0].imshow(image)
        axes[r, 1].imshow(np.where(valid, gt, np.nan), cmap="magma_r", vmin=0, vmax=hi)
        im = axes[r, 2].imshow(pred, cmap="magma_r", vmin=0, vmax=hi)
        fig.colorbar(im, ax=axes[r, 2], fraction=0.03, label="m")
        axes[r, 0].set_ylabel(f"frame {picks[r]}", fontsize=8)
    for c, name in enumerate(("held-out image", "ground truth depth", "prediction (median-scaled)")):
        axes[0, c].set_title(name, fontsize=9)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None) -> int:
    args = parse_args(argv)
    gpu = args.device.startswith("cuda")
    args.size = args.size or ("640x192" if gpu else "128x40")
    if args.recipe:
        print(" ".join(recipe(args)))
        return 0
    if args.out is None:
        sys.exit("learn.py: give --out DIR (or --recipe)")
    out = args.out.expanduser().resolve()
    if (out / "learn.json").exists():
        sys.exit(f"{out} holds a finished run (learn.json); give another --out")
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    (out / "eval").mkdir()
    started = time.time()
    run = Commands(out / "commands.log")
    if args.data_from is not None:
        for name in ("data", "test_data", "mix", "recipe.toml"):
            (shutil.copytree if (args.data_from / name).is_dir() else shutil.copyfile)(args.data_from / name, out / name)
    else:
        prepare_data(args, run, out, args.size)
    base = baselines(run, out, args)
    curve, checkpoint = train_and_score(args, run, out)
    trained, untrained = curve[-1], curve[0]
    g = goals(trained, untrained, base)
    title = f"{args.size}, seed {args.seed}, {args.steps} steps, {'R50' if gpu else 'resnet18'} on {args.device}"
    plot_curve(out / "learning_curve.png", curve, losses(out / "run"), base, title)
    depth_panel(out / "depth_panel.png", out, checkpoint, args.device)
    body = {"size": args.size, "seed": args.seed, "data_from": str(args.data_from) if args.data_from else None, "scene_seed": args.scene_seed, "scenes": args.scenes,
            "rooms": args.rooms, "streets": args.streets, "device": args.device,
            "steps": args.steps, "batch_size": args.batch_size, "lr": args.lr,
            "lr_step": args.lr_step, "lr_gamma": args.lr_gamma, "max_depth": args.max_depth,
            "encoder_norm": args.encoder_norm,
            "trained": trained, "baselines": {"untrained": untrained, **base}, "goals": g, "met": met(g),
            "curve": curve, "checkpoint": str(checkpoint), "commands": run.ran,
            "figures": {"learning_curve": str(out / "learning_curve.png"), "depth_panel": str(out / "depth_panel.png")},
            "wall_minutes": (time.time() - started) / 60}
    tmp = out / "learn.json.tmp"
    tmp.write_text(json.dumps(body, indent=1))
    os.replace(tmp, out / "learn.json")
    print(f"\n{title}; {body['wall_minutes']:.1f} min")
    print(f"{'':24s} {'abs_rel':>8s} {'a1':>7s} {'ate5':>8s}")
    for name, r in (("trained", trained), ("(a) untrained", untrained), ("(b) best constant", base["constant"]),
                    ("(c) zero motion", base["zero_motion"])):
        print(f"{name:24s} {r.get('abs_rel', float('nan')):8.3f} {r.get('a1', float('nan')):7.3f} "
              f"{r.get('ate5', float('nan')):8.4f}")
    for k, v in g.items():
        print(f"  {k:22s} {v.get('ratio', v.get('difference')):.3f} (goal {'>=' if 'difference' in v else '<='} "
              f"{v['goal']}): {'met' if met(g)[k] else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
