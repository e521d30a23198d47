"""`simvodis-data infer` on generated clips and sequences whose truth is known: row counts, the feature window,
detections against torchvision's own Mask R-CNN, files that independent readers load, refusals, interruption."""
from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import zarr
from pycocotools import mask as coco_mask
from pycocotools.coco import COCO
from scipy.spatial.transform import Rotation
from torchvision.models.detection import MaskRCNN
from torchvision.models.detection.backbone_utils import resnet_fpn_backbone
from torchvision.ops.misc import FrozenBatchNorm2d

from conftest import cli
from simvodis_data.model.checkpoint import find_checkpoint, load_trained
from simvodis_data.model.train import train
from simvodis_data.core.errors import InputError
from simvodis_data.pipeline.infer.run import FeatureWindow, InferOptions, infer
from simvodis_data.core.pictures import BAR_WIDTH, TEXT_HEIGHT, display_scale, upscale
from simvodis_data.pipeline.infer.source import open_source
from simvodis_data.pipeline.ingest.run import IngestOptions, ingest
from simvodis_data.pipeline.fixtures.video import make_clip, write_video
from simvodis_data.pipeline.cli.training import save_run
from simvodis_data.pipeline.ingest.triplets import sample_frames
from test_train import _batches, _config

SIZE = (128, 64)  # stored W, H: the 256x192 clip cropped to 256x128, halved
SCORE, MAX_DETS = 0.02, 5  # random weights score low: keep a few detections per frame to check
REPO = Path(__file__).resolve().parent.parent


PROPOSALS = {"pre": 200, "post": 100}  # Mask R-CNN keeps 1000: its box head on them is 10x these frames' backbone


def _fewer_proposals(model):
    model.maskrcnn.rpn._pre_nms_top_n["testing"] = PROPOSALS["pre"]
    model.maskrcnn.rpn._post_nms_top_n["testing"] = PROPOSALS["post"]
    return model


@pytest.fixture(autouse=True, scope="module")
def fewer_proposals():
    """Every network infer loads in this process keeps fewer RPN proposals (the suite must stay fast)."""
    from simvodis_data.pipeline.infer import run as infer_run
    real = infer_run.load_trained

    def load(*args, **kw):
        trained = real(*args, **kw)
        _fewer_proposals(trained.model)
        return trained

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(infer_run, "load_trained", load)
        yield


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("run")
    config = _config(folder, epochs=1, max_steps=1)
    save_run(folder, "MIX", None, 0, config)
    train(config, lambda epoch, state: _batches(1))
    return folder


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """3 s of a room at 10 fps (indoor: triplet step 1/3 s, so every third frame) as an MP4."""
    clip = make_clip([("move", 3.0)], fps=10.0, size=(256, 192), environment="indoor")
    path = write_video(tmp_path_factory.mktemp("clip") / "walk.mp4", clip)
    K = clip.K
    return path, ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2])), clip


def _camera(clip) -> dict:
    return {"intrinsics": clip[1], "environment": "indoor"}


def _options(run_dir, **kw) -> InferOptions:
    base = dict(run=run_dir, size=SIZE, score=SCORE, max_detections=MAX_DETS, progress=False)
    return InferOptions(**{**base, **kw})


def _model(run_dir):
    model = load_trained(find_checkpoint(run=run_dir)).model
    heads = model.maskrcnn.roi_heads
    heads.score_thresh, heads.detections_per_img = SCORE, MAX_DETS
    return _fewer_proposals(model)


# --- independent readers ------------------------------------------------------------------------------------


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps and camera-to-world 4x4 poses of a TUM trajectory file, checked line by line."""
    rows = [line.split() for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]
    assert rows and all(len(r) == 8 for r in rows)
    values = np.array(rows, dtype=np.float64)
    t, xyz, q = values[:, 0], values[:, 1:4], values[:, 4:]
    assert np.all(np.diff(t) > 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    x, y, z, w = q.T  # scalar last
    poses[:, :3, :3] = np.stack([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]).transpose(2, 0, 1)
    poses[:, :3, 3] = xyz
    return t, poses


def read_kitti(path: Path) -> np.ndarray:
    rows = [line.split() for line in path.read_text().splitlines()]
    assert rows and all(len(r) == 12 for r in rows)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = np.array(rows, dtype=np.float64).reshape(-1, 3, 4)
    R = poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.tile(np.eye(3), (len(R), 1, 1)), atol=1e-6)
    return poses


def ape(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """RMSE of the positions and the largest rotation error (degrees), both trajectories taken relative to their
    first pose (no alignment: the estimate claims to be in the first camera's frame)."""
    est = np.linalg.inv(estimate[0]) @ estimate
    gt = np.linalg.inv(truth[0]) @ truth
    rmse = float(np.sqrt(np.mean(np.sum((est[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))))
    rel = np.linalg.inv(gt[:, :3, :3]) @ est[:, :3, :3]
    # |R - I|_F = 2 sqrt(2) sin(angle / 2): well conditioned at small angles, where arccos of the trace is not
    angle = np.degrees(2 * np.arcsin(np.clip(np.linalg.norm(rel - np.eye(3), axis=(1, 2)) / (2 * np.sqrt(2)), 0, 1)))
    return rmse, float(angle.max())


# --- sampling -----------------------------------------------------------------------------------------------


def test_frames_are_sampled_one_triplet_step_apart_by_time():
    t = np.arange(95) / 30.0
    assert sample_frames(t, 1 / 3).tolist() == list(range(0, 95, 10))
    jittered = t + np.random.default_rng(0).uniform(-0.004, 0.004, len(t))
    assert sample_frames(jittered, 1 / 3).tolist() == list(range(0, 95, 10))
    gap = np.concatenate([t[:31], 5.0 + t[:31]])  # the recording stops for 4 s
    assert sample_frames(gap, 1 / 3).tolist() == [0, 10, 20, 30, 31, 41, 51, 61]
    assert sample_frames(t[:20], 1.0).tolist() == [0]


# --- the network: window and torchvision ---------------------------------------------------------------------


def _clip_frames(clip, n: int) -> tuple[np.ndarray, np.ndarray]:
    src = open_source(clip[0], size=SIZE, options=_camera(clip))
    rows = src.sample(src.default_dt)[:n]
    return np.stack(list(src.read(rows))), rows


def _same_detections(a: dict, b: dict, atol: float = 1e-5) -> None:
    assert torch.equal(a["labels"], b["labels"])
    for key in ("boxes", "scores", "masks"):
        torch.testing.assert_close(a[key], b[key], atol=atol, rtol=1e-6)  # box corners are ~100 px: 1e-6 is a few ulp


@pytest.mark.slow
def test_the_feature_window_equals_encoding_every_triplet_on_its_own(run_dir, clip):
    model = _model(run_dir)
    frames, rows = _clip_frames(clip, 5)
    window = FeatureWindow(model, SIZE)
    depth, dets, trip_rows, T = [], [], [], []
    for part in (slice(0, 1), slice(1, 3), slice(3, 5)):  # batches of 1, 2, 2 frames
        d, det, tr, t = window.push(frames[part], rows[part])
        depth.append(d), dets.extend(det), trip_rows.append(tr), T.append(t)
    depth, trip_rows, T = np.concatenate(depth), np.concatenate(trip_rows), np.concatenate(T)
    assert depth.shape == (5, SIZE[1], SIZE[0]) and len(dets) == 5 and T.shape == (3, 2, 4, 4)
    assert trip_rows.tolist() == [rows[k - 1:k + 2].tolist() for k in range(1, 4)]
    assert sum(len(d["boxes"]) for d in dets) > 0
    x = torch.from_numpy(frames).permute(0, 3, 1, 2)
    with torch.no_grad():
        for k in range(1, 4):
            one = model(x[k - 1:k + 2][None], detect=True)  # the triplet encoded on its own
            np.testing.assert_allclose(T[k - 1], one["T"][0].numpy(), atol=1e-5)
            np.testing.assert_allclose(depth[k], one["depth"][0, 0].numpy(), atol=1e-5, rtol=1e-5)
            _same_detections(dets[k], one["detections"][0])
        for k in (0, 4):  # the end frames: depth and detections of the frame alone
            feats, images = model.encode_frames(x[k:k + 1])
            alone = model.depth_of_frames(feats, (SIZE[1], SIZE[0]))["depth"][0, 0].numpy()
            np.testing.assert_allclose(depth[k], alone, atol=1e-5, rtol=1e-5)
            _same_detections(dets[k], model.detect_frames(feats, images, (SIZE[1], SIZE[0]))[0])


@pytest.mark.slow
def test_detections_equal_torchvisions_own_mask_rcnn_on_the_upsampled_frame(run_dir, clip):
    model = _model(run_dir)
    frames, rows = _clip_frames(clip, 2)
    W, H = SIZE
    # torchvision's own model with the same weights; its transform upsamples the frame 2x, as SimVODIS does, and
    # maps boxes and masks back to the frame it was given.
    reference = MaskRCNN(resnet_fpn_backbone(backbone_name="resnet18", weights=None, norm_layer=FrozenBatchNorm2d,
                                             trainable_layers=5), num_classes=91, min_size=2 * H, max_size=100 * W,
                         box_score_thresh=SCORE, box_detections_per_img=MAX_DETS,
                         rpn_pre_nms_top_n_test=PROPOSALS["pre"], rpn_post_nms_top_n_test=PROPOSALS["post"])
    reference.load_state_dict(model.maskrcnn.state_dict())
    reference.eval()
    _, dets, _, _ = FeatureWindow(model, SIZE).push(frames, rows)
    with torch.no_grad():
        theirs = reference([torch.from_numpy(f).permute(2, 0, 1).float() / 255 for f in frames])
    assert sum(len(d["boxes"]) for d in theirs) > 0
    for ours, tv in zip(dets, theirs):
        assert ours["masks"].shape[-2:] == (H, W) and tv["masks"].shape[-2:] == (H, W)
        _same_detections(ours, tv, atol=1e-4)


# --- the command --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def inferred(run_dir, clip, tmp_path_factory):
    root = tmp_path_factory.mktemp("infer")
    res = cli("infer", clip[0], "--run", run_dir, "--out", root / "out", "--intrinsics", clip[1], "--environment",
              "indoor", "--size", "128x64", "--score", SCORE, "--max-detections", MAX_DETS, "--batch-size", 3,
              "--rerun", root / "walk.rrd", "--quiet")
    assert res.exit_code == 0, res.output
    return root


def test_every_output_has_a_row_per_sampled_frame(inferred, clip):
    out = inferred / "out"
    truth = clip[2]
    expected_t = truth.timestamps[::3]  # 10 fps, 1/3 s: 0.3 s is the nearest frame to each step
    N = len(expected_t)
    t, poses = read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(t, expected_t, atol=1e-6)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(read_kitti(out / "trajectory.kitti"), poses, atol=1e-6)
    group = zarr.open_group(str(out / "depth.zarr"), mode="r")
    assert group["depth"].shape == (N, SIZE[1], SIZE[0]) and group["depth"].dtype == np.float32
    depth = group["depth"][:]
    assert np.all(depth >= 0.1 - 1e-4) and np.all(depth <= 100 + 1e-3)
    np.testing.assert_allclose(group["timestamp"][:], expected_t, atol=1e-6)
    for sub in ("frames", "depth", "overlay"):
        assert sorted(p.name for p in (out / sub).iterdir()) == [f"{k:06d}.png" for k in range(N)]
    cap = cv2.VideoCapture(str(out / "preview.mp4"))
    shown, s = 0, display_scale(SIZE[1])  # pictures of small frames are drawn larger, for legible text
    while (got := cap.read())[0]:
        assert got[1].shape == (s * SIZE[1], 3 * s * SIZE[0] + BAR_WIDTH, 3)
        shown += 1
    assert shown == N
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == N and summary["triplets"] == N - 2
    assert summary["model"]["config"]["backbone"] == "resnet18"
    assert set(summary["time_share"]) >= {"backbone", "depth", "pose", "detection", "writing"}
    assert all(summary["time_s"][p] > 0 for p in ("backbone", "depth", "pose", "detection"))
    assert not (inferred / "out.partial").exists()


@pytest.mark.slow
def test_frames_and_K_are_what_ingest_video_stores(inferred, clip):
    """The same reading, camera and normalization as `ingest video`, not a second path."""
    ingest("video", [clip[0]], inferred / "DATA", IngestOptions(size=SIZE, extra=_camera(clip)), progress=False)
    group = zarr.open_group(str(inferred / "DATA" / "video" / "store.zarr" / "walk"), mode="r")
    summary = json.loads((inferred / "out" / "summary.json").read_text())
    np.testing.assert_allclose(summary["source"]["K"], group.attrs["K"], rtol=1e-12)
    for k in range(summary["frames"]):
        frame = cv2.cvtColor(cv2.imread(str(inferred / "out" / "frames" / f"{k:06d}.png")), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(frame, group["rgb"][3 * k])


def test_depth_previews_are_magma_of_the_disparity(inferred):
    out = inferred / "out"
    depth = zarr.open_group(str(out / "depth.zarr"), mode="r")["depth"][2]
    png = cv2.imread(str(out / "depth" / "000002.png"))
    s = display_scale(SIZE[1])
    assert png.shape == (s * SIZE[1], s * SIZE[0] + BAR_WIDTH, 3)  # the map, then its colour bar
    disp = 1 / depth
    lo, hi = disp.min(), np.percentile(disp, 95)
    levels = np.round(np.clip((disp - lo) / (hi - lo), 0, 1) * 255).astype(np.uint8)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[None], cv2.COLORMAP_MAGMA)[0]
    np.testing.assert_array_equal(png[::s, :s * SIZE[0]:s], lut[levels])
    assert (levels == 255).mean() >= 0.05 - 1e-3  # the 95th percentile and above are the brightest


@pytest.mark.slow
def test_detections_load_with_pycocotools_and_masks_are_the_overlays(inferred):
    out = inferred / "out"
    coco = COCO(str(out / "detections.json"))
    results = coco.loadRes(copy.deepcopy(coco.dataset["annotations"]))  # loadRes rewrites what it is given
    assert len(results.anns) == len(coco.dataset["annotations"]) > 0
    assert {c["id"] for c in coco.dataset["categories"]} >= {a["category_id"] for a in results.anns.values()}
    for image in coco.dataset["images"]:
        s = display_scale(image["height"])  # the overlay is the frame drawn s times as large
        frame = upscale(cv2.imread(str(out / image["file_name"])), s)
        overlay = cv2.imread(str(out / "overlay" / Path(image["file_name"]).name))
        assert frame.shape == overlay.shape == (s * image["height"], s * image["width"], 3)
        anns = results.imgToAnns[image["id"]]
        changed = np.any(frame != overlay, axis=-1)
        union = np.zeros(changed.shape, bool)
        near_boxes = np.zeros(changed.shape, bool)
        for ann in anns:
            mask = coco_mask.decode(ann["segmentation"]).astype(bool)
            assert mask.any() and coco.anns[ann["id"]]["area"] == mask.sum()
            mask = upscale(mask, s)
            assert changed[mask].mean() > 0.95, "a mask the overlay does not show"
            union |= mask
            x, y, w, h = (s * v for v in ann["bbox"])
            near_boxes[max(0, int(y) - 2):int(np.ceil(y + h)) + 2, max(0, int(x) - 2):int(np.ceil(x + w)) + 2] = True
        # labels run to the right of their box and may be moved down, below each other, so that none overlaps
        labels = np.zeros(changed.shape, bool)
        for ann in anns:
            x, y = int(s * ann["bbox"][0]), int(s * ann["bbox"][1])
            labels[max(0, y - 2):y + len(anns) * (TEXT_HEIGHT - 2) + 2, max(0, min(x, changed.shape[1] - 200) - 2):] = True
        near_boxes |= labels
        assert not changed[~union & ~near_boxes].any(), "the overlay changed pixels no detection covers"


@pytest.mark.slow
def test_rerun_recording_holds_poses_images_depth_and_detections(inferred):
    from rerun.chunk import RrdReader

    reader = RrdReader(str(inferred / "walk.rrd"))
    paths = {str(chunk.entity_path) for chunk in reader.stream()}
    assert {"/world/camera", "/world/camera/image", "/world/camera/image/rgb", "/world/camera/image/depth",
            "/world/camera/image/boxes", "/world/camera/image/masks"} <= paths


@pytest.mark.slow
def test_an_existing_out_is_kept_without_overwrite(inferred, run_dir, clip):
    out = inferred / "out"
    before = (out / "summary.json").read_bytes()
    res = cli("infer", clip[0], "--run", run_dir, "--out", out, "--intrinsics", clip[1], "--quiet")
    assert res.exit_code == 2 and "already exists; pass --overwrite" in res.stderr
    assert (out / "summary.json").read_bytes() == before
    foreign = inferred / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="infer did not write"):
        infer(clip[0], foreign, _options(run_dir, camera=_camera(clip), overwrite=True))
    assert (foreign / "notes.txt").read_text() == "keep me"


@pytest.mark.slow
def test_with_ground_truth_poses_the_trajectory_is_the_ground_truth(run_dir, tum_sequence, tmp_path):
    """The pose branch replaced by the ingested ground truth: trajectory.tum must be that trajectory."""
    ingest("tum", [tum_sequence], tmp_path / "DATA", IngestOptions(size=SIZE, triplet_dt=0.1), progress=False)
    group = zarr.open_group(str(tmp_path / "DATA" / "tum" / "store.zarr" / "rgbd_dataset_freiburg1_gen"), mode="r")
    G, stamps = group["pose"][:], group["timestamp"][:]

    def ground_truth(triplets, rows):
        prev, centre, nxt = G[rows[:, 0]], G[rows[:, 1]], G[rows[:, 2]]
        return np.stack([np.linalg.inv(prev) @ centre, np.linalg.inv(nxt) @ centre], axis=1)

    options = _options(run_dir, size=None, sequence="rgbd_dataset_freiburg1_gen", triplet_dt=0.2)
    summary = infer(tmp_path / "DATA" / "tum", tmp_path / "out", options, pose_head=ground_truth)
    t, poses = read_tum(tmp_path / "out" / "trajectory.tum")
    index = np.searchsorted(stamps, t)
    np.testing.assert_allclose(stamps[index], t, atol=1e-6)
    assert len(t) == summary["frames"] == 7 and np.all(np.diff(index) == 6)  # 40 frames at ~30 Hz, 0.2 s step
    rmse, degrees = ape(poses, G[index])
    assert rmse < 1e-6 and degrees < 1e-6
    assert np.linalg.norm(G[index[-1], :3, 3] - G[index[0], :3, 3]) > 0.05  # the camera did move
    rmse, degrees = ape(read_kitti(tmp_path / "out" / "trajectory.kitti"), G[index])
    assert rmse < 1e-6 and degrees < 1e-6


# --- bad input, interruption ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bad(tmp_path_factory, clip, run_dir):
    """The bad inputs, made once for every case (each case only reads them)."""
    tmp_path = tmp_path_factory.mktemp("bad")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    (tmp_path / "empty").mkdir()
    (tmp_path / "one").mkdir()
    cv2.imwrite(str(tmp_path / "one" / "1700000000000.png"), np.zeros((48, 64, 3), np.uint8))
    state = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)
    state["config"]["scales"] = 4  # extra disparity heads this checkpoint has no weights for
    torch.save(state, tmp_path / "other.pt")
    (tmp_path / "untrained").mkdir()
    video, intr = str(clip[0]), ["--intrinsics", clip[1]]
    model = ["--run", str(run_dir)]
    return {
        "missing video": ([str(tmp_path / "gone.mp4"), *intr, *model], "gone.mp4", "no such"),
        "unreadable video": ([str(junk), *intr, *model], "junk.mp4", "cannot open as a video"),
        "empty folder": ([str(tmp_path / "empty"), "--intrinsics", "50,50,31.5,23.5", *model], "empty", "no images"),
        "one image": ([str(tmp_path / "one"), "--intrinsics", "50,50,31.5,23.5", *model], "one", "holds 1 image: too few frames"),
        "other model config": ([video, *intr, "--checkpoint", str(tmp_path / "other.pt")], "other.pt",
                               "another model config"),
        "run without checkpoint": ([video, *intr, "--run", str(tmp_path / "untrained")], "untrained",
                                   "without a checkpoint"),
        "triplet step too long": ([video, *intr, *model, "--triplet-dt", "2"], "walk.mp4", "at least 3"),
    }


@pytest.mark.parametrize("case", ["missing video", "unreadable video", "empty folder", "one image",
                                  "other model config", "run without checkpoint", "triplet step too long"])
def test_bad_input_is_one_line_exit_2_and_no_out(case, bad, tmp_path):
    args, where, what = bad[case]
    res = cli("infer", *args, "--out", tmp_path / "out", "--quiet")
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and where in lines[0] and what in lines[0], res.stderr
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.partial").exists()


@pytest.mark.slow
def test_a_video_without_intrinsics_gets_ingests_message(clip, run_dir, tmp_path):
    mine = cli("infer", clip[0], "--run", run_dir, "--out", tmp_path / "out", "--quiet")
    theirs = cli("ingest", "video", clip[0], "--out", tmp_path / "DATA", "--quiet")
    assert mine.exit_code == theirs.exit_code == 2
    assert mine.stderr.strip() == theirs.stderr.strip() and "the camera is unknown" in mine.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_rerun_without_the_extra_names_it(clip, run_dir, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    with pytest.raises(ImportError, match=r"simvodis-data\[rerun\]"):
        infer(clip[0], tmp_path / "out", _options(run_dir, camera=_camera(clip), rerun=tmp_path / "x.rrd"))
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.partial").exists()


@pytest.mark.slow
def test_an_error_while_writing_leaves_nothing(clip, run_dir, tmp_path, monkeypatch):
    from simvodis_data.pipeline.infer import outputs as infer_outputs

    real = infer_outputs.Outputs._write_frame

    def failing(self, k, *args):
        if k == 1:
            raise KeyboardInterrupt
        real(self, k, *args)

    monkeypatch.setattr(infer_outputs.Outputs, "_write_frame", failing)
    with pytest.raises(KeyboardInterrupt):
        infer(clip[0], tmp_path / "out", _options(run_dir, camera=_camera(clip), batch_size=2))
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.partial").exists()


@pytest.mark.slow
def test_a_killed_infer_leaves_no_out_and_a_rerun_completes(clip, run_dir, tmp_path):
    out = tmp_path / "out"
    args = ["infer", str(clip[0]), "--run", str(run_dir), "--out", str(out), "--intrinsics", clip[1],
            "--size", "128x64", "--environment", "indoor", "--score", str(SCORE), "--max-detections", "1",
            "--batch-size", "1", "--quiet"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "simvodis_data.pipeline.cli", *args], env=env, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not (out.with_name("out.partial") / "overlay" / "000001.png").exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read().decode()
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)  # no handler runs: as a power cut or an OOM kill
    finally:
        proc.wait()
    assert not out.exists() and out.with_name("out.partial").exists()
    res = cli(*args)
    assert res.exit_code == 0, res.output
    assert len(read_tum(out / "trajectory.tum")[0]) == 10 and not out.with_name("out.partial").exists()
    assert json.loads((out / "summary.json").read_text())["frames"] == 10


def test_an_ingested_sequence_refuses_camera_options(tmp_path, tum_store):
    with pytest.raises(ValueError, match="--fov.*not for an ingested sequence"):
        open_source(tum_store, options={"fov": 60})
    with pytest.raises(InputError, match="no sequence 'nope'"):
        open_source(tum_store, "nope")


def test_a_bare_checkpoint_gives_infer_its_trained_size(tmp_path):
    """An imported release has no run.json: its checkpoint's own `size` is the default --size for a video."""
    import torch

    from simvodis_data.pipeline.infer.plan import trained_on

    path = tmp_path / "simvodis.pt"
    torch.save({"model": {}, "config": {"run_dir": ""}, "size": [320, 96]}, path)
    assert trained_on(None, path) == {"size": (320, 96)}
    torch.save({"model": {}, "config": {"run_dir": ""}}, path)
    assert trained_on(None, path) == {}
