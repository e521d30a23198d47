"""`eval trajectory`: TUM/KITTI files read with every refusal, the TUM benchmark's association, Umeyama, and
APE/RPE equal to evo's (when evo is installed) and to an independent computation on files made here."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import cli
from simvodis_data.core.errors import InputError
from simvodis_data.pipeline.evaluate import kitti_segments as ks
from simvodis_data.pipeline.evaluate import trajectory_error
from simvodis_data.pipeline.evaluate.pose import score_sequence
from simvodis_data.pipeline.evaluate.trajectory_files import Metrics, TrajectoryOptions, evaluate_trajectory
from simvodis_data.pipeline.fixtures.render import indoor_path, outdoor_path
from simvodis_data.core.trajectory import read_kitti, read_tum, write_kitti, write_tum


def _sim3(scale: float, seed: int = 0) -> np.ndarray:
    S = np.eye(4)
    S[:3, :3] = scale * Rotation.from_rotvec(np.random.default_rng(seed).normal(0, 0.8, 3)).as_matrix()
    S[:3, 3] = [3.0, -1.0, 2.0]
    return S


def _perturbed(gt: np.ndarray, scale: float, noise: float, seed: int = 1) -> np.ndarray:
    """The ground truth seen through a known Sim(3) (a monocular estimate's frame and scale), plus noise."""
    rng = np.random.default_rng(seed)
    S = _sim3(scale, seed)
    est = np.array(gt)
    est[:, :3, 3] = (S[:3, :3] @ gt[:, :3, 3].T).T + S[:3, 3] + rng.normal(0, noise, (len(gt), 3))
    est[:, :3, :3] = (S[:3, :3] / scale) @ gt[:, :3, :3] @ Rotation.from_rotvec(rng.normal(0, 0.01, (len(gt), 3))).as_matrix()
    return est


@pytest.fixture(scope="module")
def tum_files(tmp_path_factory):
    """A 30 Hz ground truth and an estimate at the camera's own (jittered) times, offset by a known Sim(3)."""
    d = tmp_path_factory.mktemp("traj")
    t_gt = 1305031102.0 + np.arange(0, 20, 1 / 30)
    gt = indoor_path(t_gt - t_gt[0])
    t_est = t_gt[::3] + np.random.default_rng(3).uniform(-0.004, 0.004, len(t_gt[::3]))
    est = _perturbed(gt[::3], 0.37, 0.01)
    write_tum(d / "gt.txt", t_gt, gt, comment="ground truth")
    write_tum(d / "est.txt", t_est, est)
    return d / "est.txt", d / "gt.txt", gt[::3], est


def _independent_ape_sim3(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Horn/Umeyama written out separately: Sim(3) from the positions' cross-covariance, then the residuals."""
    x, y = est[:, :3, 3], gt[:, :3, 3]
    xc, yc = x - x.mean(0), y - y.mean(0)
    U, D, Vt = np.linalg.svd(yc.T @ xc)
    d = np.sign(np.linalg.det(U @ Vt))
    R = U @ np.diag([1, 1, d]) @ Vt
    s = (D * [1, 1, d]).sum() / (xc ** 2).sum()
    return np.linalg.norm(s * xc @ R.T - yc, axis=1)


def test_sim3_ape_on_files_matches_an_independent_computation(tum_files, tmp_path):
    est_file, gt_file, gt, est = tum_files
    body = evaluate_trajectory(est_file, gt_file, TrajectoryOptions(out=tmp_path))
    assert body["poses"]["matched"] == len(est)  # every estimate pose finds its ground-truth pose
    errors = _independent_ape_sim3(est, gt)
    assert body["ape"]["rmse"] == pytest.approx(np.sqrt(np.mean(errors ** 2)), rel=1e-6)
    assert body["ape"]["max"] == pytest.approx(errors.max(), rel=1e-6)
    assert body["alignment"]["scale"] == pytest.approx(1 / 0.37, rel=0.01)
    # the noise (1 cm a axis in the estimate's units, so sqrt(3) cm / 0.37 in the ground truth's), nothing more
    assert 0.8 < body["ape"]["rmse"] * 0.37 / (0.01 * np.sqrt(3)) < 1.1
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["ape"]["rmse"] == body["ape"]["rmse"] and (tmp_path / "top_view.png").is_file()
    se3 = evaluate_trajectory(est_file, gt_file, TrajectoryOptions(align="se3"))
    assert se3["ape"]["rmse"] > 10 * body["ape"]["rmse"]  # the scale left uncorrected


@pytest.mark.slow
@pytest.mark.parametrize("align", ["sim3", "se3", "scale", "none"])
@pytest.mark.parametrize("delta", ["1", "4", "0.5m"])
def test_numbers_equal_evos(tum_files, align, delta):
    evo = pytest.importorskip("evo")  # noqa: F841  (a test-only dependency)
    from evo.core import metrics, sync
    from evo.tools import file_interface

    est_file, gt_file, _, _ = tum_files
    ref, est = sync.associate_trajectories(file_interface.read_tum_trajectory_file(str(gt_file)),
                                           file_interface.read_tum_trajectory_file(str(est_file)), max_diff=0.02)
    if align != "none":
        est.align(ref, correct_scale=align in ("sim3", "scale"), correct_only_scale=align == "scale")
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    unit = metrics.Unit.meters if delta.endswith("m") else metrics.Unit.frames
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, float(delta.rstrip("m")), unit, all_pairs=False)
    rpe.process_data((ref, est))
    ours = evaluate_trajectory(est_file, gt_file, TrajectoryOptions(align=align, rpe_delta=delta))
    for name, stats in (("ape", ape.get_all_statistics()), ("rpe", rpe.get_all_statistics())):
        for key, value in stats.items():
            assert ours[name][key] == pytest.approx(value, rel=1e-7, abs=1e-12), (name, key)
    assert ours["rpe"]["pairs"] == len(rpe.error)


def test_association_is_the_tum_benchmarks():
    """Greedy one-to-one by smallest difference (evaluate_ate.py), against a direct re-implementation."""
    rng = np.random.default_rng(5)
    a = np.sort(rng.uniform(0, 10, 300))
    b = np.sort(rng.uniform(0, 10, 200))

    def reference(first, second, offset, max_difference):
        candidates = sorted((abs(x - (y + offset)), x, y) for x in first for y in second if abs(x - (y + offset)) < max_difference)
        left_a, left_b, out = set(first), set(second), []
        for _, x, y in candidates:
            if x in left_a and y in left_b:
                left_a.remove(x)
                left_b.remove(y)
                out.append((x, y))
        return sorted(out)

    for offset in (0.0, 0.013):
        pairs = trajectory_error.associate(a, b, 0.02, offset)
        assert [(a[i], b[j]) for i, j in pairs] == reference(list(a), list(b), offset, 0.02)
        assert len(set(pairs[:, 1])) == len(pairs)  # one-to-one


def test_snippet_ate_between_two_files(tmp_path):
    gt = outdoor_path(np.arange(40) * 0.1)
    est = np.array(gt)
    est[:, :3, 3] *= 0.2  # a whole trajectory at another scale: each snippet's own scale absorbs it
    write_kitti(tmp_path / "gt.txt", gt)
    write_kitti(tmp_path / "est.txt", est)
    body = evaluate_trajectory(tmp_path / "est.txt", tmp_path / "gt.txt", TrajectoryOptions(snippet=5))
    assert body["format"] == "kitti" and body["snippet"]["count"] == 39 and body["snippet"]["mean"] < 1e-9
    assert body["ape"]["rmse"] < 1e-9  # Sim(3) alignment undoes the scale


def test_files_round_trip_and_quaternions_are_normalized(tmp_path):
    G = indoor_path(np.arange(5) * 0.3)
    path = write_tum(tmp_path / "t.txt", np.arange(5) + 0.5, G)
    t, poses = read_tum(path)
    np.testing.assert_allclose(poses, G, atol=1e-8)
    lines = path.read_text().splitlines()
    fields = lines[2].split()
    fields[4:] = [f"{float(v) * 1.0005:.9f}" for v in fields[4:]]  # a rounded file: norm 1.0005, normalized
    path.write_text("\n".join(lines[:2] + [" ".join(fields)] + lines[3:]) + "\n")
    np.testing.assert_allclose(read_tum(path)[1][1], G[1], atol=1e-6)
    np.testing.assert_allclose(read_kitti(write_kitti(tmp_path / "k.txt", G)), G, atol=1e-8)


def _damage_tum(tmp_path, edit) -> tuple:
    G = indoor_path(np.arange(6) * 0.3)
    path = write_tum(tmp_path / "est.txt", np.arange(6) * 0.1 + 7, G)
    write_tum(tmp_path / "gt.txt", np.arange(6) * 0.1 + 7, G)
    lines = path.read_text().splitlines()
    lines[3] = edit(lines[3], lines[2])
    path.write_text("\n".join(lines) + "\n")
    return path, tmp_path / "gt.txt"


BAD_TUM = [
    (lambda line, prev: " ".join(line.split()[:7]), "est.txt:4", "expected 8 numbers"),
    (lambda line, prev: line + " 0.5", "est.txt:4", "found 9"),
    (lambda line, prev: " ".join(line.split()[:4] + ["0.5", "0.5", "0.5", "0.6"]), "est.txt:4", "not a rotation"),
    (lambda line, prev: " ".join(line.split()[:3] + ["abc"] + line.split()[4:]), "est.txt:4", "not a number"),
]


@pytest.mark.parametrize("edit,where,what", BAD_TUM)
def test_bad_tum_files_are_refused_by_line(tmp_path, edit, where, what):
    est, gt = _damage_tum(tmp_path, edit)
    res = cli("eval", "trajectory", est, gt, "--out", tmp_path / "out")
    assert res.exit_code == 2, res.output
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and where in err[0] and what in err[0], res.stderr
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_repeated_and_unsorted_tum_lines_are_read_as_the_tum_tools_read_them(tmp_path):
    """A repeated timestamp keeps the later line (associate.py's dict), with one warning line naming the count and
    the first repeat; an unsorted file is sorted. fr2/desk's groundtruth.txt repeats a stamp as line 4 here does."""
    G = indoor_path(np.arange(6) * 0.3)
    path = write_tum(tmp_path / "gt.txt", np.arange(6) * 0.1 + 7, G)
    lines = path.read_text().splitlines()  # no comment line: pose k is line k + 1
    moved = lines[3].split()
    moved[1] = "9.5"  # the later of two lines stamped 7.3 (line 6 below), not the pose of line 4
    lines = lines[:4] + [lines[5], " ".join(moved), lines[2]]  # 7.0 7.1 7.2 7.3 | 7.5 7.3' 7.2
    path.write_text("\n".join(lines) + "\n")
    est = write_tum(tmp_path / "est.txt", [7.0, 7.1, 7.2, 7.3, 7.5], G[[0, 1, 2, 3, 5]])
    res = cli("eval", "trajectory", est, path, "--out", tmp_path / "out")
    assert res.exit_code == 0, res.output
    assert res.stderr.splitlines() == [f"warning: {path}:6: 2 lines repeat an earlier timestamp (first 7.300000): "
                                       "the later line of each is kept, as the TUM tools read them"], res.stderr
    t, poses = read_tum(path)
    np.testing.assert_allclose(t, [7.0, 7.1, 7.2, 7.3, 7.5])
    assert poses[3][0, 3] == 9.5 and poses[4][0, 3] == pytest.approx(G[5][0, 3])
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["poses"]["matched"] == 5


def test_a_kitti_line_whose_3x3_part_is_not_a_rotation(tmp_path):
    """R = 0 once gave a 62-line LinAlgError; a reflection (det -1) or a skew beyond 1e-3 changed the metric."""
    G = outdoor_path(np.arange(6) * 0.1)
    write_kitti(tmp_path / "gt.txt", G)
    for what, R in (("zero", np.zeros((3, 3))), ("reflection", np.diag([1.0, 1.0, -1.0])),
                    ("skewed", np.eye(3) + np.diag([2e-3, 0, 0]))):
        est = np.array(G)
        est[3, :3, :3] = R
        write_kitti(tmp_path / "est.txt", est)
        res = cli("eval", "trajectory", tmp_path / "est.txt", tmp_path / "gt.txt", "--out", tmp_path / what)
        assert res.exit_code == 2, (what, res.output)
        err = res.stderr.strip().splitlines()
        assert len(err) == 1 and "est.txt:4: the 3x3 part is not a rotation" in err[0], (what, res.stderr)
        assert not (tmp_path / what / "metrics.json").exists()
    est = np.array(G)
    est[3, :3, :3] = np.eye(3) + np.diag([4e-4, 0, 0])  # 9-digit rounding of a real file is far smaller: read
    np.testing.assert_allclose(read_kitti(write_kitti(tmp_path / "est.txt", est))[3], est[3], atol=1e-9)


def test_no_timestamp_within_max_dt(tmp_path):
    G = indoor_path(np.arange(6) * 0.3)
    write_tum(tmp_path / "est.txt", np.arange(6) * 0.1 + 100, G)
    write_tum(tmp_path / "gt.txt", np.arange(6) * 0.1 + 7, G)
    res = cli("eval", "trajectory", tmp_path / "est.txt", tmp_path / "gt.txt", "--out", tmp_path / "out")
    assert res.exit_code == 2 and "est.txt: no timestamp within 0.02 s" in res.stderr
    assert not (tmp_path / "out" / "metrics.json").exists()
    res = cli("eval", "trajectory", tmp_path / "est.txt", tmp_path / "gt.txt", "--offset", "-93")
    assert res.exit_code == 0, res.output  # the offset moves the estimate onto the ground truth's clock


def test_a_kitti_line_of_11_numbers(tmp_path):
    G = outdoor_path(np.arange(6) * 0.1)
    write_kitti(tmp_path / "gt.txt", G)
    lines = write_kitti(tmp_path / "est.txt", G).read_text().splitlines()
    lines[4] = " ".join(lines[4].split()[:11])
    (tmp_path / "est.txt").write_text("\n".join(lines) + "\n")
    res = cli("eval", "trajectory", tmp_path / "est.txt", tmp_path / "gt.txt", "--format", "kitti")
    assert res.exit_code == 2 and "est.txt:5: expected 12 numbers" in res.stderr and "found 11" in res.stderr


def test_mixed_formats_and_lengths_are_refused(tmp_path):
    G = outdoor_path(np.arange(6) * 0.1)
    write_kitti(tmp_path / "gt.txt", G)
    write_kitti(tmp_path / "short.txt", G[:5])
    write_tum(tmp_path / "tum.txt", np.arange(6) * 0.1, G)
    with pytest.raises(InputError, match="short.txt: 5 poses"):
        evaluate_trajectory(tmp_path / "short.txt", tmp_path / "gt.txt", TrajectoryOptions())
    with pytest.raises(InputError, match="tum.txt: a TUM trajectory, but"):
        evaluate_trajectory(tmp_path / "tum.txt", tmp_path / "gt.txt", TrajectoryOptions())


# --- evo's numbers for evo's options (evo itself, on evo's own test data in tests/data/real) ------------------


def _evo():
    pytest.importorskip("evo")  # a test extra
    from evo.core import metrics, sync
    from evo.tools import file_interface
    return metrics, sync, file_interface


RELATIONS = {"trans": "translation_part", "rot": "rotation_part", "full": "full_transformation",
             "angle_deg": "rotation_angle_deg", "angle_rad": "rotation_angle_rad", "point_distance": "point_distance"}
DELTA_UNITS = {"": "frames", "m": "meters", "deg": "degrees", "rad": "radians"}


def _assert_stats(ours: dict, theirs: dict, rel: float = 1e-9) -> None:
    for key, value in theirs.items():
        assert ours[key] == pytest.approx(value, rel=rel, abs=1e-15), (key, ours[key], value)


@pytest.fixture(scope="module")
def kitti00(real_samples, tmp_path_factory):
    """ORB-SLAM2 (stereo) on KITTI 00 and the ground truth as evo's tests have them (9-digit rotations), their
    first 1,000 lines (evo's per-pose loops take seconds on all 4,541)."""
    out = tmp_path_factory.mktemp("kitti00")
    for name, path in (("est.txt", real_samples / "evo" / "KITTI_00_ORB.txt"),
                       ("gt.txt", real_samples / "kitti_odometry" / "00.txt")):
        (out / name).write_bytes(b"".join(path.read_bytes().splitlines(keepends=True)[:1000]))
    return out / "est.txt", out / "gt.txt"


@pytest.mark.slow
@pytest.mark.parametrize("relation", list(RELATIONS))
def test_every_pose_relation_equals_evos_on_kitti_00(kitti00, relation):
    """APE and RPE (not aligned, as evo's default) for each relation, to 1e-9: with np.linalg.inv instead of
    evo's transpose, RPE's min and median are 1e-4 apart on these not-quite-orthonormal rotations."""
    metrics, _, file_interface = _evo()
    est_file, gt_file = kitti00
    ref, est = file_interface.read_kitti_poses_file(str(gt_file)), file_interface.read_kitti_poses_file(str(est_file))
    pose_relation = metrics.PoseRelation[RELATIONS[relation]]
    ape, rpe = metrics.APE(pose_relation), metrics.RPE(pose_relation, 1, metrics.Unit.frames)
    ape.process_data((ref, est))
    rpe.process_data((ref, est))
    ours = evaluate_trajectory(est_file, gt_file, TrajectoryOptions(align="none", metrics=Metrics(relation=relation)))
    _assert_stats(ours["ape"], ape.get_all_statistics())
    _assert_stats(ours["rpe"], rpe.get_all_statistics())
    assert ours["rpe"]["pairs"] == len(rpe.error) == 999


@pytest.mark.slow
def test_se3_inverse_is_evos_transpose(kitti00):
    metrics, _, file_interface = _evo()
    from evo.core import lie_algebra

    poses = read_kitti(kitti00[1])[::500]
    ours = trajectory_error.se3_inverse(poses)
    np.testing.assert_allclose(ours, [lie_algebra.se3_inverse(p) for p in poses], rtol=0, atol=1e-12)
    assert np.abs(ours - np.linalg.inv(poses)).max() > 1e-6  # not the same thing here (5e-5 m)


@pytest.mark.slow
@pytest.mark.parametrize("delta,all_pairs,tol", [("1", False, 0.1), ("7", True, 0.1), ("0.5m", False, 0.1),
                                                  ("0.5m", True, 0.1), ("0.5m", True, 0.02), ("10deg", False, 0.1),
                                                  ("10deg", True, 0.3), ("0.2rad", False, 0.1), ("0.2rad", True, 0.1)])
def test_rpe_deltas_and_all_pairs_equal_evos(tum_files, delta, all_pairs, tol):
    metrics, sync, file_interface = _evo()
    est_file, gt_file, _, _ = tum_files
    ref, est = sync.associate_trajectories(file_interface.read_tum_trajectory_file(str(gt_file)),
                                           file_interface.read_tum_trajectory_file(str(est_file)), max_diff=0.01)
    value, suffix = float(delta.rstrip("mdegrad")), delta.lstrip("0123456789.")
    est.align(ref, correct_scale=True)
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, value, metrics.Unit[DELTA_UNITS[suffix]],
                      rel_delta_tol=tol, all_pairs=all_pairs)
    rpe.process_data((ref, est))
    ours = evaluate_trajectory(est_file, gt_file, TrajectoryOptions(
        rpe_delta=delta, association="evo", metrics=Metrics(all_pairs=all_pairs, delta_tol=tol)))
    assert ours["rpe"]["pairs"] == len(rpe.error) and ours["rpe"]["unit"] == {"": "frames"}.get(suffix, suffix)
    _assert_stats(ours["rpe"], rpe.get_all_statistics())


@pytest.mark.slow
@pytest.mark.parametrize("align,n,origin", [("se3", 40, False), ("sim3", 25, False), ("scale", None, True),
                                            ("none", None, True), ("scale", 30, False)])
def test_alignment_options_equal_evos(tum_files, align, n, origin):
    """--n-to-align (evo's --n_to_align) and --align-origin (its --align_origin), through evo's own ape()."""
    _, sync, file_interface = _evo()
    from evo.core.metrics import PoseRelation
    from evo.main_ape import ape
    from evo.main_rpe import rpe

    est_file, gt_file, _, _ = tum_files
    flags = dict(align=align in ("se3", "sim3"), correct_scale=align in ("sim3", "scale"),
                 n_to_align=-1 if n is None else n, align_origin=origin)
    results = []
    for run in (ape, rpe):
        ref, est = sync.associate_trajectories(file_interface.read_tum_trajectory_file(str(gt_file)),
                                               file_interface.read_tum_trajectory_file(str(est_file)), max_diff=0.01)
        extra = {"delta": 1, "delta_unit": __import__("evo.core.metrics").core.metrics.Unit.frames} if run is rpe else {}
        results.append(run(ref, est, PoseRelation.translation_part, **flags, **extra).stats)
    ours = evaluate_trajectory(est_file, gt_file, TrajectoryOptions(
        align=align, association="evo", metrics=Metrics(n_to_align=n, align_origin=origin)))
    _assert_stats(ours["ape"], results[0])
    _assert_stats(ours["rpe"], results[1])


@pytest.mark.slow
def test_time_range_and_offset_equal_evos(tum_files):
    """evo cuts the reference to [t_start, t_end] before associating; the offset moves the estimate's clock."""
    metrics, sync, file_interface = _evo()
    est_file, gt_file, _, _ = tum_files
    t_start, t_end, offset = 1305031104.5, 1305031117.25, 0.004
    ref = file_interface.read_tum_trajectory_file(str(gt_file))
    ref.reduce_to_time_range(t_start, t_end)
    ref, est = sync.associate_trajectories(ref, file_interface.read_tum_trajectory_file(str(est_file)),
                                           max_diff=0.01, offset_2=offset)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    ours = evaluate_trajectory(est_file, gt_file, TrajectoryOptions(
        align="none", association="evo", offset=offset, t_start=t_start, t_end=t_end))
    assert ours["poses"]["matched"] == len(ape.error) < ours["poses"]["estimate"] - 40
    _assert_stats(ours["ape"], ape.get_all_statistics())
    with pytest.raises(InputError, match="gt.txt: no pose stamped between"):
        evaluate_trajectory(est_file, gt_file, TrajectoryOptions(t_start=1305031110.001, t_end=1305031110.02))


@pytest.mark.slow
@pytest.mark.parametrize("names", [("evo/freiburg1_xyz-rgbdslam.txt", "tum/freiburg1_xyz-groundtruth.txt"),
                                   ("evo/freiburg1_xyz-ORB_kf_mono.txt", "tum/freiburg1_xyz-groundtruth.txt"),
                                   ("tum/freiburg1_xyz-groundtruth.txt", "evo/freiburg1_xyz-rgbdslam.txt")])
@pytest.mark.parametrize("offset", [0.0, 0.0137])
def test_evo_association_gives_evos_pairs(real_samples, names, offset):
    """evo's nearest-stamp association from the shorter file (either one), with and without an offset."""
    _, sync, file_interface = _evo()
    est_file, gt_file = real_samples / names[0], real_samples / names[1]
    ref, est = sync.associate_trajectories(file_interface.read_tum_trajectory_file(str(gt_file)),
                                           file_interface.read_tum_trajectory_file(str(est_file)), max_diff=0.01,
                                           offset_2=offset)
    t_gt, _ = read_tum(gt_file)
    t_est, _ = read_tum(est_file)
    pairs = trajectory_error.associate_nearest(t_gt, t_est, 0.01, offset)
    np.testing.assert_array_equal(t_gt[pairs[:, 0]], ref.timestamps)
    np.testing.assert_array_equal(t_est[pairs[:, 1]], est.timestamps)


@pytest.mark.slow
def test_evos_default_command_line(real_samples, tmp_path):
    """`evo_ape tum GT EST` and `evo_rpe tum GT EST` as a user types them, against --association evo --align none."""
    _, _, file_interface = _evo()
    import shutil
    import subprocess

    est_file, gt_file = real_samples / "evo" / "freiburg1_xyz-ORB_kf_mono.txt", real_samples / "tum" / "freiburg1_xyz-groundtruth.txt"
    theirs = {}
    for tool in ("evo_ape", "evo_rpe"):
        exe = shutil.which(tool)
        if exe is None:
            pytest.skip(f"{tool} is not on PATH")
        zip_path = tmp_path / f"{tool}.zip"
        subprocess.run([exe, "tum", str(gt_file), str(est_file), "--save_results", str(zip_path), "--no_warnings",
                        "--silent"], check=True, timeout=120, cwd=tmp_path, env={**__import__("os").environ,
                                                                                  "HOME": str(tmp_path)})
        theirs[tool] = file_interface.load_res_file(str(zip_path))
    ours = evaluate_trajectory(est_file, gt_file, TrajectoryOptions(association="evo", align="none"))
    _assert_stats(ours["ape"], theirs["evo_ape"].stats)
    _assert_stats(ours["rpe"], theirs["evo_rpe"].stats)
    assert ours["poses"]["matched"] == len(theirs["evo_ape"].np_arrays["error_array"])
    tum = evaluate_trajectory(est_file, gt_file, TrajectoryOptions(align="none"))
    assert tum["options"]["max_dt"] == 0.02 and ours["options"]["max_dt"] == 0.01


def test_help_says_the_defaults_and_where_evo_differs():
    res = cli("eval", "trajectory", "--help")
    text = " ".join(res.output.replace("│", " ").split())
    for said in ("tum (default: the TUM benchmark's one-to-one association", "default 0.02 with --association tum",
                 "0.01 with evo", "Default sim3", "where evo aligns nothing"):
        assert said in text, said


def test_bad_metric_options_are_one_line(tum_files, tmp_path):
    est_file, gt_file, _, _ = tum_files
    for args, what in ((["--pose-relation", "trans_part"], "--pose-relation must be one of"),
                       (["--rpe-delta", "5parsecs"], "--rpe-delta wants"), (["--rpe-delta", "200deg"], "within [0, 180]"),
                       (["--association", "nearest"], "--association must be"),
                       (["--align", "sim3", "--align-origin"], "--align-origin replaces"),
                       (["--n-to-align", "2"], "--n-to-align must be between 3"),
                       (["--t-start", "5", "--t-end", "4"], "is after --t-end")):
        res = cli("eval", "trajectory", est_file, gt_file, *args, "--out", tmp_path)
        assert res.exit_code == 2 and what in res.stderr and len(res.stderr.strip().splitlines()) == 1, (args, res.output)
        assert not (tmp_path / "metrics.json").exists()


# --- the KITTI odometry benchmark's segment errors ------------------------------------------------------------


def devkit_port(poses_gt: np.ndarray, poses_result: np.ndarray, real=np.float64) -> list[tuple]:
    """evaluate_odometry.cpp's calcSequenceErrors, line by line; `real` = np.float32 keeps its `float`s as such
    (trajectoryDistances' dist, the lengths, rotationError's a b c d, the errors struct)."""
    lengths = [real(v) for v in (100, 200, 300, 400, 500, 600, 700, 800)]
    dist = [real(0)]
    for i in range(1, len(poses_gt)):
        P1, P2 = poses_gt[i - 1], poses_gt[i]
        dx, dy, dz = P1[0, 3] - P2[0, 3], P1[1, 3] - P2[1, 3], P1[2, 3] - P2[2, 3]
        dist.append(real(float(dist[i - 1]) + np.sqrt(dx * dx + dy * dy + dz * dz)))

    def last_frame_from_segment_length(first_frame, length):
        for i in range(first_frame, len(dist)):
            if dist[i] > real(dist[first_frame] + length):
                return i
        return -1

    err = []
    for first_frame in range(0, len(poses_gt), 10):
        for length in lengths:
            last_frame = last_frame_from_segment_length(first_frame, length)
            if last_frame == -1:
                continue
            pose_delta_gt = np.linalg.inv(poses_gt[first_frame]) @ poses_gt[last_frame]
            pose_delta_result = np.linalg.inv(poses_result[first_frame]) @ poses_result[last_frame]
            pose_error = np.linalg.inv(pose_delta_result) @ pose_delta_gt
            a, b, c = real(pose_error[0, 0]), real(pose_error[1, 1]), real(pose_error[2, 2])
            d = real(0.5 * (float(a + b + c) - 1.0))
            r_err = real(np.arccos(max(min(d, real(1.0)), real(-1.0))))
            t_err = real(np.sqrt(pose_error[0, 3] ** 2 + pose_error[1, 3] ** 2 + pose_error[2, 3] ** 2))
            num_frames = real(last_frame - first_frame + 1)
            speed = real(length / (0.1 * num_frames))
            err.append((first_frame, last_frame, float(length), float(r_err / length), float(t_err / length), float(speed)))
    return err


@pytest.mark.slow
def test_segment_errors_equal_a_port_of_the_devkit(kitti00):
    est, gt = read_kitti(kitti00[0]), read_kitti(kitti00[1])
    seg = ks.segments(est, gt)
    ours = list(zip(seg.first, seg.last, seg.length, seg.r_err, seg.t_err, seg.speed))
    port = devkit_port(gt, est)
    assert [o[:3] for o in ours] == [p[:3] for p in port] and len(port) == 319
    np.testing.assert_allclose(np.array(ours)[:, 3:], np.array(port)[:, 3:], rtol=1e-12, atol=1e-15)
    # The devkit's own 32-bit floats: the same segments; acos of a float near 1 resolves ~3e-4 rad, so single
    # segments' rotation errors move by up to 0.6 %, their mean by 1e-4 relative (docs/EVAL.md)
    single = np.array(devkit_port(gt, est, np.float32))
    assert [o[:3] for o in ours] == [tuple(p[:3]) for p in single.tolist()]
    np.testing.assert_allclose(np.array(ours)[:, 4:], single[:, 4:], rtol=1e-6)
    assert seg.t_err.mean() == pytest.approx(single[:, 4].mean(), rel=1e-6)
    assert seg.r_err.mean() == pytest.approx(single[:, 3].mean(), rel=3e-4)


def _closed_form_pair(frames: int = 1001, eps: float = 0.01, omega: float = 1e-4):
    """Ground truth 1 m a frame along y; the estimate's path (1 + eps) as long and its camera turning omega a frame
    about y. A segment of length L ends L + 1 frames on (the devkit's 'more than L'), so its translation error is
    eps (L + 1) / L and its rotation error omega (L + 1) / L, exactly."""
    gt = np.tile(np.eye(4), (frames, 1, 1))
    gt[:, 1, 3] = np.arange(frames)
    est = np.array(gt)
    est[:, :3, :3] = Rotation.from_rotvec(np.outer(np.arange(frames) * omega, [0, 1, 0])).as_matrix()
    est[:, :3, 3] *= 1 + eps
    return est, gt, eps, omega


def test_segment_errors_of_a_hand_made_trajectory_in_closed_form():
    est, gt, eps, omega = _closed_form_pair()
    body = ks.summary(ks.segments(est, gt), "none")
    counts = {L: len(range(0, 1000 - L, 10)) for L in range(100, 801, 100)}  # starts f with f + L + 1 <= 1000
    for row in body["lengths"]:
        L = row["length_m"]
        assert row["segments"] == counts[L]
        assert row["t_err_percent"] == pytest.approx(100 * eps * (L + 1) / L, rel=1e-9)
        assert row["r_err_deg_per_100m"] == pytest.approx(np.degrees(omega) * 100 * (L + 1) / L, rel=1e-7)
    total = sum(counts.values())
    assert body["segments"] == total
    assert body["t_err_percent"] == pytest.approx(sum(n * 100 * eps * (L + 1) / L for L, n in counts.items()) / total)
    speeds = {L: L / (0.1 * (L + 2)) for L in counts}  # m/s: frames L + 2 at 10 Hz
    bin_10 = [r for r in body["speeds"] if r["speed_kmh"] == pytest.approx(36.0)][0]
    assert bin_10["segments"] == sum(n for L, n in counts.items() if abs(speeds[L] - 10) < 2)


def test_eval_pose_scores_segments_after_its_alignment():
    """eval pose's path (score_sequence): the closed form unaligned; a monocular estimate at half scale is wrong
    by 50 % unaligned and right after sim3."""
    est, gt, eps, _ = _closed_form_pair(omega=0.0)
    steps = lambda poses: np.linalg.inv(poses[1:]) @ poses[:-1]
    body, _, _ = score_sequence("00", steps(est), gt, 5, (1.0, "frames"), "none", segments=True)
    assert body["kitti_segments"]["lengths"][0]["t_err_percent"] == pytest.approx(100 * eps * 101 / 100, rel=1e-9)
    gt[:, 0, 3] = 5 * np.sin(np.arange(len(gt)) / 50)  # a path in a plane: Sim(3) alignment needs one
    half = np.array(gt)
    half[:, :3, 3] *= 0.5
    unaligned, _, _ = score_sequence("00", steps(half), gt, 5, (1.0, "frames"), "none", segments=True)
    aligned, _, _ = score_sequence("00", steps(half), gt, 5, (1.0, "frames"), "sim3", segments=True)
    assert 45 < unaligned["kitti_segments"]["t_err_percent"] < 55  # half of each displacement
    assert aligned["kitti_segments"]["t_err_percent"] < 1e-9 and aligned["kitti_segments"]["alignment"] == "sim3"


@pytest.mark.slow
def test_orb_slam2_on_kitti_00_gives_the_published_figures(real_samples, tmp_path):
    """KITTI's leaderboard: ORB-SLAM2 (stereo) 0.70 % and 0.25 deg/100 m on 00, here on evo's copy of its output."""
    est, gt = real_samples / "evo" / "KITTI_00_ORB.txt", real_samples / "kitti_odometry" / "00.txt"
    res = cli("eval", "trajectory", est, gt, "--align", "none", "--out", tmp_path)
    assert res.exit_code == 0, res.output
    assert "t_err 0.70 %, r_err 0.25 deg/100 m" in res.stdout
    body = json.loads((tmp_path / "metrics.json").read_text())["kitti_segments"]
    assert round(body["t_err_percent"], 2) == 0.70 and round(body["r_err_deg_per_100m"], 2) == 0.25
    rows = (tmp_path / "kitti_lengths.csv").read_text().splitlines()
    assert rows[0] == "length_m,segments,t_err_percent,r_err_deg_per_100m" and len(rows) == 9
    assert (tmp_path / "error_vs_length.png").stat().st_size > 1000 and (tmp_path / "error_vs_speed.png").is_file()
    res = cli("eval", "trajectory", est, gt)  # sim3 by default: said, with where the devkit's numbers are
    assert "after sim3 alignment (the devkit aligns nothing: --align none for its numbers)" in res.stdout


@pytest.mark.parametrize("scale", [1e160, 1e-160])
def test_sim3_of_the_ground_truth_scaled_far_out_of_range_is_exact(scale, tmp_path):
    """Sums of squares of positions near 1e160 overflow (and near 1e-160 vanish): the fit runs in scaled frames."""
    stamps = np.arange(40) / 10.0
    gt = indoor_path(stamps)
    est = gt.copy()
    est[:, :3, 3] *= scale
    write_tum(tmp_path / "gt.txt", stamps, gt)
    write_tum(tmp_path / "est.txt", stamps, est)
    with np.errstate(all="raise"):  # no overflow warning either
        body = evaluate_trajectory(tmp_path / "est.txt", tmp_path / "gt.txt", TrajectoryOptions(align="sim3"))
    assert body["ape"]["rmse"] < 1e-6 and body["alignment"]["scale"] == pytest.approx(1 / scale, rel=1e-6)
