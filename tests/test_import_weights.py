"""`import-weights`: the official SimVODIS release and maskrcnn-benchmark's COCO model, weight for weight.

Fake releases (pipeline/fixtures/official.py) hold random tensors in the official files' exact layout
(tests/data/official/layouts.json, facts from the official code). What the imported network computes is checked
against functional re-implementations of the official forward written here from the official definitions
(maskrcnn-benchmark's Bottleneck and FrozenBatchNorm, SimVODIS's DepthDecoder and PoseDecoder, its input
transform), not against our own modules.
"""
from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from simvodis_data.model.checkpoint import find_checkpoint, load_trained
from simvodis_data.model.network import ModelConfig, SimVODIS, build_maskrcnn, detectron_cell_anchors
from simvodis_data.model.official import COCO_IDS, import_maskrcnn_benchmark, import_simvodis
from simvodis_data.pipeline.fixtures import official

from conftest import cli

LAYOUT = json.loads((Path(__file__).parent / "data" / "official" / "layouts.json").read_text())
WINNER = 12  # contiguous class row the e2e release makes win: COCO category 13 (stop sign)


def fake_maskrcnn(seed: int = 0, winner: bool = False) -> dict:
    return official.fake_maskrcnn(LAYOUT, seed, WINNER if winner else None)


def fake_release(folder: Path, seed: int = 0, height: int = 192, width: int = 640, winner: bool = False) -> dict:
    return official.fake_release(LAYOUT, folder, seed, height, width, WINNER if winner else None)


def fake_coco(path: Path, seed: int = 0) -> dict:
    return official.fake_coco(LAYOUT, path, seed)


@pytest.fixture(scope="module")
def release(tmp_path_factory) -> tuple[Path, dict]:
    folder = tmp_path_factory.mktemp("release") / "weights_19"
    return folder, fake_release(folder)


@pytest.fixture(scope="module")
def imported(release, tmp_path_factory):
    out = tmp_path_factory.mktemp("imported") / "simvodis.pt"
    import_simvodis(release[0], out)
    return load_trained(find_checkpoint(checkpoint=out))


# --- facts the importer builds on ------------------------------------------------------------------------------

def test_the_class_map_and_anchors_are_the_official_files():
    ids = LAYOUT["contiguous_to_coco_category_id"]
    assert [ids[str(j)] for j in range(1, 81)] == list(COCO_IDS)
    for level, (stride, size) in enumerate(zip((4, 8, 16, 32, 64), (32, 64, 128, 256, 512))):
        expected = torch.tensor(LAYOUT["maskrcnn_values"][f"rpn.anchor_generator.cell_anchors.{level}"])
        assert torch.equal(detectron_cell_anchors(stride, size), expected)


# --- strict import: every key, the scalars --------------------------------------------------------------------

@pytest.mark.slow
def test_a_release_imports_with_no_key_missing_or_left_over(imported, release):
    folder, files = release
    model = imported.model
    assert imported.size == (640, 192)
    cfg = imported.config
    assert (cfg.encoder, cfg.input_norm, cfg.maskrcnn_weights) == ("maskrcnn-benchmark", "simvodis", "checkpoint")
    assert tuple(cfg.pose_kernels) == (7, 5, 5, 3) and cfg.scales == 1 and cfg.pose_level == "p2"
    state = torch.load(imported.path, weights_only=True)["model"]
    fresh = SimVODIS(ModelConfig(**{k: getattr(cfg, k) for k in ("backbone", "pretrained", "maskrcnn_weights",
                                                                  "encoder", "input_norm", "pose_kernels")}))
    result = fresh.load_state_dict(state, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    # one tensor of ours for every tensor of the release (312 + 72 + 8), nothing else
    assert len(state) == len(model.state_dict()) == 312 + 72 + 8 - 5  # the five anchor buffers are semantics


@pytest.mark.slow
def test_the_encoder_scalars_are_read_and_checked(release, tmp_path):
    folder, files = release
    for name in ("depth", "pose"):
        torch.save(files[name], tmp_path / f"{name}.pth")
    torch.save(dict(files["encoder"], height=96, width=320), tmp_path / "encoder.pth")
    import_simvodis(tmp_path, tmp_path / "a.pt")
    assert torch.load(tmp_path / "a.pt", weights_only=True, mmap=True)["size"] == [320, 96]
    torch.save(dict(files["encoder"], height="96"), tmp_path / "encoder.pth")
    _refused(("simvodis", tmp_path), tmp_path / "b.pt", "encoder.pth", "height")
    torch.save(dict(files["encoder"], width=330), tmp_path / "encoder.pth")
    _refused(("simvodis", tmp_path), tmp_path / "b.pt", "encoder.pth", "multiples of 32")
    encoder = dict(files["encoder"])
    del encoder["use_stereo"]
    torch.save(encoder, tmp_path / "encoder.pth")
    _refused(("simvodis", tmp_path), tmp_path / "b.pt", "encoder.pth", "use_stereo")


# --- values land where they belong ----------------------------------------------------------------------------

RULES = [  # official key (no prefix) -> torchvision's, one of each mapping rule, written out by hand
    ("backbone.body.stem.conv1.weight", "backbone.body.conv1.weight"),
    ("backbone.body.stem.bn1.running_var", "backbone.body.bn1.running_var"),
    ("backbone.body.layer3.4.conv2.weight", "backbone.body.layer3.4.conv2.weight"),
    ("backbone.fpn.fpn_inner1.weight", "backbone.fpn.inner_blocks.0.0.weight"),
    ("backbone.fpn.fpn_inner4.bias", "backbone.fpn.inner_blocks.3.0.bias"),
    ("backbone.fpn.fpn_layer2.weight", "backbone.fpn.layer_blocks.1.0.weight"),
    ("rpn.head.conv.weight", "rpn.head.conv.0.0.weight"),
    ("rpn.head.bbox_pred.bias", "rpn.head.bbox_pred.bias"),
    ("roi_heads.box.feature_extractor.fc6.weight", "roi_heads.box_head.fc6.weight"),
    ("roi_heads.mask.feature_extractor.mask_fcn1.weight", "roi_heads.mask_head.0.0.weight"),
    ("roi_heads.mask.feature_extractor.mask_fcn4.bias", "roi_heads.mask_head.3.0.bias"),
    ("roi_heads.mask.predictor.conv5_mask.weight", "roi_heads.mask_predictor.conv5_mask.weight"),
]
DECODER_RULES = [("depth", "conv1.1.weight", "depth.lateral.4.1.weight"),   # P6's lateral
                 ("depth", "conv5.2.running_mean", "depth.lateral.0.2.running_mean"),  # P2's
                 ("depth", "deconv1.2.weight", "depth.up.0.1.weight"),
                 ("depth", "deconv5.3.num_batches_tracked", "depth.up.4.2.num_batches_tracked"),
                 ("depth", "depth_pred.1.bias", "depth.head.1.bias"),
                 ("pose", "vo_conv1.0.weight", "pose.net.0.weight"),
                 ("pose", "vo_conv3.0.bias", "pose.net.4.bias"),
                 ("pose", "vo_conv4.weight", "pose.net.6.weight")]


@pytest.mark.slow
def test_every_mapping_rule_moves_values_unchanged(imported, release):
    files, ours = release[1], imported.model.state_dict()
    for official, mine in RULES:
        assert torch.equal(ours["maskrcnn." + mine], files["encoder"]["maskrcnn." + official]), official
    for name, official, mine in DECODER_RULES:
        assert torch.equal(ours[mine], files[name][official]), official
    # and every other tensor of the release is somewhere in ours, value for value
    by_value = {ours[k].numpy().tobytes(): k for k in ours}
    moved = {f"maskrcnn.roi_heads.{p}" for p in ("box.predictor.cls_score.weight", "box.predictor.cls_score.bias",
                                                 "box.predictor.bbox_pred.weight", "box.predictor.bbox_pred.bias",
                                                 "mask.predictor.mask_fcn_logits.weight",
                                                 "mask.predictor.mask_fcn_logits.bias")}
    for name, body in release[1].items():
        for key, value in body.items():
            if torch.is_tensor(value) and key not in moved and "anchor" not in key and value.numel() > 1:
                assert value.numpy().tobytes() in by_value, f"{name}.pth {key}"


@pytest.mark.slow
def test_class_rows_move_to_their_coco_ids(imported, release):
    enc, ours = release[1]["encoder"], imported.model.state_dict()
    p = "maskrcnn.roi_heads."
    score_w, score_b = ours[p + "box_predictor.cls_score.weight"], ours[p + "box_predictor.cls_score.bias"]
    deltas, masks = ours[p + "box_predictor.bbox_pred.weight"], ours[p + "mask_predictor.mask_fcn_logits.weight"]
    assert score_w.shape[0] == masks.shape[0] == 91 and deltas.shape[0] == 364
    for j, coco in [(0, 0), (1, 1), (11, 11), (12, 13), (25, 27), (80, 90)]:
        assert torch.equal(score_w[coco], enc[p + "box.predictor.cls_score.weight"][j])
        assert torch.equal(deltas[4 * coco:4 * coco + 4], enc[p + "box.predictor.bbox_pred.weight"][4 * j:4 * j + 4])
        assert torch.equal(masks[coco], enc[p + "mask.predictor.mask_fcn_logits.weight"][j])
    unused = [i for i in range(91) if i and i not in COCO_IDS]
    assert len(unused) == 10
    # the unused ids get no score: maskrcnn-benchmark's 81 probabilities are torchvision's 91 exactly
    x = torch.randn(5, 1024)
    ours_p = F.softmax(x @ score_w.T + score_b, -1)
    theirs = F.softmax(x @ enc[p + "box.predictor.cls_score.weight"].T + enc[p + "box.predictor.cls_score.bias"], -1)
    assert torch.all(ours_p[:, unused] == 0)
    torch.testing.assert_close(ours_p[:, [0, *COCO_IDS]], theirs)


# --- the network computes what the official one computes ----------------------------------------------------

def _frozen_bn(x, files, key):
    """maskrcnn-benchmark's FrozenBatchNorm2d: scale = weight / sqrt(running_var), no eps."""
    w, b, m, v = (files[f"{key}.{n}"] for n in ("weight", "bias", "running_mean", "running_var"))
    scale = w * v.rsqrt()
    return x * scale.view(1, -1, 1, 1) + (b - m * scale).view(1, -1, 1, 1)


def _caffe2_bottleneck(x, files, key, stride):
    """maskrcnn-benchmark's Bottleneck with STRIDE_IN_1X1: the stride in conv1 (1x1), conv2 3x3 at stride 1."""
    out = F.relu(_frozen_bn(F.conv2d(x, files[f"{key}.conv1.weight"], stride=stride), files, f"{key}.bn1"))
    out = F.relu(_frozen_bn(F.conv2d(out, files[f"{key}.conv2.weight"], padding=1), files, f"{key}.bn2"))
    out = _frozen_bn(F.conv2d(out, files[f"{key}.conv3.weight"]), files, f"{key}.bn3")
    skip = _frozen_bn(F.conv2d(x, files[f"{key}.downsample.0.weight"], stride=stride), files, f"{key}.downsample.1")
    return F.relu(out + skip)


@pytest.mark.slow
def test_a_stage_s_first_block_strides_in_its_1x1_conv_with_eps_0(imported, release):
    enc = dict(release[1]["encoder"])
    key = "maskrcnn.backbone.body.layer2.0"
    block = copy.deepcopy(imported.model.maskrcnn.backbone.body.layer2[0])
    small = torch.rand(128, generator=torch.Generator().manual_seed(0)) * 1e-3 + 1e-4  # where an eps of 1e-5 shows
    enc[f"{key}.bn1.running_var"] = small
    block.bn1.running_var.copy_(small)
    x = torch.randn(2, 256, 13, 18, generator=torch.Generator().manual_seed(0))  # odd sizes: the strides differ there
    with torch.no_grad():
        torch.testing.assert_close(block(x), _caffe2_bottleneck(x, enc, key, 2), rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_the_input_is_the_official_trainers_rgb_minus_bgr_means(imported):
    rgb = np.random.default_rng(0).integers(0, 256, (2, 24, 40, 3), dtype=np.uint8)
    frames = torch.from_numpy(rgb).permute(0, 3, 1, 2)
    ours = imported.model.preprocess(frames)
    for k in range(2):  # transforms.Resize((2h, 2w)) on the PIL image, ToTensor, x 255, Normalize(PIXEL_MEAN, 1)
        up = np.asarray(Image.fromarray(rgb[k]).resize((80, 48), Image.BILINEAR), dtype=np.float32)
        official = torch.from_numpy(up - np.array([102.9801, 115.9465, 122.7717], np.float32)).permute(2, 0, 1)
        torch.testing.assert_close(ours[k], official, rtol=0, atol=1e-4)
    assert ours[0, 0].mean() < 255 - 102.9801  # the red channel had the first (blue) mean taken off: no flip


def _official_conv(x, d, key, upsample=False):
    """DepthDecoder's convK (ReflectionPad, conv, BN eps 1e-3, ELU) and deconvK (Upsample x2 first)."""
    conv, bn = (2, 3) if upsample else (1, 2)
    if upsample:
        x = F.interpolate(x, scale_factor=2, mode="nearest")
    x = F.conv2d(F.pad(x, (1, 1, 1, 1), mode="reflect"), d[f"{key}.{conv}.weight"], d[f"{key}.{conv}.bias"])
    x = F.batch_norm(x, d[f"{key}.{bn}.running_mean"], d[f"{key}.{bn}.running_var"], d[f"{key}.{bn}.weight"],
                     d[f"{key}.{bn}.bias"], training=False, eps=1e-3)
    return F.elu(x)


def _official_depth(d, p2_to_p6):
    feats = list(reversed(p2_to_p6))
    x = _official_conv(_official_conv(feats[0], d, "conv1"), d, "deconv1", True)
    for k in (2, 3, 4, 5):
        x = _official_conv(torch.cat([_official_conv(feats[k - 1], d, f"conv{k}"), x], 1), d, f"deconv{k}", True)
    x = F.conv2d(F.pad(x, (1, 1, 1, 1), mode="reflect"), d["depth_pred.1.weight"], d["depth_pred.1.bias"])
    return torch.sigmoid(x)


@pytest.mark.slow
def test_the_depth_decoder_is_the_official_one(imported, release):
    gen = torch.Generator().manual_seed(1)
    levels = [torch.randn(2, 256, 2 * 2 ** (4 - i), 3 * 2 ** (4 - i), generator=gen) for i in range(5)]  # P2..P6
    model = imported.model.eval()
    with torch.no_grad():
        ours = model.depth({"0": levels[0], "1": levels[1], "2": levels[2], "3": levels[3], "pool": levels[4]},
                           (64, 96))[0]
    torch.testing.assert_close(ours, _official_depth(release[1]["depth"], levels), rtol=1e-4, atol=1e-5)


def _official_pose(p, centre_prev_next):
    x = torch.cat(centre_prev_next, 1)
    for k in (1, 2, 3):
        x = F.relu(F.conv2d(x, p[f"vo_conv{k}.0.weight"], p[f"vo_conv{k}.0.bias"]))
    x = F.conv2d(x, p["vo_conv4.weight"], p["vo_conv4.bias"]).mean(3).mean(2)
    out = 0.01 * x.view(-1, 2, 1, 6)
    return out[..., :3], out[..., 3:]


def _monodepth_matrix(axisangle, translation):
    """monodepth2's transformation_from_parameters(invert=False): translate after rotating, M = T @ R."""
    angle = axisangle.norm(dim=-1, keepdim=True)
    k = axisangle / angle
    K = torch.zeros(axisangle.shape[0], 3, 3)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - K.transpose(1, 2)
    R = torch.linalg.matrix_exp(K * angle[..., None])
    M = torch.eye(4).repeat(axisangle.shape[0], 1, 1)
    M[:, :3, :3], M[:, :3, 3] = R, translation
    return M


@pytest.mark.slow
def test_the_pose_decoder_is_the_official_one_in_its_frame_order(imported, release):
    gen = torch.Generator().manual_seed(2)
    prev, centre, nxt = (torch.randn(2, 256, 20, 22, generator=gen) for _ in range(3))
    with torch.no_grad():
        ours = imported.model.predict_pose({"0": torch.stack([prev, centre, nxt], 1)})  # our batch order
        axisangle, translation = _official_pose(release[1]["pose"], [centre, prev, nxt])  # frame_ids [0, -1, 1]
    torch.testing.assert_close(ours["axisangle"], axisangle[:, :, 0], rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(ours["translation"], translation[:, :, 0], rtol=1e-4, atol=1e-7)
    for i in (0, 1):  # i = 0 is frame -1, i = 1 frame +1, both invert=False: they map centre points into the source
        torch.testing.assert_close(ours["T"][:, i], _monodepth_matrix(axisangle[:, i, 0], translation[:, i, 0]),
                                   rtol=1e-4, atol=1e-6)


# --- maskrcnn-benchmark's COCO model ---------------------------------------------------------------------------

@pytest.mark.slow
def test_the_coco_checkpoint_imports_for_train_maskrcnn_weights(tmp_path):
    tensors = fake_coco(tmp_path / "coco.pth")
    res = cli("import-weights", "maskrcnn-benchmark", tmp_path / "coco.pth", "--out", tmp_path / "mrcnn.pth")
    assert res.exit_code == 0, res.output
    model = build_maskrcnn("resnet50", weights=str(tmp_path / "mrcnn.pth"), encoder="maskrcnn-benchmark")
    state = model.state_dict()
    assert torch.equal(state["backbone.fpn.layer_blocks.3.0.weight"], tensors["backbone.fpn.fpn_layer4.weight"])
    assert torch.equal(state["roi_heads.box_predictor.cls_score.weight"][90],
                       tensors["roi_heads.box.predictor.cls_score.weight"][80])
    with pytest.raises(ValueError, match="maskrcnn-benchmark weights"):
        build_maskrcnn("resnet50", weights=str(tmp_path / "mrcnn.pth"))  # torchvision's semantics would misread them
    from simvodis_data.model.official import network_fields
    assert network_fields(None, str(tmp_path / "mrcnn.pth"), None, None) == {"encoder": "maskrcnn-benchmark",
                                                                             "input_norm": "simvodis"}
    assert network_fields(None, "coco", None, None) == {"encoder": "torchvision", "input_norm": "imagenet"}
    assert network_fields(None, str(tmp_path / "mrcnn.pth"), None, "bgr255")["input_norm"] == "bgr255"
    with pytest.raises(ValueError, match="holds maskrcnn-benchmark weights"):
        network_fields(None, str(tmp_path / "mrcnn.pth"), "torchvision", None)
    with pytest.raises(ValueError, match="--init takes the network"):
        network_fields(tmp_path / "any.pt", "coco", "torchvision", None)


# --- bad input is one line, exit 2 ------------------------------------------------------------------------------

def _refused(args, out: Path, where: str, what: str) -> None:
    res = cli("import-weights", *args, "--out", out)
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert where in lines[0] and what in lines[0], lines[0]
    assert not out.exists() and not list(out.parent.glob(f".{out.name}*"))


class Evil:
    def __reduce__(self):
        return (print, ("pickled code ran",))


@pytest.mark.slow
def test_bad_input_is_one_line_exit_2_and_no_output(release, tmp_path):
    folder, files = release
    out = tmp_path / "out.pt"
    _refused(("simvodis", tmp_path / "none"), out, "none", "no such folder")
    (tmp_path / "partial").mkdir()
    torch.save(files["encoder"], tmp_path / "partial" / "encoder.pth")
    _refused(("simvodis", tmp_path / "partial"), out, "depth.pth", "no such file")
    _refused(("maskrcnn-benchmark", tmp_path / "missing.pth"), out, "missing.pth", "no such file")
    # torchvision's own COCO file given as maskrcnn-benchmark's
    torch.save(build_maskrcnn("resnet18", pretrained=False).state_dict(), tmp_path / "tv.pth")
    _refused(("maskrcnn-benchmark", tmp_path / "tv.pth"), out, "tv.pth", "torchvision's own weights")
    # a pickle that is not plain tensors: refused by weights_only, never run
    torch.save({"model": Evil()}, tmp_path / "evil.pth")
    _refused(("maskrcnn-benchmark", tmp_path / "evil.pth"), out, "evil.pth", "not a file of plain tensors")
    # a shape that does not fit, named by key
    bad = dict(files["depth"])
    bad["deconv3.2.weight"] = torch.zeros(128, 128, 3, 3)
    (tmp_path / "shape").mkdir()
    for name in ("encoder", "pose"):
        torch.save(files[name], tmp_path / "shape" / f"{name}.pth")
    torch.save(bad, tmp_path / "shape" / "depth.pth")
    _refused(("simvodis", tmp_path / "shape"), out, "depth.pth", "depth.up.2.1.weight")
    coco = {"module." + k: v for k, v in fake_maskrcnn(1).items()}
    coco["module.backbone.body.layer1.0.conv2.weight"] = torch.zeros(64, 64, 1, 1)
    torch.save({"model": coco, "iteration": 1}, tmp_path / "coco.pth")
    _refused(("maskrcnn-benchmark", tmp_path / "coco.pth"), out, "coco.pth", "backbone.body.layer1.0.conv2.weight")
    _refused(("torchvision", tmp_path / "coco.pth"), out, "KIND", "simvodis or maskrcnn-benchmark")


@pytest.mark.slow
def test_a_key_missing_or_left_over_is_named(release, tmp_path):
    folder, files = release
    for name in ("depth", "pose"):
        torch.save(files[name], tmp_path / f"{name}.pth")
    enc = dict(files["encoder"])
    del enc["maskrcnn.roi_heads.mask.feature_extractor.mask_fcn2.bias"]
    torch.save(enc, tmp_path / "encoder.pth")
    _refused(("simvodis", tmp_path), tmp_path / "o.pt", "encoder.pth", "roi_heads.mask_head.1.0.bias")
    enc = dict(files["encoder"], **{"maskrcnn.roi_heads.keypoint.predictor.weight": torch.zeros(1)})
    torch.save(enc, tmp_path / "encoder.pth")
    _refused(("simvodis", tmp_path), tmp_path / "o.pt", "encoder.pth", "roi_heads.keypoint.predictor.weight")
    torch.save(files["encoder"], tmp_path / "encoder.pth")
    torch.save(dict(files["pose"], **{"vo_conv5.weight": torch.zeros(1)}), tmp_path / "pose.pth")
    _refused(("simvodis", tmp_path), tmp_path / "o.pt", "pose.pth", "vo_conv5.weight")
    torch.save(files["pose"], tmp_path / "pose.pth")
    depth = dict(files["depth"])
    del depth["depth_pred.1.bias"]
    torch.save(depth, tmp_path / "depth.pth")
    _refused(("simvodis", tmp_path), tmp_path / "o.pt", str(tmp_path), "missing depth.head.1.bias")


# --- end to end on the demo's generated data -------------------------------------------------------------------

@pytest.mark.slow
def test_import_then_eval_infer_and_fine_tune(tmp_path):
    from simvodis_data.pipeline.cli.demo import DEMO_SIZE, demo_mix
    from simvodis_data.pipeline.ingest.run import IngestOptions, ingest
    from simvodis_data.pipeline.fixtures.tum import write_tum

    fake_release(tmp_path / "release", height=DEMO_SIZE[1], width=DEMO_SIZE[0], winner=True)
    ckpt = tmp_path / "simvodis.pt"
    res = cli("import-weights", "simvodis", tmp_path / "release", "--out", ckpt)
    assert res.exit_code == 0, res.output
    seq = write_tum(tmp_path / "raw_test", frames=6, freiburg=1, name="gen", seed=1)
    ingest("tum", [seq], tmp_path / "test_data", IngestOptions(size=DEMO_SIZE, split="test", allow_no_triplets=True),
           progress=False)
    res = cli("eval", "depth", "--split", "tum", "--data", tmp_path / "test_data", "--checkpoint", ckpt,
              "--out", tmp_path / "eval", "--device", "cpu", "--quiet")
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text())
    res = cli("infer", tmp_path / "test_data" / "tum", "--sequence", seq.name, "--checkpoint", ckpt,
              "--out", tmp_path / "infer", "--triplet-dt", "0.05", "--score", "0.5", "--device", "cpu", "--quiet")
    assert res.exit_code == 0, res.output
    annotations = json.loads((tmp_path / "infer" / "detections.json").read_text())["annotations"]
    assert annotations and {a["category_id"] for a in annotations} == {COCO_IDS[WINNER - 1]}  # a COCO id, not 12
    # fine-tune one step from the import, on the demo's mix
    mix_dir = demo_mix(tmp_path, 24, echo=lambda line: None, progress=False)
    res = cli("train", "--mix", mix_dir, "--out", tmp_path / "run", "--init", ckpt, "--epochs", 1,
              "--max-steps", 1, "--batch-size", 1, "--workers", 0, "--device", "cpu", "--quiet")
    assert res.exit_code == 0, res.output
    from simvodis_data.pipeline.evaluate.predict import Predictor
    assert Predictor.load(checkpoint=ckpt, device="cpu").size == DEMO_SIZE  # eval feeds the size it trained at
    tuned = load_trained(find_checkpoint(run=tmp_path / "run"))
    start = load_trained(ckpt)
    assert tuned.step == 1 and tuned.config.encoder == "maskrcnn-benchmark"
    before, after = start.model.state_dict(), tuned.model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before if k.startswith("maskrcnn."))  # frozen, kept
    assert not torch.equal(before["depth.head.1.weight"], after["depth.head.1.weight"])  # it trained


@pytest.mark.slow
def test_what_the_official_code_could_not_have_written_is_refused(release, tmp_path):
    folder, files = release
    out = tmp_path / "out.pt"

    def variant(name: str, **changes) -> Path:
        where = tmp_path / name
        where.mkdir()
        for part in ("encoder", "depth", "pose"):
            if part in changes:
                torch.save(dict(files[part], **changes[part]), where / f"{part}.pth")
            else:  # unchanged: the release's own file (a 170 MB encoder written once)
                (where / f"{part}.pth").symlink_to(folder / f"{part}.pth")
        return where

    depth_weight = next(k for k, _ in LAYOUT["depth"] if k.endswith("weight"))
    cases = [
        (variant("huge", encoder={"height": 32000000, "width": 32000000}), "encoder.pth", "from 32 to 8192"),
        (variant("int64", depth={depth_weight: files["depth"][depth_weight].long()}), "depth.pth", "torch.int64"),
        (variant("half", pose={"vo_conv2.0.weight": files["pose"]["vo_conv2.0.weight"].half()}), "pose.pth",
         "torch.float16"),
        (variant("nan", depth={depth_weight: torch.full_like(files["depth"][depth_weight], math.nan)}),
         "depth.pth", "NaN"),
        (variant("one", pose={"vo_conv2.0.weight": files["pose"]["vo_conv2.0.weight"][..., :1, :1].contiguous()}),
         "pose.pth", "1x1 kernel"),
    ]
    for where, name, why in cases:
        _refused(("simvodis", where), out, name, why)
    # --out naming a folder, or one of the files the import reads: refused, the file unchanged
    before = (folder / "encoder.pth").read_bytes()
    for target, why in ((tmp_path, "is a folder"), (folder / "encoder.pth", "a file this import reads")):
        res = cli("import-weights", "simvodis", folder, "--out", target)
        lines = res.stderr.strip().splitlines()
        assert res.exit_code == 2 and len(lines) == 1 and why in lines[0], res.output
    assert (folder / "encoder.pth").read_bytes() == before
