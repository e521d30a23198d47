"""`simvodis-data eval pose` (KITTI odometry, monodepth2's snippet ATE, plus APE/RPE of whole sequences) and
`simvodis-data eval trajectory` (evo's APE and RPE between two trajectory files).

Steps are T_{k+1<-k} (pipeline/trajectory.py): the network's centre->next pose of the triplet centred at k, and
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

from simvodis_data import manifests
from simvodis_data.pipeline import trajectory, verify
from simvodis_data.pipeline.errors import InputError, UsageError
from simvodis_data.pipeline.evaluate import report
from simvodis_data.pipeline.evaluate import trajectory_error as te
from simvodis_data.pipeline.evaluate.depth import read_npy

if TYPE_CHECKING:  # the network (and torch) load only when a run is evaluated
    from simvodis_data.pipeline.evaluate.predict import Predictor

DATASET = "kitti-odometry"
SNIPPET_COLUMNS = ["sequence", "start", "frames", "ate", "scale"]


def parse_delta(text: str) -> tuple[float, bool]:
    """`--rpe-delta`: `N` frames (an integer) or `Nm` metres -> (N, in metres?)."""
    match = re.fullmatch(r"\s*(\d+(?:\.\d*)?)\s*(m?)\s*", str(text))
    if not match or float(match.group(1)) <= 0 or (not match.group(2) and not float(match.group(1)).is_integer()):
        raise UsageError(f"--rpe-delta wants N frames (a positive integer) or N metres (e.g. 2m), got {text!r}")
    return float(match.group(1)), bool(match.group(2))


def trajectory_errors(estimate: np.ndarray, reference: np.ndarray, mode: str, delta: tuple[float, bool]) -> dict:
    """APE after alignment and RPE of paired camera-to-world poses, with evo's statistics."""
    if len(estimate) < 3:
        raise UsageError(f"{len(estimate)} paired poses: alignment and APE need at least 3")
    aligned, alignment = te.align(estimate, reference, mode)
    ape = te.ape_translation(aligned, reference)
    pairs = te.rpe_pairs(aligned, *delta)
    if not len(pairs):
        raise UsageError(f"--rpe-delta {delta[0]:g}{'m' if delta[1] else ''} gives no pose pairs on this trajectory")
    rpe = te.rpe_translation(aligned, reference, pairs)
    return {"alignment": alignment, "ape": te.statistics(ape),
            "rpe": {"delta": delta[0], "unit": "m" if delta[1] else "frames", "pairs": len(pairs), **te.statistics(rpe)},
            "_aligned": aligned, "_ape": ape}


def _public(result: dict) -> dict:
    return {k: v for k, v in result.items() if not k.startswith("_")}


# --- eval trajectory ----------------------------------------------------------------------------------------


@dataclass
class TrajectoryOptions:
    format: str | None = None  # tum | kitti (default: from the files)
    align: str = "sim3"
    rpe_delta: str = "1"
    snippet: int | None = None
    max_dt: float = 0.02
    offset: float = 0.0
    out: str | Path | None = None


def read_pair(estimate: Path, groundtruth: Path, fmt: str | None, max_dt: float, offset: float):
    """The two files' poses paired: by timestamp (TUM, one-to-one within max_dt) or by line (KITTI)."""
    formats = {p: trajectory.trajectory_format(p) for p in (estimate, groundtruth)}
    for path, found in formats.items():
        if fmt is not None and found != fmt:
            raise InputError(path, f"a {found.upper()} trajectory, not the --format {fmt} asked for")
    if formats[estimate] != formats[groundtruth]:
        raise InputError(estimate, f"a {formats[estimate].upper()} trajectory, but {groundtruth} is "
                                   f"{formats[groundtruth].upper()}: give two files of one format")
    if formats[estimate] == "kitti":
        est, gt = trajectory.read_kitti(estimate), trajectory.read_kitti(groundtruth)
        if len(est) != len(gt):
            raise InputError(estimate, f"{len(est)} poses, {groundtruth} has {len(gt)}: KITTI files pair poses line by line")
        return "kitti", est, gt, {"estimate": len(est), "groundtruth": len(gt), "matched": len(est)}, np.arange(len(est))
    t_est, est = trajectory.read_tum(estimate)
    t_gt, gt = trajectory.read_tum(groundtruth)
    if max_dt <= 0:
        raise UsageError("--max-dt must be positive")
    pairs = te.associate(t_gt, t_est, max_dt, offset)
    if not len(pairs):
        raise InputError(estimate, f"no timestamp within {max_dt} s of one in {groundtruth} (offset {offset} s)")
    counts = {"estimate": len(est), "groundtruth": len(gt), "matched": len(pairs)}
    return "tum", est[pairs[:, 1]], gt[pairs[:, 0]], counts, t_est[pairs[:, 1]]


def evaluate_trajectory(estimate: str | Path, groundtruth: str | Path, options: TrajectoryOptions) -> dict:
    estimate, groundtruth = Path(estimate).expanduser(), Path(groundtruth).expanduser()
    delta = parse_delta(options.rpe_delta)
    if options.align not in te.ALIGNMENTS:
        raise UsageError(f"--align must be one of {', '.join(te.ALIGNMENTS)}")
    fmt, est, gt, counts, stamps = read_pair(estimate, groundtruth, options.format, options.max_dt, options.offset)
    out = report.prepare(options.out)
    result = trajectory_errors(est, gt, options.align, delta)
    body = {"estimate": str(estimate), "groundtruth": str(groundtruth), "format": fmt, "poses": counts,
            "options": {"max_dt": options.max_dt, "offset": options.offset} if fmt == "tum" else {},
            **_public(result)}
    if options.snippet:
        ates, _ = te.snippet_ates(trajectory.steps_from_poses(est), trajectory.steps_from_poses(gt), options.snippet)
        body["snippet"] = {"frames": options.snippet, "count": len(ates), "mean": float(np.mean(ates)),
                           "std": float(np.std(ates))}
    if out is not None:
        rows = [{"pose": k, "stamp": float(t), "ape": float(e)} for k, (t, e) in enumerate(zip(stamps, result["_ape"]))]
        report.write_csv(out / "per_frame.csv", rows, ["pose", "stamp", "ape"])
        report.write_png(out / "top_view.png", report.top_view({"ground truth": gt[:, :3, 3],
                                                                "estimate (aligned)": result["_aligned"][:, :3, 3]}))
        report.write_json(out / report.METRICS_FILE, body)
    return body


def format_trajectory(body: dict) -> str:
    rows = {"APE (m)": body["ape"], f"RPE (m, {body['rpe']['delta']:g} {body['rpe']['unit']})": body["rpe"]}
    lines = [report.table(rows, list(te.STATS), first=f"{body['alignment']['mode']}")]
    p = body["poses"]
    lines.append(f"poses: {p['estimate']} estimated, {p['groundtruth']} ground truth, {p['matched']} paired"
                 + (f"; scale {body['alignment']['scale']:.4f}" if "scale" in body["alignment"] else ""))
    if "snippet" in body:
        s = body["snippet"]
        lines.append(f"snippet ATE ({s['frames']} frames, {s['count']} snippets): {s['mean']:.4f} +- {s['std']:.4f}")
    return "\n".join(lines)


# --- eval pose ------------------------------------------------------------------------------------------------


@dataclass
class PoseOptions:
    data: str | Path
    sequences: tuple[str, ...] = ("09", "10")
    out: str | Path | None = None
    snippet: int = 5
    rpe_delta: str = "1"
    partial: bool = False
    progress: bool = True


def _sequence_frames(store: Path, seq: str) -> tuple[str, dict[int, int], list[int]]:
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


def evaluate_pose(options: PoseOptions, predictor: Predictor | None = None,
                  predictions: list[str | Path] | None = None) -> dict:
    """Per sequence: snippet ATE (mean, population std), APE after Sim(3) alignment and RPE of the whole
    trajectory; with options.out also per_frame.csv (one row per snippet), trajectory files and top views."""
    started = time.time()
    if (predictor is None) == (not predictions):
        raise UsageError("give one of --run RUN, --checkpoint FILE or --predictions FILE.npy (one per sequence)")
    if predictions and len(predictions) != len(options.sequences):
        raise UsageError(f"{len(predictions)} --predictions files for {len(options.sequences)} sequences: one each, "
                         "in the order of --sequences")
    delta = parse_delta(options.rpe_delta)
    store = Path(options.data).expanduser() / DATASET
    if not (store / "ingest.json").is_file():
        raise InputError(store, "no complete kitti-odometry store here (no ingest.json): ingest it first")
    plans = []
    root = zarr.open_group(str(store / "store.zarr"), mode="r")
    for k, seq in enumerate(options.sequences):  # every input checked before any work
        name, where, listed = _sequence_frames(store, seq)
        n = _steps_found(store, seq, listed, where, options.partial)
        if "pose" not in root[name]:
            raise InputError(store / "store.zarr" / name, "no ground-truth poses (poses/XX.txt was not ingested)")
        given = None
        if predictions:
            given = read_npy(predictions[k], len(listed), f"steps of sequence {seq}'s test list", 3, (4, 4))
            if not np.all(np.isfinite(given)):
                raise InputError(predictions[k], "holds NaN or infinite poses")
        plans.append((seq, name, where, listed, n, given))
    out = report.prepare(options.out)
    results, snippets = {}, []
    for seq, name, where, listed, n, given in plans:
        group = root[name]
        frames = [where[f] for f in listed[:n]] + [where[listed[n - 1] + 1]]
        gt_steps = trajectory.steps_from_poses(verify.read(group, "pose", np.asarray(frames)))
        if given is not None:
            pred_steps = np.asarray(given[:n], np.float64)
        else:
            prev, nxt = predictor.triplet_poses(lambda i: verify.read(group, "rgb", frames[i]), len(frames), options.progress)
            pred_steps = trajectory.steps_from_triplets(prev, nxt)
        results[seq], rows, trajectories = score_sequence(seq, pred_steps, gt_steps, options.snippet, delta)
        results[seq]["steps"] = {"listed": len(listed), "evaluated": n}
        snippets += [{**r, "start": listed[r["start"]]} for r in rows]
        if out is not None:
            trajectory.write_kitti(out / f"{seq}_predicted.txt", trajectories["prediction"])
            trajectory.write_kitti(out / f"{seq}_groundtruth.txt", trajectories["ground truth"])
            report.write_png(out / f"{seq}_top_view.png", report.top_view({
                "ground truth": trajectories["ground truth"][:, :3, 3],
                "prediction (Sim(3) aligned)": trajectories["aligned"][:, :3, 3]}))
    body = {"data": str(store), "sequences": results, "snippet_frames": options.snippet,
            "predictions": predictor.describe() if predictor is not None else {"files": [str(p) for p in predictions]},
            "seconds": round(time.time() - started, 2)}
    if out is not None:
        report.write_csv(out / "per_frame.csv", snippets, SNIPPET_COLUMNS)
        report.write_json(out / report.METRICS_FILE, body)
    return body


def score_sequence(seq: str, pred_steps: np.ndarray, gt_steps: np.ndarray, snippet: int, delta) -> tuple:
    """One sequence's numbers, its per-snippet rows and its chained trajectories."""
    ates, scales = te.snippet_ates(pred_steps, gt_steps, snippet)
    pred, gt = trajectory.chain_camera_to_world(pred_steps), trajectory.chain_camera_to_world(gt_steps)
    whole = trajectory_errors(pred, gt, "sim3", delta)
    rows = [{"sequence": seq, "start": i, "frames": min(snippet, len(gt_steps) - i + 1), "ate": float(a),
             "scale": float(s)} for i, (a, s) in enumerate(zip(ates, scales))]
    body = {"snippet_ate": {"mean": float(np.mean(ates)), "std": float(np.std(ates)), "count": len(ates)},
            "trajectory": _public(whole)}
    return body, rows, {"prediction": pred, "ground truth": gt, "aligned": whole["_aligned"]}


def format_pose(body: dict) -> str:
    rows = {seq: {"ate": r["snippet_ate"]["mean"], "std": r["snippet_ate"]["std"],
                  "ape_rmse": r["trajectory"]["ape"]["rmse"], "rpe_rmse": r["trajectory"]["rpe"]["rmse"]}
            for seq, r in body["sequences"].items()}
    labels = {"ate": f"ATE ({body['snippet_frames']}-frame)", "std": "std", "ape_rmse": "APE rmse (Sim3)",
              "rpe_rmse": "RPE rmse"}
    steps = "; ".join(f"{s}: {r['steps']['evaluated']} of {r['steps']['listed']} steps" for s, r in body["sequences"].items())
    return report.table(rows, list(labels), labels, first="sequence") + f"\n{steps}"
