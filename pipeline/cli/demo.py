"""`simvodis-data demo`: the whole pipeline on a generated sequence, no download needed.

Render a room in TUM RGB-D's layout, ingest it, mix it as variant r, stream a few augmented batches,
train SimVODIS for a few steps at 320x96 (ResNet-18 Mask R-CNN with random weights: no weights can be downloaded),
evaluate the run (depth and trajectory) on a generated test sequence it never saw, then render a short video clip
of the room and run the trained network over it with `infer`.
"""
from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Callable

from ...core.errors import UsageError
from ..storage import checked
from ..ingest.run import IngestOptions, ingest
from .inspect import inspect_dataset
from ..fixtures.tum import write_tum

MARKER = ".simvodis-demo"  # in a folder the demo made: a rerun may write there again
DEMO_SIZE = (320, 96)  # not the paper's 640x192: the CPU training steps below take seconds, not minutes


def run_demo(out: Path | None, frames: int = 48, steps: int = 4, echo: Callable[[str], None] = print,
             keep: bool = False) -> Path:
    """Generate, ingest, inspect, mix, stream, train, evaluate and infer; returns the demo folder. Without `out`
    the demo runs in a temporary folder, removed at the end (also after an error or Ctrl-C) unless `keep`."""
    if out is not None:
        return _stages(claim(Path(out).expanduser()), frames, steps, echo)
    root = Path(tempfile.mkdtemp(prefix="simvodis-demo-"))
    try:
        return _stages(root, frames, steps, echo)
    finally:
        if keep:
            echo(f"kept the demo folder {root}")
        else:
            # a demo is some hundred MB: left in the temp folder, every run would add to it
            shutil.rmtree(root, ignore_errors=True)
            echo(f"removed the demo folder {root} (--keep or --out DIR keeps it)")


def claim(out: Path) -> Path:
    """--out DIR as the demo's own: a new or empty folder, or one an earlier demo made (its marker). The demo
    replaces stores, mixes and runs by their names: in any other folder those could be the user's."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder; give a new or empty folder")
    if out.is_dir() and any(out.iterdir()) and not (out / MARKER).is_file():
        raise UsageError(f"--out {out}: holds files the demo did not write; give a new or empty folder")
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text("made by simvodis-data demo: a later demo may replace what is in this folder\n")
    return out


def _stages(root: Path, frames: int, steps: int, echo: Callable[[str], None]) -> Path:
    echo(f"demo folder: {root} (every output below is in it)")
    mix_dir = demo_mix(root, frames, echo=echo)
    stream_demo(mix_dir, echo)
    train_demo(root, mix_dir, steps, echo)
    eval_demo(root, root / "runs" / "demo", echo)
    infer_demo(root, root / "runs" / "demo", echo)
    return root


def demo_mix(root: Path, frames: int, size: tuple[int, int] = DEMO_SIZE, echo: Callable[[str], None] = print,
             progress: bool = True) -> Path:
    """The demo's first three stages: a generated room rendered in TUM RGB-D's layout, ingested at `size`, mixed
    as variant r under root/mixes/r (also benchmarks/stream_wait.py's mix); returns the mix folder."""
    from .inspect import inspect_mix
    from ..mix import mix
    from ..mix.recipes import variant

    echo(f"[1/7] rendering {frames} frames of a generated room in TUM RGB-D layout ...")
    seq = write_tum(root / "raw", frames=frames, freiburg=1, name="demo")
    echo("[2/7] ingest tum")
    ingest("tum", [seq], root / "data", IngestOptions(size=size, triplet_dt=0.2, overwrite=True), progress=progress)
    echo(inspect_dataset(root / "data" / "tum"))
    echo("[3/7] mix --variant r")
    mix(variant("r"), root / "data", root / "mixes" / "r", seed=0, scheduler="threads", overwrite=True,
        progress=progress)
    echo(inspect_mix(root / "mixes" / "r"))
    return root / "mixes" / "r"


def stream_demo(mix_dir: Path, echo: Callable[[str], None], batches: int = 3) -> None:
    from ..stream.loader import TripletStream

    echo("[4/7] stream: TripletStream(augment=True) through a DataLoader")
    stream = TripletStream(mix_dir, shuffle=True, seed=0, augment=True, batch_size=4)
    start, n = time.perf_counter(), 0
    for i, batch in enumerate(stream.loader(num_workers=0)):
        n += len(batch["index"])
        if i < batches:
            echo(f"  batch {i}: frames {tuple(batch['frames'].shape)} {batch['frames'].dtype}, "
                 f"K {tuple(batch['K'].shape)}, index {batch['index'].tolist()}")
    echo(f"  {n} triplets in {time.perf_counter() - start:.2f} s ({n / (time.perf_counter() - start):.0f} triplets/s)")


def train_demo(root: Path, mix_dir: Path, steps: int, echo: Callable[[str], None]) -> None:
    from ...model.config import TrainConfig
    from .training import train_from_mix

    echo(f"[5/7] train {steps} steps (resnet18 backbone, random Mask R-CNN weights, pose branch on P3): they show "
         "the run's layout, not a result (what a CPU run learns: benchmarks/learn.py, README)")
    config = TrainConfig(run_dir=str(root / "runs" / "demo"), epochs=1, batch_size=2, max_steps=steps,
                         backbone="resnet18", pretrained=False, pose_level="p3", log_every=1)
    result = train_from_mix(str(mix_dir), config, workers=0)
    echo(f"  run folder {result['run_dir']}: step {result['step']}, loss {result['loss']:.4f}")


def eval_demo(root: Path, run: Path, echo: Callable[[str], None], frames: int = 16) -> None:
    """`eval depth --split tum` and `eval trajectory` on a generated test sequence (another stretch of the room)."""
    from ..evaluate.depth import DepthOptions, evaluate_depth, format_result
    from ..evaluate.trajectory_files import TrajectoryOptions, evaluate_trajectory, format_trajectory
    from ..evaluate.predict import Predictor
    from ..storage.store import open_store
    from ...core.trajectory import chain_camera_to_world, steps_from_triplets, write_tum as write_trajectory

    echo(f"[6/7] eval: depth and trajectory of the run on {frames} generated test frames it never saw")
    seq = write_tum(root / "raw_test", frames=frames, freiburg=1, name="demo_test", seed=1)
    # a frames-only store: 16 frames span too little time for one triplet, and evaluation needs none
    ingest("tum", [seq], root / "test_data", IngestOptions(size=DEMO_SIZE, split="test", overwrite=True,
                                                          allow_no_triplets=True), progress=False)
    predictor = Predictor.load(run=run, device="cpu")
    body = evaluate_depth(DepthOptions(split="tum", data=root / "test_data", out=root / "eval" / "depth",
                                       progress=False), predictor)
    echo(format_result(body))
    group = open_store(root / "test_data" / "tum")[seq.name]
    prev, nxt = predictor.triplet_poses(lambda k: checked.read(group, "rgb", k), group["rgb"].shape[0])
    estimate = write_trajectory(root / "eval" / "trajectory.txt", checked.read(group, "timestamp", slice(None)),
                                chain_camera_to_world(steps_from_triplets(prev, nxt)), comment="demo run, network units")
    body = evaluate_trajectory(estimate, seq / "groundtruth.txt", TrajectoryOptions(out=root / "eval" / "trajectory"))
    echo(format_trajectory(body))
    echo(f"  metrics in {root / 'eval'} (metrics.json, per_frame.csv, PNG panels)")


def infer_demo(root: Path, run_dir: Path, echo: Callable[[str], None]) -> Path:
    from ..infer.run import InferOptions, infer
    from ..fixtures.video import make_clip, write_video

    echo("[7/7] infer: the trained run over a generated 4 s video clip (trajectory, depth, detections)")
    clip = make_clip([("move", 4.0)], fps=10.0, size=(320, 240), environment="indoor")
    video = write_video(root / "clip" / "walk.mp4", clip)
    K = [float(v) for v in (clip.K[0, 0], clip.K[1, 1], clip.K[0, 2], clip.K[1, 2])]
    # Random Mask R-CNN weights score every class near 1/91, so nothing reaches --score 0.7: the demo keeps the
    # 3 best boxes above 0.02 per frame to show the overlay. With trained weights the default 0.7 is the one to use.
    options = InferOptions(run=run_dir, size=DEMO_SIZE, score=0.02, max_detections=3, overwrite=True,
                           camera={"intrinsics": ",".join(map(repr, K)),
                                   "environment": "indoor"})
    summary = infer(video, root / "infer", options)
    echo(f"  {root / 'infer'}: {summary['frames']} frames, {summary['triplets']} triplets, "
         f"{summary['detections']} detections, {summary['frames_per_s']:.2f} frames/s; see preview.mp4, "
         "trajectory.png, overlay/ and depth/")
    return root / "infer"
