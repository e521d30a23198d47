"""`simvodis-data eval pose`: snippet ATE (monodepth2's protocol) and APE/RPE of whole predicted sequences of a
store (KITTI odometry's test lists, or TUM RGB-D and 7-Scenes sequences).

Steps are T_{k+1<-k} (core/trajectory.py): the network's centre->next pose of the triplet centred at k, and
monodepth2's "local pose" inv(inv(G_k) G_{k+1}) of ground-truth camera-to-world poses G. Which frames a split
evaluates, and their ground truth, is splits.py's.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ...core import trajectory
from ...core.errors import InputError, UsageError
from . import kitti_segments, report, splits
from . import trajectory_error
from .depth import read_npy

if TYPE_CHECKING:  # the network (and torch) load only when a run is evaluated
    from .predict import Predictor

SNIPPET_COLUMNS = ["sequence", "start", "frames", "ate", "scale"]


@dataclass
class PoseOptions:
    data: str | Path
    sequences: tuple[str, ...] | None = None  # kitti: 09, 10; tum / 7scenes: the store's test-split sequences
    out: str | Path | None = None
    snippet: int = 5
    rpe_delta: str = "1"
    partial: bool = False
    progress: bool = True
    split: str = "kitti"
    frames_step: int = 1  # tum / 7scenes: every Nth stored frame
    align: str = "sim3"  # of the whole predicted trajectory, before APE, RPE and (kitti) the segment errors


def _plans(options: PoseOptions, store: splits.Store, predictions) -> list[splits.PoseSequence]:
    """Every sequence to evaluate, and every predictions file read and checked, before any work."""
    plans = splits.pose_sequences(store, options.sequences, options.partial, options.frames_step)
    if options.split == "kitti":
        expected = [(p.counts["listed"], f"steps of sequence {p.name}'s test list") for p in plans]
    else:
        expected = [(len(p.frames) - 1, f"steps between the {len(p.frames)} evaluated frames of {p.name}")
                    for p in plans]
    if predictions and len(predictions) != len(plans):
        raise UsageError(f"{len(predictions)} --predictions files for {len(plans)} sequences "
                         f"({', '.join(p.name for p in plans)}): one each, in that order")
    for k, (plan, (count, what)) in enumerate(zip(plans, expected)):
        if predictions:
            given = read_npy(predictions[k], count, what, 3, (4, 4))
            if not np.all(np.isfinite(given)):
                raise InputError(predictions[k], "holds NaN or infinite poses")
            plan.given = np.asarray(given[:len(plan.frames) - 1], np.float64)
    return plans


def evaluate_pose(options: PoseOptions, predictor: Predictor | None = None,
                  predictions: list[str | Path] | None = None) -> dict:
    """Per sequence: snippet ATE (mean, population std), APE after Sim(3) alignment and RPE of the whole
    trajectory; with options.out also per_frame.csv (one row per snippet), trajectory files and top views.
    --split kitti: KITTI odometry's test lists; tum / 7scenes: every stored frame of the chosen sequences."""
    started = time.time()
    if (predictor is None) == (not predictions):
        raise UsageError("give one of --run RUN, --checkpoint FILE or --predictions FILE.npy (one per sequence)")
    if options.split != "kitti" and options.partial:
        raise UsageError("--partial is for the KITTI test lists; tum and 7scenes evaluate the frames stored")
    delta = trajectory_error.parse_delta(options.rpe_delta)
    if options.align not in trajectory_error.ALIGNMENTS:
        raise UsageError(f"--align must be one of {', '.join(trajectory_error.ALIGNMENTS)}, got {options.align!r}")
    store = splits.pose_store(options.split, options.data)
    plans = _plans(options, store, predictions)
    out = report.prepare(options.out)
    results, snippets = {}, []
    for plan in plans:
        if plan.given is not None:
            pred_steps = plan.given
        else:
            prev, nxt = predictor.triplet_poses(lambda i: store.read(plan.group, "rgb", plan.frames[i]),
                                                len(plan.frames), options.progress)
            pred_steps = trajectory.steps_from_triplets(prev, nxt)
        results[plan.name], rows, trajectories = score_sequence(plan.name, pred_steps, plan.truth, options.snippet,
                                                                delta, options.align, options.split == "kitti")
        results[plan.name]["steps"] = plan.counts
        snippets += [{**r, "start": plan.labels[r["start"]]} for r in rows]
        if out is not None:
            _write_sequence(out, plan.name, trajectories)
            if "kitti_segments" in results[plan.name]:
                kitti_segments.write(out, f"{plan.name}_", results[plan.name]["kitti_segments"])
    body = {"data": str(store.path), "split": options.split, "align": options.align, "sequences": results,
            "snippet_frames": options.snippet,
            "predictions": predictor.describe() if predictor is not None else {"files": [str(p) for p in predictions]},
            "seconds": round(time.time() - started, 2)}
    if out is not None:
        report.write_csv(out / "per_frame.csv", snippets, SNIPPET_COLUMNS)
        report.write_json(out / report.METRICS_FILE, body)
    return body


def _write_sequence(out: Path, name: str, trajectories: dict) -> None:
    trajectory.write_kitti(out / f"{name}_predicted.txt", trajectories["prediction"])
    trajectory.write_kitti(out / f"{name}_groundtruth.txt", trajectories["ground truth"])
    report.write_top_view(out / f"{name}_top_view.png", {"ground truth": trajectories["ground truth"],
                                                        "prediction (aligned)": trajectories["aligned"]})


def score_sequence(seq: str, pred_steps: np.ndarray, truth: np.ndarray, snippet: int, delta, align: str = "sim3",
                   segments: bool = False) -> tuple:
    """One sequence's numbers, its per-snippet rows and its trajectories. `truth` holds the N camera-to-world
    ground-truth poses (NaN where unknown: snippets touching one are left out, and the whole-trajectory errors
    are over the frames with a pose). `segments`: also KITTI's segment errors of the aligned trajectory."""
    known = np.isfinite(truth).all(axis=(1, 2))
    gt_steps = trajectory.steps_from_poses(np.where(known[:, None, None], truth, np.eye(4)))
    gt_steps[~(known[1:] & known[:-1])] = np.nan
    ates, scales = trajectory_error.snippet_ates(pred_steps, gt_steps, snippet)
    keep = np.isfinite(ates)
    if not keep.any():
        raise UsageError(f"sequence {seq}: no {snippet}-frame snippet with ground truth at every frame")
    pred = trajectory.chain_camera_to_world(pred_steps)
    gt = np.linalg.inv(truth[np.argmax(known)]) @ truth  # the first known pose at the origin, as the prediction's
    try:
        whole = trajectory_error.trajectory_errors(pred[known], gt[known], align, delta)
    except trajectory_error.DegenerateTrajectory as exc:  # a prediction that never moves (the zero-motion baseline): no Sim(3) fits it,
        whole = {"unaligned": str(exc), "_aligned": pred[known]}  # while its snippet ATE still scores it
    rows = [{"sequence": seq, "start": i, "frames": min(snippet, len(gt_steps) - i + 1), "ate": float(a),
             "scale": float(s)} for i, (a, s) in enumerate(zip(ates, scales)) if np.isfinite(a)]
    body = {"snippet_ate": {"mean": float(np.mean(ates[keep])), "std": float(np.std(ates[keep])),
                            "count": int(keep.sum())},
            "trajectory": trajectory_error.public_part(whole)}
    if segments and known.all() and "unaligned" not in whole:
        body["kitti_segments"] = kitti_segments.summary(kitti_segments.segments(whole["_aligned"], gt), align)
    return body, rows, {"prediction": pred, "ground truth": gt, "aligned": whole["_aligned"]}


def format_pose(body: dict) -> str:
    rows = {seq: {"ate": r["snippet_ate"]["mean"], "std": r["snippet_ate"]["std"],
                  "ape_rmse": r["trajectory"].get("ape", {}).get("rmse", float("nan")),
                  "rpe_rmse": r["trajectory"].get("rpe", {}).get("rmse", float("nan"))}
            for seq, r in body["sequences"].items()}
    labels = {"ate": f"ATE ({body['snippet_frames']}-frame)", "std": "std",
              "ape_rmse": f"APE rmse ({body.get('align', 'sim3')})", "rpe_rmse": "RPE rmse"}
    lines = [report.table(rows, list(labels), labels, first="sequence"),
             "; ".join(f"{s}: {_steps_line(r['steps'])}" for s, r in body["sequences"].items())]
    lines += [f"{s}: {kitti_segments.describe(r['kitti_segments'])}" for s, r in body["sequences"].items()
              if "kitti_segments" in r]
    lines += [f"{s}: no APE or RPE: {r['trajectory']['unaligned']}" for s, r in body["sequences"].items()
              if "unaligned" in r["trajectory"]]
    return "\n".join(lines)


def _steps_line(steps: dict) -> str:
    if "listed" in steps:
        return f"{steps['evaluated']} of {steps['listed']} steps"
    return (f"{steps['frames']} frames (every {steps['frames_step']}), {steps['with_pose']} with a pose, "
            f"{steps['split']} split")
