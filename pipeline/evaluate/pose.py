"""`simvodis-data eval pose` (KITTI odometry, monodepth2's snippet ATE, plus APE/RPE of whole sequences) and
`simvodis-data eval trajectory` (evo's APE and RPE between two trajectory files).

Steps are T_{k+1<-k} (core/trajectory.py): the network's centre->next pose of the triplet centred at k, and
monodepth2's "local pose" inv(inv(G_k) G_{k+1}) of ground-truth camera-to-world poses G.
"""
from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow.parquet as pq
import zarr

from ... import manifests
from ...core import trajectory
from ..storage import checked
from ...core import pictures
from ...core.errors import InputError, UsageError
from . import kitti_segments, report
from . import trajectory_error as te
from .depth import read_npy

if TYPE_CHECKING:  # the network (and torch) load only when a run is evaluated
    from .predict import Predictor

DATASET = "kitti-odometry"
SNIPPET_COLUMNS = ["sequence", "start", "frames", "ate", "scale"]
TOP_VIEW_TITLE = "top view: x right, z forward"


DELTA_SUFFIXES = {"": "frames", "f": "frames", "m": "m", "d": "deg", "deg": "deg", "r": "rad", "rad": "rad"}


def parse_delta(text: str) -> tuple[float, str]:
    """`--rpe-delta`: `N` (or `Nf`) frames, `Nm` metres, `Ndeg` (`Nd`) degrees, `Nrad` (`Nr`) radians
    -> (N, unit) with unit frames | m | deg | rad."""
    match = re.fullmatch(r"\s*(\d+(?:\.\d*)?|\.\d+)\s*([a-z]*)\s*", str(text))
    unit = DELTA_SUFFIXES.get(match.group(2)) if match else None
    if unit is None or float(match.group(1)) <= 0 or (unit == "frames" and not float(match.group(1)).is_integer()):
        raise UsageError(f"--rpe-delta wants N frames (a positive integer), Nm metres, Ndeg degrees or Nrad "
                         f"radians (e.g. 10, 2m, 5deg), got {text!r}")
    return float(match.group(1)), unit


@dataclass(frozen=True)
class Metrics:
    """How APE and RPE are computed (evo's options: docs/EVAL.md)."""
    relation: str = "trans"  # --pose-relation, for APE and RPE
    all_pairs: bool = False
    delta_tol: float = 0.1  # relative, for all pairs by path or angle
    pairs_from_reference: bool = False
    n_to_align: int | None = None
    align_origin: bool = False


def trajectory_errors(estimate: np.ndarray, reference: np.ndarray, mode: str, delta: tuple[float, str],
                      metrics: Metrics = Metrics()) -> dict:
    """APE after alignment and RPE of paired camera-to-world poses, with evo's definitions and statistics."""
    if len(estimate) < 3:
        raise UsageError(f"{len(estimate)} paired poses: alignment and APE need at least 3")
    if not metrics.delta_tol >= 0:
        raise UsageError(f"--delta-tol must be 0 or more, got {metrics.delta_tol}")
    aligned, alignment = te.align(estimate, reference, mode, metrics.n_to_align, metrics.align_origin)
    ape = te.ape_errors(aligned, reference, metrics.relation)
    pairs = te.rpe_pairs(reference if metrics.pairs_from_reference else aligned, *delta, metrics.all_pairs,
                         metrics.delta_tol)
    if not len(pairs):
        raise UsageError(f"--rpe-delta {delta[0]:g} {delta[1]} gives no pose pairs on this trajectory")
    rpe = te.rpe_errors(aligned, reference, pairs, metrics.relation)
    unit = te.RELATIONS[metrics.relation]
    return {"alignment": alignment,
            "ape": {"relation": metrics.relation, "error_unit": unit, **te.statistics(ape)},
            "rpe": {"delta": delta[0], "unit": delta[1], "pairs": len(pairs), "all_pairs": metrics.all_pairs,
                    "relation": metrics.relation, "error_unit": unit, **te.statistics(rpe)},
            "_aligned": aligned, "_ape": ape}


def _public(result: dict) -> dict:
    return {k: v for k, v in result.items() if not k.startswith("_")}


# --- eval trajectory ----------------------------------------------------------------------------------------


@dataclass
class TrajectoryOptions:
    format: str | None = None  # tum | kitti (default: from the files)
    align: str | None = None  # default sim3, or none with align_origin
    rpe_delta: str = "1"
    snippet: int | None = None
    max_dt: float | None = None  # default: the association's own (te.ASSOCIATIONS)
    offset: float = 0.0
    out: str | Path | None = None
    association: str = "tum"
    t_start: float | None = None  # only ground-truth poses stamped in [t_start, t_end] (evo cuts the reference)
    t_end: float | None = None
    metrics: Metrics = Metrics()


def read_pair(estimate: Path, groundtruth: Path, options: TrajectoryOptions):
    """The two files' poses paired: by timestamp (TUM: the TUM benchmark's one-to-one association, or evo's
    nearest-stamp one) or by line (KITTI)."""
    fmt = options.format
    formats = {p: trajectory.trajectory_format(p) for p in (estimate, groundtruth)}
    for path, found in formats.items():
        if fmt is not None and found != fmt:
            raise InputError(path, f"a {found.upper()} trajectory, not the --format {fmt} asked for")
    if formats[estimate] != formats[groundtruth]:
        raise InputError(estimate, f"a {formats[estimate].upper()} trajectory, but {groundtruth} is "
                                   f"{formats[groundtruth].upper()}: give two files of one format")
    if formats[estimate] == "kitti":
        if options.t_start is not None or options.t_end is not None:
            raise UsageError("--t-start / --t-end select by timestamp: KITTI files have none")
        est, gt = trajectory.read_kitti(estimate), trajectory.read_kitti(groundtruth)
        if len(est) != len(gt):
            raise InputError(estimate, f"{len(est)} poses, {groundtruth} has {len(gt)}: KITTI files pair poses line by line")
        return "kitti", est, gt, {"estimate": len(est), "groundtruth": len(gt), "matched": len(est)}, np.arange(len(est))
    t_est, est = trajectory.read_tum(estimate)
    t_gt, gt = trajectory.read_tum(groundtruth)
    counts = {"estimate": len(est), "groundtruth": len(gt)}
    t_gt, gt = _time_range(groundtruth, t_gt, gt, options.t_start, options.t_end)
    max_dt = _max_dt(options)
    if options.association == "tum":
        pairs = te.associate(t_gt, t_est, max_dt, options.offset)
    else:
        pairs = te.associate_nearest(t_gt, t_est, max_dt, options.offset)
    if not len(pairs):
        raise InputError(estimate, f"no timestamp within {max_dt} s of one in {groundtruth} (offset {options.offset} s)")
    counts.update({"in_time_range": len(gt), "matched": len(pairs)})
    return "tum", est[pairs[:, 1]], gt[pairs[:, 0]], counts, t_est[pairs[:, 1]]


def _max_dt(options: TrajectoryOptions) -> float:
    if options.association not in te.ASSOCIATIONS:
        raise UsageError(f"--association must be one of {', '.join(te.ASSOCIATIONS)}, got {options.association!r}")
    max_dt = te.ASSOCIATIONS[options.association] if options.max_dt is None else options.max_dt
    if not max_dt > 0:
        raise UsageError("--max-dt must be positive")
    return max_dt


def _time_range(path: Path, stamps: np.ndarray, poses: np.ndarray, start: float | None, end: float | None):
    """The ground truth's poses stamped in [start, end] (evo's --t_start / --t_end, inclusive)."""
    if start is None and end is None:
        return stamps, poses
    lo = stamps[0] if start is None else start
    hi = stamps[-1] if end is None else end
    if lo > hi:
        raise UsageError(f"--t-start {lo} is after --t-end {hi}")
    keep = (stamps >= lo) & (stamps <= hi)
    if not keep.any():
        raise InputError(path, f"no pose stamped between {lo} and {hi} (--t-start / --t-end)")
    return stamps[keep], poses[keep]


def evaluate_trajectory(estimate: str | Path, groundtruth: str | Path, options: TrajectoryOptions) -> dict:
    estimate, groundtruth = Path(estimate).expanduser(), Path(groundtruth).expanduser()
    delta = parse_delta(options.rpe_delta)
    mode = options.align or ("none" if options.metrics.align_origin else "sim3")
    if mode not in te.ALIGNMENTS:
        raise UsageError(f"--align must be one of {', '.join(te.ALIGNMENTS)}")
    fmt, est, gt, counts, stamps = read_pair(estimate, groundtruth, options)
    out = report.prepare(options.out)
    result = trajectory_errors(est, gt, mode, delta, options.metrics)
    association = {"association": options.association, "max_dt": _max_dt(options), "offset": options.offset,
                   "t_start": options.t_start, "t_end": options.t_end}
    body = {"estimate": str(estimate), "groundtruth": str(groundtruth), "format": fmt, "poses": counts,
            "options": association if fmt == "tum" else {}, **_public(result)}
    if fmt == "kitti":
        body["kitti_segments"] = kitti_segments.summary(kitti_segments.segments(result["_aligned"], gt), mode)
    if options.snippet:
        ates, _ = te.snippet_ates(trajectory.steps_from_poses(est), trajectory.steps_from_poses(gt), options.snippet)
        body["snippet"] = {"frames": options.snippet, "count": len(ates), "mean": float(np.mean(ates)),
                           "std": float(np.std(ates))}
    if out is not None:
        rows = [{"pose": k, "stamp": float(t), "ape": float(e)} for k, (t, e) in enumerate(zip(stamps, result["_ape"]))]
        report.write_csv(out / "per_frame.csv", rows, ["pose", "stamp", "ape"])
        report.write_png(out / "top_view.png", pictures.top_view({"ground truth": gt[:, :3, 3],
                                                                  "estimate (aligned)": result["_aligned"][:, :3, 3]},
                                                                 "m", TOP_VIEW_TITLE))
        if "kitti_segments" in body:
            write_segments(out, "", body["kitti_segments"])
        report.write_json(out / report.METRICS_FILE, body)
    return body


def _error_label(part: dict, name: str) -> str:
    unit = f", {part['error_unit']}" if part["error_unit"] else ""
    return f"{name} ({part['relation']}{unit}"


def format_trajectory(body: dict) -> str:
    ape, rpe = body["ape"], body["rpe"]
    rows = {_error_label(ape, "APE") + ")": ape,
            _error_label(rpe, "RPE") + f"; {rpe['delta']:g} {rpe['unit']}{', all pairs' if rpe['all_pairs'] else ''})": rpe}
    lines = [report.table(rows, list(te.STATS), first=_alignment_line(body["alignment"]))]
    p = body["poses"]
    paired = f"poses: {p['estimate']} estimated, {p['groundtruth']} ground truth"
    if "in_time_range" in p and p["in_time_range"] != p["groundtruth"]:
        paired += f" ({p['in_time_range']} in the time range)"
    lines.append(paired + f", {p['matched']} paired"
                 + (f" ({body['options']['association']} association, max-dt {body['options']['max_dt']:g} s)"
                    if body["options"] else "")
                 + (f"; scale {body['alignment']['scale']:.4f}" if "scale" in body["alignment"] else ""))
    if "kitti_segments" in body:
        lines.append(kitti_segments.describe(body["kitti_segments"]))
    if "snippet" in body:
        s = body["snippet"]
        lines.append(f"snippet ATE ({s['frames']} frames, {s['count']} snippets): {s['mean']:.4f} +- {s['std']:.4f}")
    return "\n".join(lines)


def write_segments(out: Path, prefix: str, body: dict) -> None:
    """The segment metric's per-length and per-speed CSVs and the devkit's two plots."""
    report.write_csv(out / f"{prefix}kitti_lengths.csv", body["lengths"], kitti_segments.LENGTH_COLUMNS)
    report.write_csv(out / f"{prefix}kitti_speeds.csv", body["speeds"], kitti_segments.SPEED_COLUMNS)
    for name, image in kitti_segments.plots(body).items():
        report.write_png(out / f"{prefix}{name}.png", image)


def _alignment_line(alignment: dict) -> str:
    text = alignment["mode"]
    if "poses_aligned" in alignment:
        text += f" ({alignment['poses_aligned']} poses)"
    return text + (" + origin" if "origin" in alignment else "")


# --- eval pose ------------------------------------------------------------------------------------------------

POSE_SPLITS = {"kitti": "kitti-odometry", "tum": "tum", "7scenes": "7scenes"}  # --split -> DATA/<dataset>
KITTI_SEQUENCES = ("09", "10")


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


@dataclass
class _Plan:
    """One sequence to evaluate: its frames in the store, their ground truth and how steps are labelled."""
    name: str  # as reported
    group: str  # the store's sequence
    frames: list[int]  # store indices of the N frames; the steps are frames[k] -> frames[k + 1]
    labels: list[int]  # per step, the frame number reported for the snippet starting there
    truth: np.ndarray  # (N, 4, 4) camera-to-world ground truth, NaN where unknown
    counts: dict
    given: np.ndarray | None = None  # (N - 1, 4, 4) predicted steps from a file


def _kitti_frames(store: Path, seq: str) -> tuple[str, dict[int, int], list[int]]:
    """The stored sequence of camera 2, its frame number -> position, and the test list's frame numbers."""
    name = f"{seq}_image_2"
    table = pq.read_table(store / "frames.parquet", columns=["sequence", "frame", "source_rgb"]).to_pandas()
    rows = table[table["sequence"] == name]
    if rows.empty:
        raise InputError(store, f"no sequence {name} (ingest KITTI odometry sequence {seq}'s image_2)")
    where = {int(Path(src).stem): int(idx) for src, idx in zip(rows["source_rgb"], rows["frame"])}
    listed = [int(line.split()[1]) for line in
              manifests.split_file("odom", f"test_files_{seq}.txt").read_text().splitlines() if line.strip()]
    return name, where, listed


def _steps_found(store: Path, seq: str, listed: list[int], where: dict[int, int], partial: bool) -> int:
    """How many of the list's steps k -> k+1 (a prefix of the list) have both frames stored."""
    n = 0
    while n < len(listed) and listed[n] in where and listed[n] + 1 in where:
        n += 1
    if n < len(listed) and not partial:
        raise InputError(store, f"sequence {seq}: {len(listed) - n} of the {len(listed)} steps of its test list are "
                                f"missing (first: frame {listed[n]} -> {listed[n] + 1}); pass --partial to evaluate "
                                f"the {n} found")
    if n < 2:
        raise InputError(store, f"sequence {seq}: {n} steps of its test list stored; pose evaluation needs 2 or more")
    return n


def _ground_truth(store: Path, group, name: str, frames: list[int]) -> np.ndarray:
    if "pose" not in group:
        raise InputError(store / "store.zarr" / name, "no ground-truth poses in this sequence")
    return checked.read(group, "pose", np.asarray(frames))


def _kitti_plan(store: Path, root, seq: str, partial: bool) -> tuple[_Plan, int]:
    name, where, listed = _kitti_frames(store, seq)
    n = _steps_found(store, seq, listed, where, partial)
    frames = [where[f] for f in listed[:n]] + [where[listed[n - 1] + 1]]
    truth = _ground_truth(store, root[name], name, frames)
    return _Plan(seq, name, frames, listed[:n], truth, {"listed": len(listed), "evaluated": n}), len(listed)


def _sequence_splits(store: Path) -> tuple[dict[str, list[str]], object]:
    table = pq.read_table(store / "frames.parquet", columns=["sequence", "frame", "split"]).to_pandas()
    return table.groupby("sequence")["split"].agg(lambda s: sorted(set(s))).to_dict(), table


def _indoor_plans(store: Path, root, names: tuple[str, ...] | None, step: int) -> list[_Plan]:
    """tum / 7scenes: every `step`th stored frame of each sequence. By default the test-split sequences (those
    `eval depth` evaluates); a sequence named with --sequences may be of any split (a held-out train sequence)."""
    if step < 1:
        raise UsageError("--frames-step must be at least 1")
    splits, table = _sequence_splits(store)
    test = sorted(seq for seq, s in splits.items() if s == ["test"])
    for name in names or ():
        if name not in splits:
            raise InputError(store, f"no sequence {name!r} (sequences: {', '.join(sorted(splits)) or 'none'})")
    chosen = list(names or test)
    if not chosen:
        raise InputError(store, "holds no test-split sequence (ingest one with --split test, or name sequences "
                                "with --sequences)")
    plans = []
    for name in chosen:
        frames = [int(f) for f in sorted(table.loc[table["sequence"] == name, "frame"])[::step]]
        if len(frames) < 3:
            raise InputError(store, f"sequence {name}: {len(frames)} frames (every {step}th); pose evaluation "
                                    "needs 3 or more")
        truth = _ground_truth(store, root[name], name, frames)
        known = int(np.isfinite(truth).all(axis=(1, 2)).sum())
        if known < 3:
            raise InputError(store / "store.zarr" / name, f"{known} of its {len(frames)} frames have a ground-truth "
                                                          "pose; pose evaluation needs 3 or more")
        counts = {"frames": len(frames), "with_pose": known, "frames_step": step, "split": "/".join(splits[name])}
        plans.append(_Plan(name, name, frames, frames[:-1], truth, counts))
    return plans


def _plans(options: PoseOptions, store: Path, root, predictions) -> list[_Plan]:
    """Every sequence's plan, and every predictions file read and checked, before any work."""
    if options.split == "kitti":
        expected, plans = [], []
        for seq in options.sequences or KITTI_SEQUENCES:
            plan, listed = _kitti_plan(store, root, seq, options.partial)
            plans.append(plan)
            expected.append((listed, f"steps of sequence {seq}'s test list"))
    else:
        plans = _indoor_plans(store, root, options.sequences, options.frames_step)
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
    if options.split not in POSE_SPLITS:
        raise UsageError(f"--split must be one of {', '.join(POSE_SPLITS)}, got {options.split!r}")
    if (predictor is None) == (not predictions):
        raise UsageError("give one of --run RUN, --checkpoint FILE or --predictions FILE.npy (one per sequence)")
    if options.split != "kitti" and options.partial:
        raise UsageError("--partial is for the KITTI test lists; tum and 7scenes evaluate the frames stored")
    delta = parse_delta(options.rpe_delta)
    if options.align not in te.ALIGNMENTS:
        raise UsageError(f"--align must be one of {', '.join(te.ALIGNMENTS)}, got {options.align!r}")
    dataset = POSE_SPLITS[options.split]
    store = Path(options.data).expanduser() / dataset
    if not (store / "ingest.json").is_file():
        raise InputError(store, f"no complete {dataset} store here (no ingest.json): ingest it first")
    root = zarr.open_group(str(store / "store.zarr"), mode="r")
    plans = _plans(options, store, root, predictions)
    out = report.prepare(options.out)
    results, snippets = {}, []
    for plan in plans:
        group = root[plan.group]
        if plan.given is not None:
            pred_steps = plan.given
        else:
            prev, nxt = predictor.triplet_poses(lambda i: checked.read(group, "rgb", plan.frames[i]), len(plan.frames),
                                                options.progress)
            pred_steps = trajectory.steps_from_triplets(prev, nxt)
        results[plan.name], rows, trajectories = score_sequence(plan.name, pred_steps, plan.truth, options.snippet,
                                                                delta, options.align, options.split == "kitti")
        results[plan.name]["steps"] = plan.counts
        snippets += [{**r, "start": plan.labels[r["start"]]} for r in rows]
        if out is not None:
            _write_sequence(out, plan.name, trajectories)
            if "kitti_segments" in results[plan.name]:
                write_segments(out, f"{plan.name}_", results[plan.name]["kitti_segments"])
    body = {"data": str(store), "split": options.split, "align": options.align, "sequences": results,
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
    report.write_png(out / f"{name}_top_view.png", pictures.top_view({
        "ground truth": trajectories["ground truth"][:, :3, 3],
        "prediction (aligned)": trajectories["aligned"][:, :3, 3]}, "m", TOP_VIEW_TITLE))


def score_sequence(seq: str, pred_steps: np.ndarray, truth: np.ndarray, snippet: int, delta, align: str = "sim3",
                   segments: bool = False) -> tuple:
    """One sequence's numbers, its per-snippet rows and its trajectories. `truth` holds the N camera-to-world
    ground-truth poses (NaN where unknown: snippets touching one are left out, and the whole-trajectory errors
    are over the frames with a pose). `segments`: also KITTI's segment errors of the aligned trajectory."""
    known = np.isfinite(truth).all(axis=(1, 2))
    gt_steps = trajectory.steps_from_poses(np.where(known[:, None, None], truth, np.eye(4)))
    gt_steps[~(known[1:] & known[:-1])] = np.nan
    ates, scales = te.snippet_ates(pred_steps, gt_steps, snippet)
    keep = np.isfinite(ates)
    if not keep.any():
        raise UsageError(f"sequence {seq}: no {snippet}-frame snippet with ground truth at every frame")
    pred = trajectory.chain_camera_to_world(pred_steps)
    gt = np.linalg.inv(truth[np.argmax(known)]) @ truth  # the first known pose at the origin, as the prediction's
    try:
        whole = trajectory_errors(pred[known], gt[known], align, delta)
    except te.DegenerateTrajectory as exc:  # a prediction that never moves (the zero-motion baseline): no Sim(3) fits it,
        whole = {"unaligned": str(exc), "_aligned": pred[known]}  # while its snippet ATE still scores it
    rows = [{"sequence": seq, "start": i, "frames": min(snippet, len(gt_steps) - i + 1), "ate": float(a),
             "scale": float(s)} for i, (a, s) in enumerate(zip(ates, scales)) if np.isfinite(a)]
    body = {"snippet_ate": {"mean": float(np.mean(ates[keep])), "std": float(np.std(ates[keep])),
                            "count": int(keep.sum())},
            "trajectory": _public(whole)}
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
