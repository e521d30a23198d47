"""Each trajectory metric on the 4,541-pose KITTI 00 files (ORB-SLAM2 stereo against the ground truth, evo's own
test data in tests/data/real), this project's against evo's, in the same run; and the KITTI segment metric
(evo has none) against a line-by-line Python port of the devkit loop. The segment metric must stay under 1 s.

    python benchmarks/trajectory.py [--repeats 3]

Every timing is the fastest of --repeats calls on poses already read (reading is timed on its own line).
Each pair's numbers are also compared, so a fast wrong answer shows.
"""
from __future__ import annotations

import argparse
import copy
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from simvodis_data.core import trajectory  # noqa: E402
from simvodis_data.pipeline.evaluate import kitti_segments as ks  # noqa: E402
from simvodis_data.pipeline.evaluate import trajectory_error  # noqa: E402

EST = ROOT / "tests/data/real/evo/KITTI_00_ORB.txt"
GT = ROOT / "tests/data/real/kitti_odometry/00.txt"
SEGMENT_LIMIT_S = 1.0


def best(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def rows(repeats: int):
    from evo.core import metrics
    from evo.tools import file_interface

    P, Q = trajectory.read_kitti(EST), trajectory.read_kitti(GT)
    ref, est = file_interface.read_kitti_poses_file(str(GT)), file_interface.read_kitti_poses_file(str(EST))
    yield ("read both files", lambda: (trajectory.read_kitti(EST), trajectory.read_kitti(GT)),
           lambda: (file_interface.read_kitti_poses_file(str(GT)), file_interface.read_kitti_poses_file(str(EST))),
           None)

    def evo_aligned():
        e = copy.deepcopy(est)
        e.align(ref, correct_scale=True)
        return e

    yield ("Sim(3) alignment", lambda: trajectory_error.align(P, Q, "sim3")[0][:, :3, 3], lambda: evo_aligned().positions_xyz,
           lambda a, b: np.abs(a - b).max())
    for relation, name in (("trans", "translation_part"), ("angle_deg", "rotation_angle_deg"),
                           ("full", "full_transformation")):
        def evo_ape(name=name):
            m = metrics.APE(metrics.PoseRelation[name])
            m.process_data((ref, est))
            return m.get_statistic(metrics.StatisticsType.rmse)
        yield (f"APE {relation}", lambda r=relation: trajectory_error.statistics(trajectory_error.ape_errors(P, Q, r))["rmse"], evo_ape, _rel)
    for relation, name, delta, unit, all_pairs in (("trans", "translation_part", 1, "frames", False),
                                                   ("angle_deg", "rotation_angle_deg", 1, "frames", False),
                                                   ("trans", "translation_part", 100, "m", False),
                                                   ("trans", "translation_part", 100, "m", True),
                                                   ("trans", "translation_part", 10, "deg", False)):
        def evo_rpe(name=name, delta=delta, unit=unit, all_pairs=all_pairs):
            evo_unit = {"frames": metrics.Unit.frames, "m": metrics.Unit.meters, "deg": metrics.Unit.degrees}[unit]
            m = metrics.RPE(metrics.PoseRelation[name], delta, evo_unit, all_pairs=all_pairs)
            m.process_data((ref, est))
            return m.get_statistic(metrics.StatisticsType.rmse)

        def ours(relation=relation, delta=delta, unit=unit, all_pairs=all_pairs):
            pairs = trajectory_error.rpe_pairs(P, delta, unit, all_pairs)
            return trajectory_error.statistics(trajectory_error.rpe_errors(P, Q, pairs, relation))["rmse"]
        label = f"RPE {relation}, {delta} {unit}" + (", all pairs" if all_pairs else "")
        yield label, ours, evo_rpe, _rel

    from simvodis_data.pipeline.evaluate.trajectory_files import TrajectoryOptions, evaluate_trajectory

    def evo_whole():
        r, e = file_interface.read_kitti_poses_file(str(GT)), file_interface.read_kitti_poses_file(str(EST))
        e.align(r, correct_scale=True)
        out = []
        for m in (metrics.APE(metrics.PoseRelation.translation_part), metrics.RPE(metrics.PoseRelation.translation_part)):
            m.process_data((r, e))
            out.append(m.get_statistic(metrics.StatisticsType.rmse))
        return out[1]
    yield ("whole eval trajectory (read, Sim(3), APE, RPE; ours also the segments)",
           lambda: evaluate_trajectory(EST, GT, TrajectoryOptions())["rpe"]["rmse"], evo_whole, _rel)

    from test_eval_trajectory import devkit_port

    def ours_segments():
        return ks.summary(ks.segments(P, Q), "none")["t_err_percent"]

    def port_segments():
        return float(np.mean([e[4] for e in devkit_port(Q, P)]) * 100)
    yield "KITTI segments (vs the devkit port, not evo)", ours_segments, port_segments, _rel


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"{len(trajectory.read_kitti(GT))} poses; fastest of {args.repeats}; cpu count {os.cpu_count()}")
    print(f"| metric | ours (s) | evo (s) | evo / ours | difference |")
    print("| --- | --- | --- | --- | --- |")
    for label, ours, theirs, compare in rows(args.repeats):
        t_ours, a = best(ours, args.repeats)
        t_theirs, b = best(theirs, 1 if "all pairs" in label or "port" in label else args.repeats)
        diff = "-" if compare is None else f"{compare(a, b):.1e}"
        print(f"| {label} | {t_ours:.4f} | {t_theirs:.4f} | {t_theirs / t_ours:.0f}x | {diff} |", flush=True)
        if label.startswith("KITTI segments") and t_ours > SEGMENT_LIMIT_S:
            raise SystemExit(f"the segment metric took {t_ours:.3f} s, over its {SEGMENT_LIMIT_S} s limit")


if __name__ == "__main__":
    main()
