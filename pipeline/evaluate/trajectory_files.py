"""`simvodis-data eval trajectory`: evo's APE and RPE between two trajectory files (TUM or KITTI format).

The files are read by core/trajectory.py and paired by timestamp (TUM) or by line (KITTI); the errors are
trajectory_error.py's, the KITTI benchmark's segment errors kitti_segments.py's.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...core import trajectory
from ...core.errors import InputError, UsageError
from . import kitti_segments, report
from . import trajectory_error
from .trajectory_error import Metrics


@dataclass
class TrajectoryOptions:
    format: str | None = None  # tum | kitti (default: from the files)
    align: str | None = None  # default sim3, or none with align_origin
    rpe_delta: str = "1"
    snippet: int | None = None
    max_dt: float | None = None  # default: the association's own (trajectory_error.ASSOCIATIONS)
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
        pairs = trajectory_error.associate(t_gt, t_est, max_dt, options.offset)
    else:
        pairs = trajectory_error.associate_nearest(t_gt, t_est, max_dt, options.offset)
    if not len(pairs):
        raise InputError(estimate, f"no timestamp within {max_dt} s of one in {groundtruth} (offset {options.offset} s)")
    counts.update({"in_time_range": len(gt), "matched": len(pairs)})
    return "tum", est[pairs[:, 1]], gt[pairs[:, 0]], counts, t_est[pairs[:, 1]]


def _max_dt(options: TrajectoryOptions) -> float:
    if options.association not in trajectory_error.ASSOCIATIONS:
        raise UsageError(f"--association must be one of {', '.join(trajectory_error.ASSOCIATIONS)}, got {options.association!r}")
    max_dt = trajectory_error.ASSOCIATIONS[options.association] if options.max_dt is None else options.max_dt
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
    """APE and RPE of the two files' paired poses (KITTI files: also the segment errors; with options.snippet
    monodepth2's snippet ATE); with options.out also metrics.json, per_frame.csv and a top view."""
    estimate, groundtruth = Path(estimate).expanduser(), Path(groundtruth).expanduser()
    delta = trajectory_error.parse_delta(options.rpe_delta)
    mode = options.align or ("none" if options.metrics.align_origin else "sim3")
    if mode not in trajectory_error.ALIGNMENTS:
        raise UsageError(f"--align must be one of {', '.join(trajectory_error.ALIGNMENTS)}")
    fmt, est, gt, counts, stamps = read_pair(estimate, groundtruth, options)
    out = report.prepare(options.out)
    result = trajectory_error.trajectory_errors(est, gt, mode, delta, options.metrics)
    association = {"association": options.association, "max_dt": _max_dt(options), "offset": options.offset,
                   "t_start": options.t_start, "t_end": options.t_end}
    body = {"estimate": str(estimate), "groundtruth": str(groundtruth), "format": fmt, "poses": counts,
            "options": association if fmt == "tum" else {}, **trajectory_error.public_part(result)}
    if fmt == "kitti":
        body["kitti_segments"] = kitti_segments.summary(kitti_segments.segments(result["_aligned"], gt), mode)
    if options.snippet:
        ates, _ = trajectory_error.snippet_ates(trajectory.steps_from_poses(est), trajectory.steps_from_poses(gt), options.snippet)
        body["snippet"] = {"frames": options.snippet, "count": len(ates), "mean": float(np.mean(ates)),
                           "std": float(np.std(ates))}
    if out is not None:
        rows = [{"pose": k, "stamp": float(t), "ape": float(e)} for k, (t, e) in enumerate(zip(stamps, result["_ape"]))]
        report.write_csv(out / "per_frame.csv", rows, ["pose", "stamp", "ape"])
        report.write_top_view(out / "top_view.png", {"ground truth": gt, "estimate (aligned)": result["_aligned"]})
        if "kitti_segments" in body:
            kitti_segments.write(out, "", body["kitti_segments"])
        report.write_json(out / report.METRICS_FILE, body)
    return body


def _error_label(part: dict, name: str) -> str:
    unit = f", {part['error_unit']}" if part["error_unit"] else ""
    return f"{name} ({part['relation']}{unit}"


def format_trajectory(body: dict) -> str:
    """The printed summary of `evaluate_trajectory`'s result."""
    ape, rpe = body["ape"], body["rpe"]
    rows = {_error_label(ape, "APE") + ")": ape,
            _error_label(rpe, "RPE") + f"; {rpe['delta']:g} {rpe['unit']}{', all pairs' if rpe['all_pairs'] else ''})": rpe}
    lines = [report.table(rows, list(trajectory_error.STATS), first=_alignment_line(body["alignment"]))]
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


def _alignment_line(alignment: dict) -> str:
    text = alignment["mode"]
    if "poses_aligned" in alignment:
        text += f" ({alignment['poses_aligned']} poses)"
    return text + (" + origin" if "origin" in alignment else "")
