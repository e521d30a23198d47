"""The Eigen split's ground truth, exactly: velodyne scans of an Eigen test drive projected with KITTI's real
2011_09_26 calibration, ingested, and scored through `evaluate_depth`, against an independent port of monodepth2's
export_gt_depth.py (generate_depth_map, vel_depth=True) and evaluate_depth.py (eigen, median scaling) written here.
Every metric agrees to 1e-6 relative; with the ground truth stored as uint16 at 1/256 m it did not (δ < 1.25
differed by ~1e-3: pixels at the threshold flip)."""
from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr

from conftest import cli
from simvodis_data.adapters import kitti
from simvodis_data.pipeline.ingest.run import IngestOptions, ingest
from simvodis_data.pipeline.evaluate.depth import DepthOptions, evaluate_depth
from simvodis_data.pipeline.fixtures import kitti as gen
from simvodis_data.pipeline.fixtures.render import outdoor_path

pytestmark = pytest.mark.slow  # reads a real drive and ingests it (the two-minute tier is `-m "not slow"`)

DRIVE = "2011_09_26_drive_0002_sync"  # an Eigen test drive: frames 0, 3, 6 are in the test list
FRAMES = 7
PRED_SIZE = (160, 48)  # predictions at a lower resolution than the 1242x375 images, as a network's are
MIN_DEPTH, MAX_DEPTH = 1e-3, 80.0


# --- monodepth2's export_gt_depth + evaluate_depth, ported independently -----------------------------------


def _read_calib(path: Path) -> dict[str, np.ndarray]:
    data = {}
    for line in path.read_text().splitlines():
        key, value = line.split(":", 1)
        try:
            data[key] = np.array([float(x) for x in value.split()])
        except ValueError:  # calib_time's date
            pass
    return data


def gt_depth_map(calib_dir: Path, velo_file: Path) -> np.ndarray:
    """generate_depth_map(calib_dir, velo_file, cam=2, vel_depth=True), then export_gt_depth's float32."""
    cam2cam = _read_calib(calib_dir / "calib_cam_to_cam.txt")
    velo2cam = _read_calib(calib_dir / "calib_velo_to_cam.txt")
    velo2cam = np.vstack((np.hstack((velo2cam["R"].reshape(3, 3), velo2cam["T"][..., np.newaxis])),
                          np.array([0, 0, 0, 1.0])))
    im_shape = cam2cam["S_rect_02"][::-1].astype(np.int32)
    R_cam2rect = np.eye(4)
    R_cam2rect[:3, :3] = cam2cam["R_rect_00"].reshape(3, 3)
    P_rect = cam2cam["P_rect_02"].reshape(3, 4)
    P_velo2im = np.dot(np.dot(P_rect, R_cam2rect), velo2cam)
    velo = np.fromfile(str(velo_file), dtype=np.float32).reshape(-1, 4)
    velo[:, 3] = 1.0
    velo = velo[velo[:, 0] >= 0, :]
    pts = np.dot(P_velo2im, velo.T).T
    pts[:, :2] = pts[:, :2] / pts[:, 2][..., np.newaxis]
    pts[:, 2] = velo[:, 0]
    pts[:, 0] = np.round(pts[:, 0]) - 1
    pts[:, 1] = np.round(pts[:, 1]) - 1
    inds = (pts[:, 0] >= 0) & (pts[:, 1] >= 0) & (pts[:, 0] < im_shape[1]) & (pts[:, 1] < im_shape[0])
    pts = pts[inds, :]
    depth = np.zeros(im_shape[:2])
    depth[pts[:, 1].astype(int), pts[:, 0].astype(int)] = pts[:, 2]
    m, n = im_shape[:2]
    inds = pts[:, 1] * (n - 1) + pts[:, 0] - 1
    values, counts = np.unique(inds, return_counts=True)
    for dd in values[counts > 1]:
        pts_ = np.where(inds == dd)[0]
        depth[int(pts[pts_[0], 1]), int(pts[pts_[0], 0])] = pts[pts_, 2].min()
    depth[depth < 0] = 0
    return depth.astype(np.float32)


def errors(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    thresh = np.maximum(gt / pred, pred / gt)
    a1, a2, a3 = ((thresh < 1.25 ** k).mean() for k in (1, 2, 3))
    rmse = np.sqrt(((gt - pred) ** 2).mean())
    rmse_log = np.sqrt(((np.log(gt) - np.log(pred)) ** 2).mean())
    abs_rel = np.mean(np.abs(gt - pred) / gt)
    sq_rel = np.mean(((gt - pred) ** 2) / gt)
    return np.array([abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3])


def evaluate_eigen(gt_depths: list[np.ndarray], pred_disps: np.ndarray) -> dict[str, float]:
    """evaluate_depth.py's loop for the eigen split with median scaling: the mean of each metric over images."""
    out = []
    for gt_depth, pred_disp in zip(gt_depths, pred_disps):
        gt_height, gt_width = gt_depth.shape[:2]
        pred_depth = 1 / cv2.resize(pred_disp, (gt_width, gt_height))
        mask = np.logical_and(gt_depth > MIN_DEPTH, gt_depth < MAX_DEPTH)
        crop = np.array([0.40810811 * gt_height, 0.99189189 * gt_height,
                         0.03594771 * gt_width, 0.96405229 * gt_width]).astype(np.int32)
        crop_mask = np.zeros(mask.shape)
        crop_mask[crop[0]:crop[1], crop[2]:crop[3]] = 1
        mask = np.logical_and(mask, crop_mask)
        pred_depth, gt = pred_depth[mask], gt_depth[mask]
        pred_depth *= np.median(gt) / np.median(pred_depth)
        pred_depth[pred_depth < MIN_DEPTH] = MIN_DEPTH
        pred_depth[pred_depth > MAX_DEPTH] = MAX_DEPTH
        out.append(errors(gt, pred_depth))
    return dict(zip(("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"), np.array(out).mean(0)))


# --- the drive ------------------------------------------------------------------------------------------------


def _dense_scan(frame: int) -> np.ndarray:
    """A generated street scan thickened to a real HDL-64 scan's ~120,000 points (jittered copies), so that many
    ground-truth pixels lie in the Garg crop, as on the real drive."""
    scan = gen.velodyne_scan(gen.street_for(20, frame), outdoor_path(np.array([0.1 * frame]))[0])
    rng = np.random.default_rng(frame)
    copies = [scan] + [scan + np.c_[rng.normal(0, 0.05, (len(scan), 3)), np.zeros(len(scan))] for _ in range(4)]
    return np.concatenate(copies).astype("<f4")


@pytest.fixture(scope="module")
def drive(real_samples, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("eigen")
    date = root / "2011_09_26"
    date.mkdir()
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        shutil.copy(real_samples / "kitti_raw" / "2011_09_26" / name, date / name)
    folder = date / DRIVE
    (folder / "image_02" / "data").mkdir(parents=True)
    (folder / "velodyne_points" / "data").mkdir(parents=True)
    image = np.full((375, 1242, 3), 90, np.uint8)
    lines = []
    for k in range(FRAMES):
        cv2.imwrite(str(folder / "image_02" / "data" / f"{k:010d}.png"), image)
        _dense_scan(k).tofile(folder / "velodyne_points" / "data" / f"{k:010d}.bin")
        lines.append(f"2011-09-26 13:02:{25 + k * 0.103:012.9f}")
    (folder / "image_02" / "timestamps.txt").write_text("\n".join(lines) + "\n")
    return date


@pytest.fixture(scope="module")
def data(drive, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("data")
    res = cli("ingest", "kitti", drive, "--out", out, "--size", "160x48", "--scheduler", "threads", "--quiet",
              "--allow-no-triplets")
    assert res.exit_code == 0, res.output
    return out


def _rows() -> list[tuple[int, int]]:
    """(row, frame) of the test list's entries on the drive, read here, not by the code."""
    lines = [l for l in Path("manifests/splits/eigen/test_files.txt").read_text().splitlines() if l.strip()]
    return [(row, int(l.split()[1])) for row, l in enumerate(lines)
            if l.split()[0].endswith(DRIVE) and int(l.split()[1]) < FRAMES]


def test_stored_eigen_ground_truth_is_monodepth2s_float32(drive, data):
    group = zarr.open_group(str(data / "kitti" / "store.zarr"), mode="r")[f"{DRIVE}_image_02"]
    stored = group["depth_eigen"]
    assert stored.dtype == np.float32 and "scale" not in stored.attrs
    for frame in {f for _, f in _rows()}:
        ref = gt_depth_map(drive, drive / DRIVE / "velodyne_points" / "data" / f"{frame:010d}.bin")
        np.testing.assert_array_equal(stored[frame], ref)
        assert (ref > 0).sum() > 10_000


def _scores(drive: Path, data: Path, tmp_path: Path) -> tuple[dict, dict]:
    """(ours through evaluate_depth, monodepth2's by the port above) for the same random predictions."""
    rows = _rows()
    assert sorted(f for _, f in rows) == [0, 3, 6]
    rng = np.random.default_rng(7)
    preds = np.ones((697, PRED_SIZE[1], PRED_SIZE[0]), np.float32)
    for row, _ in rows:  # disparities of 1.5 to 50 m, smooth after the resize, scattered around the truth
        preds[row] = 1 / rng.uniform(1.5, 50.0, PRED_SIZE[::-1])
    np.save(tmp_path / "pred.npy", preds)
    body = evaluate_depth(DepthOptions(split="eigen", data=data, partial=True, progress=False),
                          predictions=tmp_path / "pred.npy")
    gts = [gt_depth_map(drive, drive / DRIVE / "velodyne_points" / "data" / f"{frame:010d}.bin") for _, frame in rows]
    assert body["counts"]["evaluated"] == len(rows)
    return body["metrics"], evaluate_eigen(gts, preds[[row for row, _ in rows]])


def test_every_eigen_metric_equals_monodepth2s(drive, data, tmp_path):
    ours, ref = _scores(drive, data, tmp_path)
    assert 0.1 < ref["a1"] < 0.5  # many pixels near each threshold
    for name, value in ref.items():
        assert ours[name] == pytest.approx(value, rel=1e-6, abs=0), name


def test_a_uint16_store_still_reads_but_is_not_exact(drive, tmp_path, monkeypatch):
    """A store of kitti adapter version 3 (depth_eigen as uint16 at 1/256 m) still evaluates, within rounding of
    monodepth2's numbers, but not to 1e-6: why the ground truth is stored as float32."""
    load = kitti.load_sequence
    monkeypatch.setattr(kitti, "load_sequence", lambda *a: dataclasses.replace(load(*a), exact_depth=frozenset()))
    ingest("kitti", [drive], tmp_path / "old", IngestOptions(size=(160, 48), scheduler="threads",
                                                             allow_no_triplets=True), progress=False)
    group = zarr.open_group(str(tmp_path / "old" / "kitti" / "store.zarr"), mode="r")[f"{DRIVE}_image_02"]
    assert group["depth_eigen"].dtype == np.uint16 and group["depth_eigen"].attrs["scale"] == 1 / 256
    ours, ref = _scores(drive, tmp_path / "old", tmp_path)
    assert all(ours[m] == pytest.approx(ref[m], rel=1e-3) for m in ref)
    assert any(ours[m] != pytest.approx(ref[m], rel=1e-6, abs=0) for m in ref)
