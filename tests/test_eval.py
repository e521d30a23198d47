"""Evaluation on generated stores: the Eigen ground truth, perfect predictors on every split, the pose pairing,
the refusals, and the end to end table (ingest, two tiny runs, `eval table`) through the CLI."""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr

from simvodis_data.adapters import kitti
from simvodis_data.adapters.images import read_uint16
from simvodis_data.adapters.tum import associate, read_list
from conftest import cli
from simvodis_data.core.errors import InputError
from simvodis_data.pipeline.evaluate.depth import DepthOptions, evaluate_depth
from simvodis_data.pipeline.evaluate.pose import PoseOptions, evaluate_pose
from simvodis_data.pipeline.fixtures import kitti as gen
from simvodis_data.pipeline.fixtures.make3d import write_make3d
from simvodis_data.pipeline.fixtures.nyu import labeled_frames, write_nyu_labeled
from simvodis_data.pipeline.fixtures.render import outdoor_path
from simvodis_data.pipeline.fixtures.sevenscenes import write_7scenes
from simvodis_data.pipeline.fixtures.tum import write_tum
from simvodis_data.core.trajectory import steps_from_poses

ZHOU, TEST = "2011_09_26_drive_0001_sync", "2011_09_26_drive_0002_sync"  # an Eigen-Zhou drive, an Eigen test drive
KITTI_SIZE, KITTI_FRAMES = (248, 75), 16
MAKE3D_SIZE = (426, 568)  # a quarter of Make3D's 1704x2272
SIZE = "160x48"
SCALE = 3.0  # perfect predictors are off by this constant: median scaling must undo it


def _ingest(dataset, path, out, *extra):
    # Stores for evaluation only: a few frames each, too few for a triplet.
    res = cli("ingest", dataset, path, "--out", out, "--size", SIZE, "--scheduler", "threads", "--quiet",
              "--allow-no-triplets", *extra)
    assert res.exit_code == 0, res.output


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("raw")
    return {"kitti": gen.write_kitti_raw(root / "kitti", drives=(ZHOU, TEST), frames=KITTI_FRAMES, size=KITTI_SIZE,
                                         cameras=(2,), annotated=True),
            "make3d": write_make3d(root / "make3d", test=3, image_size=MAKE3D_SIZE),
            "tum": write_tum(root / "tum", frames=10, freiburg=3, name="test"),
            "tum_train": write_tum(root / "tum_train", frames=14, freiburg=3, name="train", seed=1),
            "7scenes": write_7scenes(root / "7scenes", frames=8),
            "odometry": gen.write_kitti_odometry(root / "odometry", sequences=("09",), frames=12, size=KITTI_SIZE)}


@pytest.fixture(scope="module")
def data(raw, tmp_path_factory) -> Path:
    """DATA with kitti (a train and an Eigen test drive), make3d, a tum test sequence, 7scenes and odometry 09."""
    out = tmp_path_factory.mktemp("data")
    _ingest("kitti", raw["kitti"], out)
    _ingest("make3d", raw["make3d"], out)
    _ingest("tum", raw["tum"], out, "--split", "test")
    _ingest("7scenes", raw["7scenes"], out)
    _ingest("kitti-odometry", raw["odometry"], out)
    return out


@pytest.fixture(scope="module")
def runs(raw, data, tmp_path_factory) -> dict:
    """Two tiny runs of a few steps: k (KITTI) and r (a TUM train sequence, its own DATA folder)."""
    root = tmp_path_factory.mktemp("runs")
    _ingest("tum", raw["tum_train"], root / "data", "--triplet-dt", "0.1")
    out = {}
    for label, source in (("k", data), ("r", root / "data")):
        res = cli("mix", "--variant", label, "--data", source, "--out", root / f"mix_{label}", "--scheduler", "threads",
                  "--quiet")
        assert res.exit_code == 0, res.output
        res = cli("train", "--mix", root / f"mix_{label}", "--out", root / label, "--max-steps", 2, "--batch-size", 2,
                  "--workers", 0, "--epochs", 1, "--backbone", "resnet18", "--no-pretrained", "--pose-level", "p3",
                  "--pose-kernels", "3,3,3,3", "--quiet")
        assert res.exit_code == 0, res.output
        out[label] = root / label
    return out


def _group(data: Path, dataset: str, sequence: str) -> zarr.Group:
    return zarr.open_group(str(data / dataset / "store.zarr"), mode="r")[sequence]


def _stored(group: zarr.Group, name: str) -> np.ndarray:
    scale = group[name].attrs.get("scale", 1.0)  # float32 arrays hold metres (depth_eigen)
    return group[name][:].astype(np.float64) * scale


def _disparity(depth: np.ndarray) -> np.ndarray:
    """A perfect predictor's disparity: the ground truth at SCALE times its depth (1 where there is none)."""
    return np.where(depth > 0, 1.0 / (SCALE * np.maximum(depth, 1e-9)), 1.0).astype(np.float32)


def _list_rows(split: str) -> list[tuple[int, int]]:
    """(row, frame) of the split's entries on the generated Eigen test drive (the list read here, not by the code)."""
    lines = [l for l in Path(f"manifests/splits/{split}/test_files.txt").read_text().splitlines() if l.strip()]
    return [(row, int(l.split()[1])) for row, l in enumerate(lines)
            if l.startswith(f"2011_09_26/{TEST} ") and int(l.split()[1]) < KITTI_FRAMES]


def _evaluate(data, split, arr, tmp_path, **kw) -> dict:
    np.save(tmp_path / f"{split}.npy", arr)
    return evaluate_depth(DepthOptions(split=split, data=data, partial=True, progress=False, **kw),
                          predictions=tmp_path / f"{split}.npy")


def _assert_perfect(body: dict, frames: int) -> None:
    assert body["counts"]["evaluated"] == frames, body["counts"]
    assert body["metrics"]["abs_rel"] < 1e-6 and body["metrics"]["rmse"] < 1e-4
    assert body["metrics"].get("a1", 1.0) == 1.0
    assert body["ratios"]["median"] == pytest.approx(1 / SCALE, rel=1e-5) and body["ratios"]["std"] < 1e-6


# --- the Eigen ground truth -----------------------------------------------------------------------------------


def _calib(path: Path) -> dict:
    out = {}
    for line in path.read_text().splitlines():
        key, _, value = line.partition(":")
        try:
            out[key] = np.array([float(v) for v in value.split()])
        except ValueError:
            pass
    return out


def reference_depth_map(calib_dir: Path, points: np.ndarray) -> np.ndarray:
    """monodepth2's generate_depth_map(calib_dir, velo, cam=2, vel_depth=True), re-implemented independently."""
    cam, velo = _calib(calib_dir / "calib_cam_to_cam.txt"), _calib(calib_dir / "calib_velo_to_cam.txt")
    velo_to_cam = np.vstack([np.hstack([velo["R"].reshape(3, 3), velo["T"][:, None]]), [0, 0, 0, 1.0]])
    rect = np.eye(4)
    rect[:3, :3] = cam["R_rect_00"].reshape(3, 3)
    P = cam["P_rect_02"].reshape(3, 4) @ rect @ velo_to_cam
    H, W = cam["S_rect_02"][::-1].astype(np.int32)
    pts = np.array(points, np.float32)
    pts[:, 3] = 1.0
    pts = pts[pts[:, 0] >= 0]
    im = (P @ pts.T).T
    im[:, :2] /= im[:, 2:3]
    im[:, 2] = pts[:, 0]
    im[:, :2] = np.round(im[:, :2]) - 1
    im = im[(im[:, 0] >= 0) & (im[:, 1] >= 0) & (im[:, 0] < W) & (im[:, 1] < H)]
    depth = np.zeros((H, W))
    depth[im[:, 1].astype(int), im[:, 0].astype(int)] = im[:, 2]
    keys = im[:, 1] * (W - 1) + im[:, 0] - 1
    for key, count in Counter(keys).items():
        if count > 1:
            same = np.where(keys == key)[0]
            depth[int(im[same[0], 1]), int(im[same[0], 0])] = im[same, 2].min()
    depth[depth < 0] = 0
    return depth.astype(np.float32)


def _point_at(P: np.ndarray, u: float, v: float, w: float) -> np.ndarray:
    """A velodyne point projecting to (u, v) (0-based, before monodepth2's -1) at homogeneous depth w."""
    return np.r_[np.linalg.solve(P[:, :3], w * np.array([u + 1, v + 1, 1.0]) - P[:, 3]), 0.5]


def test_eigen_ground_truth_is_monodepth2s_on_the_real_calibration(real_samples):
    date = real_samples / "kitti_raw" / "2011_09_26"
    P_rect, size = kitti.camera_of(date, 2)
    P = kitti.velo_to_image(date, P_rect)
    scan = gen.velodyne_scan(gen.street_for(20, 0), outdoor_path(np.array([0.5]))[0]).astype(np.float64)
    W, H = size
    tricky = [_point_at(P, 600, 200, 12.0), _point_at(P, 600, 200, 9.0),  # two points on one pixel
              _point_at(P, W - 1, 180, 20.0), _point_at(P, 0, 181, 7.0),  # the sub2ind pair (v, W-1), (v+1, 0)
              _point_at(P, 400, 250, -6.0),  # velodyne x < 0, though it projects into the image
              _point_at(P, 300.5, 210.5, 15.0), [np.nan, 0, 0, 0], [5.0, np.nan, 1, 0], [np.inf, 0, 0, 0]]
    scan = np.vstack([scan, tricky]).astype(np.float32)
    ours = kitti.eigen_depth(scan, P, size)
    ref = reference_depth_map(date, scan)
    assert ours.dtype == np.float32 and ours.shape == (H, W)
    np.testing.assert_array_equal(ours, ref)
    x = scan[-9:-5, 0]
    assert ours[200, 600] == min(x[0], x[1])  # the nearer point, by velodyne x
    # monodepth2's key pairs (180, W-1) with (181, 0): the pair's minimum overwrites the first point's pixel
    assert x[3] < x[2] and ours[180, W - 1] == x[3] and ours[181, 0] == x[3]
    assert not ours[250, 400] and (ours > 0).sum() > 2000


@pytest.mark.slow
def test_stored_eigen_ground_truth_of_a_generated_drive(raw, data):
    group = _group(data, "kitti", f"{TEST}_image_02")
    stored = _stored(group, "depth_eigen")
    drive = raw["kitti"] / "2011_09_26" / TEST
    for frame in range(KITTI_FRAMES):
        if frame % 3 == 0:  # the Eigen test frames of the drive below 16: 0, 3, ..., 15
            scan = np.fromfile(drive / "velodyne_points" / "data" / f"{frame:010d}.bin", "<f4").reshape(-1, 4)
            ref = reference_depth_map(raw["kitti"] / "2011_09_26", scan)
            np.testing.assert_array_equal(stored[frame], ref)  # float32 as monodepth2's export keeps it
        else:
            assert not stored[frame].any()
    full = _stored(group, "depth_full")
    both = (full > 0) & (stored > 0)
    # not the camera z: the velodyne sits behind the camera, and its pixels are one off (monodepth2's -1)
    assert both.sum() > 1000 and np.median(stored[both] - full[both]) > 0.05 and np.mean(stored[both] != full[both]) > 0.8


# --- perfect predictors on every split ----------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("split,truth", [("eigen", "depth_eigen"), ("eigen_benchmark", "depth_annotated")])
def test_a_perfect_predictor_on_kitti(data, tmp_path, split, truth):
    gt = _stored(_group(data, "kitti", f"{TEST}_image_02"), truth)
    rows = _list_rows(split)
    listed = 697 if split == "eigen" else 652
    arr = np.ones((listed,) + gt.shape[1:], np.float32)
    for row, frame in rows:
        arr[row] = _disparity(gt[frame])
    body = _evaluate(data, split, arr, tmp_path)
    # KITTI annotates neither the first nor the last 5 frames of a drive: those are found, but have no ground truth
    annotated = [f for _, f in rows if split == "eigen" or 5 <= f < KITTI_FRAMES - 5]
    _assert_perfect(body, len(annotated))
    assert body["counts"]["skipped"] == {"not in DATA": listed - len(rows),
                                         **({"no valid ground truth": len(rows) - len(annotated)} if split != "eigen" else {})}
    assert body["pixels"]["outside_view_fraction"] == 0.0


@pytest.mark.slow
def test_a_prediction_wrong_by_a_known_amount(data, tmp_path):
    """Depth 1.1x the ground truth, no median scaling: abs_rel 0.1 and sq_rel 0.01 x the mean ground truth, on the
    pixels of the Garg crop between 1e-3 and 80 m (worked out here, not by the code)."""
    gt = _stored(_group(data, "kitti", f"{TEST}_image_02"), "depth_eigen")
    rows = _list_rows("eigen")
    arr = np.ones((697,) + gt.shape[1:], np.float32)
    expected = []
    H, W = gt.shape[1:]
    for row, frame in rows:
        arr[row] = np.where(gt[frame] > 0, 1 / (1.1 * np.maximum(gt[frame], 1e-9)), 1.0)
        crop = gt[frame][int(0.40810811 * H):int(0.99189189 * H), int(0.03594771 * W):int(0.96405229 * W)]
        g = crop[(crop > 1e-3) & (crop < 80)]
        expected.append(0.01 * g.mean())
    body = _evaluate(data, "eigen", arr, tmp_path, median_scaling=False)
    assert body["metrics"]["abs_rel"] == pytest.approx(0.1, rel=1e-5)
    assert body["metrics"]["sq_rel"] == pytest.approx(np.mean(expected), rel=1e-5)
    assert body["metrics"]["a1"] == 1.0 and "ratios" not in body


@pytest.mark.slow
def test_a_perfect_predictor_on_make3d(data, tmp_path):
    grid = _stored(_group(data, "make3d", "test134"), "depth_full")
    assert grid.shape == (3, 55, 305)
    body = _evaluate(data, "make3d", np.concatenate([_disparity(grid), np.ones((131, 55, 305), np.float32)]), tmp_path)
    _assert_perfect(body, 3)
    W, H = MAKE3D_SIZE  # Godard's 2:1 centre crop of the whole image, laser rows 17:38 resized onto it (nearest)
    top = (H - W // 2) // 2
    arr = np.ones((134, H, W), np.float32)
    for k in range(3):
        arr[k, top:top + W // 2] = cv2.resize(_disparity(grid[k, 17:38]), (W, W // 2), interpolation=cv2.INTER_NEAREST)
    body = _evaluate(data, "make3d", arr, tmp_path, protocol="godard")
    _assert_perfect(body, 3)
    assert "a1" not in body["metrics"] and body["protocol"]["log10"] is True


@pytest.mark.slow
def test_a_perfect_predictor_on_tum_and_7scenes_from_the_raw_depth(raw, data, tmp_path):
    """Whole-image predictions made from the dataset's own depth files, not from the store."""
    folder = raw["tum"]
    t_rgb, _ = read_list(folder / "rgb.txt")
    t_depth, depth_files = read_list(folder / "depth.txt")
    tum = [read_uint16(folder / depth_files[j]).astype(np.float64) / 5000 for j in associate(t_rgb, t_depth)]
    _assert_perfect(_evaluate(data, "tum", np.stack([_disparity(d) for d in tum]), tmp_path), len(tum))
    seq = raw["7scenes"] / "seq-02"  # the test sequence
    mm = [read_uint16(p).astype(np.float64) for p in sorted(seq.glob("frame-*.depth.png"))]
    scenes = [np.where(d == 65535, 0, d / 1000) for d in mm]
    _assert_perfect(_evaluate(data, "7scenes", np.stack([_disparity(d) for d in scenes]), tmp_path), len(scenes))


def test_a_perfect_predictor_on_nyu(tmp_path_factory, tmp_path):
    rgb, depth = labeled_frames(5, (64, 48))
    mat = write_nyu_labeled(tmp_path_factory.mktemp("nyu") / "nyu_depth_v2_labeled.mat", rgb, depth)
    out = tmp_path_factory.mktemp("nyu_data")
    res = cli("ingest", "nyu", mat, "--out", out, "--size", "64x48", "--quiet")
    assert res.exit_code == 0, res.output
    stored = _stored(_group(out, "nyu", "labeled_test"), "depth")
    assert stored.shape == (654, 48, 64)
    _assert_perfect(_evaluate(out, "nyu", _disparity(stored), tmp_path), 654)


# --- pose ------------------------------------------------------------------------------------------------------


class TripletsOfTheTruth:
    """Stands in for the network: the ground truth's triplet poses, or (shift=1) those of the next frame's."""

    batch_size = 4

    def __init__(self, poses: np.ndarray, shift: int = 0):
        self.poses, self.shift = poses, shift

    def triplet_poses(self, read, count, progress=False):
        G = self.poses
        c = np.arange(1, count - 1) + self.shift
        return np.linalg.inv(G[c - 1]) @ G[c], np.linalg.inv(G[c + 1]) @ G[c]

    def describe(self):
        return {"stand-in": "ground-truth triplet poses"}


@pytest.mark.slow
def test_ground_truth_through_the_triplet_path_gives_ate_zero(data, tmp_path):
    poses = _group(data, "kitti-odometry", "09_image_2")["pose"][:]
    options = PoseOptions(data=data, sequences=("09",), partial=True, progress=False, out=tmp_path)
    body = evaluate_pose(options, TripletsOfTheTruth(poses))
    seq = body["sequences"]["09"]
    assert seq["steps"] == {"listed": 1590, "evaluated": 11}
    assert seq["snippet_ate"]["mean"] < 1e-9 and seq["snippet_ate"]["count"] == 11
    assert seq["trajectory"]["ape"]["rmse"] < 1e-6
    assert (tmp_path / "09_top_view.png").is_file() and (tmp_path / "metrics.json").is_file()
    assert seq["kitti_segments"]["segments"] == 0  # a 12-frame sequence has no 100 m segment
    assert (tmp_path / "09_kitti_lengths.csv").read_text().startswith("length_m,segments,")
    shifted = TripletsOfTheTruth(np.concatenate([poses, poses[-1:] @ np.linalg.inv(poses[-2:-1]) @ poses[-1:]]), 1)
    wrong = evaluate_pose(PoseOptions(data=data, sequences=("09",), partial=True, progress=False), shifted)
    assert wrong["sequences"]["09"]["snippet_ate"]["mean"] > 1e-3  # pairing each step with the next frame's shows


def test_ground_truth_steps_as_predictions_give_ate_zero(data, tmp_path):
    poses = _group(data, "kitti-odometry", "09_image_2")["pose"][:]
    arr = np.tile(np.eye(4), (1590, 1, 1))
    arr[:11] = steps_from_poses(poses)
    np.save(tmp_path / "poses.npy", arr)
    res = cli("eval", "pose", "--data", data, "--sequences", "09", "--predictions", tmp_path / "poses.npy",
              "--partial", "--snippet", "3", "--out", tmp_path / "out")
    assert res.exit_code == 0, res.output
    body = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert body["sequences"]["09"]["snippet_ate"]["mean"] < 1e-9 and body["snippet_frames"] == 3


@pytest.mark.slow
@pytest.mark.parametrize("split,dataset,test,frames", [("tum", "tum", "rgbd_dataset_freiburg3_test", 10),
                                                       ("7scenes", "7scenes", "office_seq-02", 8)])
def test_pose_on_the_indoor_test_sequences(data, tmp_path, split, dataset, test, frames):
    """By default the store's test-split sequences (those eval depth evaluates), every stored frame."""
    poses = _group(data, dataset, test)["pose"][:]
    body = evaluate_pose(PoseOptions(data=data, split=split, progress=False, out=tmp_path), TripletsOfTheTruth(poses))
    assert list(body["sequences"]) == [test] and body["split"] == split
    seq = body["sequences"][test]
    assert seq["steps"] == {"frames": frames, "with_pose": frames, "frames_step": 1, "split": "test"}
    assert seq["snippet_ate"]["count"] == frames - 1 and seq["snippet_ate"]["mean"] < 1e-9
    assert seq["trajectory"]["ape"]["rmse"] < 1e-6 and seq["trajectory"]["rpe"]["rmse"] < 1e-6
    assert (tmp_path / f"{test}_top_view.png").is_file()
    shifted = TripletsOfTheTruth(np.concatenate([poses, poses[-1:] @ np.linalg.inv(poses[-2:-1]) @ poses[-1:]]), 1)
    wrong = evaluate_pose(PoseOptions(data=data, split=split, progress=False), shifted)
    assert wrong["sequences"][test]["snippet_ate"]["mean"] > 1e-4


@pytest.mark.slow
def test_pose_on_a_named_train_sequence_every_second_frame(data, tmp_path):
    """A held-out sequence of another split, when named; predictions in the evaluated frames' order."""
    poses = _group(data, "7scenes", "office_seq-01")["pose"][::2]
    np.save(tmp_path / "p.npy", steps_from_poses(poses))
    res = cli("eval", "pose", "--split", "7scenes", "--data", data, "--sequences", "office_seq-01", "--frames-step", 2,
              "--predictions", tmp_path / "p.npy", "--snippet", "3", "--out", tmp_path / "out")
    assert res.exit_code == 0, res.output
    body = json.loads((tmp_path / "out" / "metrics.json").read_text())
    seq = body["sequences"]["office_seq-01"]
    assert seq["steps"]["split"] == "train" and seq["steps"]["frames"] == len(poses) == 4
    assert seq["snippet_ate"]["mean"] < 1e-9 and seq["snippet_ate"]["count"] == 3
    rows = (tmp_path / "out" / "per_frame.csv").read_text().splitlines()
    assert [r.split(",")[1] for r in rows[1:]] == ["0", "2", "4"]  # each snippet by its stored frame
    np.save(tmp_path / "long.npy", steps_from_poses(_group(data, "7scenes", "office_seq-01")["pose"][:]))
    _assert_refused(("eval", "pose", "--split", "7scenes", "--data", data, "--sequences", "office_seq-01",
                     "--frames-step", 2, "--predictions", tmp_path / "long.npy"), "long.npy",
                    "holds 7 predictions, the 3 steps between the 4 evaluated frames", tmp_path / "o1")
    _assert_refused(("eval", "pose", "--split", "7scenes", "--data", data, "--sequences", "office_seq-09",
                     "--predictions", tmp_path / "p.npy"), "7scenes", "no sequence 'office_seq-09'", tmp_path / "o2")
    _assert_refused(("eval", "pose", "--split", "tum", "--data", tmp_path, "--predictions", tmp_path / "p.npy"),
                    str(tmp_path / "tum"), "no complete tum store", tmp_path / "o3")


@pytest.mark.slow
def test_pose_of_a_prediction_that_never_moves(data, tmp_path):
    """The zero-motion baseline: no Sim(3) fits a trajectory standing still, so no APE or RPE, but its snippet ATE
    (the scale fit gives 0: every snippet's whole ground-truth motion is its error) is scored and exit is 0."""
    np.save(tmp_path / "still.npy", np.broadcast_to(np.eye(4), (7, 4, 4)))
    res = cli("eval", "pose", "--split", "7scenes", "--data", data, "--predictions", tmp_path / "still.npy",
              "--out", tmp_path / "out")
    assert res.exit_code == 0 and "office_seq-02: no APE or RPE: degenerate trajectory" in res.stdout, res.output
    seq = json.loads((tmp_path / "out" / "metrics.json").read_text())["sequences"]["office_seq-02"]
    assert "ape" not in seq["trajectory"] and seq["snippet_ate"]["mean"] > 1e-3
    # only that case: a delta the trajectory is too short for stays a one-line error
    np.save(tmp_path / "truth.npy", steps_from_poses(_group(data, "7scenes", "office_seq-02")["pose"][:]))
    _assert_refused(("eval", "pose", "--split", "7scenes", "--data", data, "--predictions", tmp_path / "truth.npy",
                     "--rpe-delta", "100m"), "", "--rpe-delta 100 m gives no pose pairs", tmp_path / "o2")


@pytest.mark.slow
def test_pose_where_the_ground_truth_has_a_gap(tmp_path_factory, tmp_path):
    """TUM frames without a ground-truth pose: snippets touching one are left out, APE is over the others."""
    raw = write_tum(tmp_path_factory.mktemp("gap_raw"), frames=14, freiburg=3, name="gap", gt_gap=(0.14, 0.24))
    data = tmp_path_factory.mktemp("gap_data")
    _ingest("tum", raw, data, "--split", "test")
    poses = _group(data, "tum", raw.name)["pose"][:]
    known = np.isfinite(poses).all(axis=(1, 2))
    assert 0 < (~known).sum() < 8  # the gap leaves frames without a pose
    steps = steps_from_poses(np.where(known[:, None, None], poses, np.eye(4)))
    np.save(tmp_path / "p.npy", steps)
    body = evaluate_pose(PoseOptions(data=data, split="tum", snippet=3, progress=False), predictions=[tmp_path / "p.npy"])
    seq = body["sequences"][raw.name]
    whole = [i for i in range(len(poses) - 1) if known[i:i + 3].all()]  # snippets of frames i .. i+2 (or fewer)
    assert seq["steps"]["with_pose"] == known.sum() and seq["snippet_ate"]["count"] == len(whole)
    # the chained steps pass through the identity where the pose is unknown and land on the truth again after it
    assert seq["snippet_ate"]["mean"] < 1e-9 and seq["trajectory"]["ape"]["rmse"] < 1e-9


# --- refusals --------------------------------------------------------------------------------------------------


def _assert_refused(args, where: str, what: str, out: Path) -> None:
    res = cli(*args, "--out", out)
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and where in lines[0] and what in lines[0], res.stderr
    assert not (out / "metrics.json").exists()


@pytest.mark.slow
def test_bad_predictions_are_refused(data, tmp_path):
    base = ("eval", "depth", "--split", "make3d", "--data", data, "--partial", "--predictions")
    np.save(tmp_path / "short.npy", np.ones((133, 55, 305), np.float32))
    _assert_refused((*base, tmp_path / "short.npy"), "short.npy", "holds 133 predictions", tmp_path / "o1")
    (tmp_path / "pickle.npy").write_bytes(b"\x93NUMPY not really")
    _assert_refused((*base, tmp_path / "pickle.npy"), "pickle.npy", "not a .npy array", tmp_path / "o4")


@pytest.mark.slow
def test_a_split_missing_from_data_says_how_many(data, tmp_path):
    np.save(tmp_path / "p.npy", np.ones((697, 75, 248), np.float32))
    _assert_refused(("eval", "depth", "--split", "eigen", "--data", data, "--predictions", tmp_path / "p.npy"),
                    str(data / "kitti"), "691 of the 697 frames of split eigen are missing", tmp_path / "out")
    _assert_refused(("eval", "depth", "--split", "nyu", "--data", data, "--predictions", tmp_path / "p.npy"),
                    str(data / "nyu"), "no complete nyu store", tmp_path / "out")


@pytest.mark.slow
def test_train_sequences_are_refused_by_name(data, tmp_path):
    _assert_refused(("eval", "depth", "--split", "7scenes", "--data", data, "--sequences", "office_seq-01",
                     "--predictions", tmp_path / "p.npy"), "7scenes", "office_seq-01 is a train-split sequence",
                    tmp_path / "out")


@pytest.mark.slow
def test_bad_runs_are_refused(data, runs, tmp_path):
    _assert_refused(("eval", "depth", "--split", "tum", "--data", data, "--run", tmp_path), str(tmp_path),
                    "without a checkpoint", tmp_path / "out")
    run = runs["k"]
    body = json.loads((run / "run.json").read_text())
    copy = tmp_path / "other"
    (copy / "checkpoints").mkdir(parents=True)
    (copy / "checkpoints" / "last.pt").write_bytes((run / "checkpoints" / "last.pt").read_bytes())
    body["config"]["pose_level"] = "p2"
    (copy / "run.json").write_text(json.dumps(body))
    _assert_refused(("eval", "depth", "--split", "tum", "--data", data, "--run", copy), "last.pt",
                    "another model config", tmp_path / "out")
    _assert_refused(("eval", "depth", "--split", "make3d", "--protocol", "godard", "--data", data, "--partial",
                     "--run", run), "test134", "2:1 centre crop", tmp_path / "out")


# --- end to end ------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_end_to_end_heterogeneity_table(data, runs, tmp_path):
    res = cli("eval", "table", "--run", f"r={runs['r']}", "--run", f"k={runs['k']}", "--data", data, "--partial",
              "--out", tmp_path, "--quiet")
    assert res.exit_code == 0, res.output
    lines = [l for l in res.stdout.splitlines() if l.startswith("|")]
    assert lines[0].startswith("| Model | KITTI ARD | KITTI SRD | KITTI RMSE | Make3D ARD")
    k, r = lines[2].split("|")[2:-1], lines[3].split("|")[2:-1]  # rows in the paper's order: k before r
    assert lines[2].startswith("| SimVODIS_k") and lines[3].startswith("| SimVODIS_r")
    assert [c.strip() for c in r[:6]] == ["-"] * 6 and all(c.strip() != "-" for c in r[6:] + k)
    table = json.loads((tmp_path / "table.json").read_text())
    assert set(table["rows"]["k"]["splits"]) == {"eigen", "make3d", "tum", "7scenes"}
    assert set(table["rows"]["r"]["splits"]) == {"tum", "7scenes"} and table["rows"]["r"]["indoor_only"]
    assert table["rows"]["k"]["splits"]["eigen"]["counts"]["evaluated"] == 6
    assert (tmp_path / "table.md").read_text().strip() == "\n".join(lines)
    assert (tmp_path / "table.csv").read_text().splitlines()[2].startswith("r,-,-,-,-,-,-,")
    metrics = json.loads((tmp_path / "k" / "eigen" / "metrics.json").read_text())
    assert metrics["predictions"]["step"] == 2 and 0 < metrics["metrics"]["abs_rel"] < 10
    assert list((tmp_path / "k" / "eigen").glob("panel_*.png"))
    res = cli("eval", "pose", "--run", runs["k"], "--data", data, "--sequences", "9", "--partial", "--quiet")
    assert res.exit_code == 0 and "11 of 1590 steps" in res.stdout, res.output
    res = cli("eval", "pose", "--split", "tum", "--run", runs["r"], "--data", data, "--quiet", "--out", tmp_path / "tum")
    assert res.exit_code == 0 and "10 frames (every 1), 10 with a pose, test split" in res.stdout, res.output
    assert json.loads((tmp_path / "tum" / "metrics.json").read_text())["predictions"]["step"] == 2


# --- issue 24 item 5: useless evaluations are not successes ----------------------------------------------------


def _tum_frames(raw) -> int:
    t_rgb, _ = read_list(raw["tum"] / "rgb.txt")
    t_depth, _ = read_list(raw["tum"] / "depth.txt")
    return len(associate(t_rgb, t_depth))


@pytest.mark.slow
@pytest.mark.parametrize("value", [np.nan, np.inf, 0.0, -1.0])
def test_unusable_disparities_are_refused_by_frame_unless_partial(raw, data, tmp_path, value):
    n = _tum_frames(raw)
    bad = np.ones((n, 48, 64), np.float32)
    bad[2, 3, 3] = value
    np.save(tmp_path / "bad.npy", bad)
    base = ("eval", "depth", "--split", "tum", "--data", data, "--quiet", "--predictions", tmp_path / "bad.npy")
    _assert_refused(base, "bad.npy", "prediction 2 holds NaN, infinite, zero or negative disparities; pass --partial",
                    tmp_path / "o")
    res = cli(*base, "--partial", "--out", tmp_path / "p")
    assert res.exit_code == 0, res.output
    body = json.loads((tmp_path / "p" / "metrics.json").read_text())
    assert body["counts"]["evaluated"] == n - 1
    assert body["counts"]["skipped"] == {"prediction holds disparities that are not positive and finite": 1}


@pytest.mark.slow
def test_zero_evaluated_frames_is_exit_2_with_the_true_reason(data, tmp_path):
    """Issue 24: zeros.npy exited 0 with `0 evaluated; skipped: ... no valid ground truth` (a false reason)."""
    np.save(tmp_path / "zeros.npy", np.zeros((134, 55, 305), np.float32))
    res = cli("eval", "depth", "--split", "make3d", "--data", data, "--partial", "--quiet", "--predictions",
              tmp_path / "zeros.npy", "--out", tmp_path / "o")
    assert res.exit_code == 2, res.output
    assert res.stderr.strip().splitlines() == [
        f"error: {tmp_path / 'zeros.npy'}: no frame of split make3d could be evaluated (skipped: 131 not in DATA, "
        "3 prediction holds disparities that are not positive and finite)"], res.stderr
    assert not (tmp_path / "o" / "metrics.json").exists()

