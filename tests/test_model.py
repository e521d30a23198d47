import pytest
import torch

from simvodis_data.model.network import ModelConfig, SimVODIS, build_maskrcnn
from simvodis_data.core.errors import UsageError

H, W, B = 64, 128, 2


def _model(**kw) -> SimVODIS:
    torch.manual_seed(0)
    return SimVODIS(ModelConfig(backbone="resnet18", pretrained=False, **kw))


@pytest.fixture(scope="module")
def model():
    return _model()


@pytest.fixture(scope="module")
def frames():
    return torch.randint(0, 256, (B, 3, 3, H, W), dtype=torch.uint8,
                         generator=torch.Generator().manual_seed(0))


def test_outputs_shapes_and_dtypes(model, frames):
    heads = model.maskrcnn.roi_heads
    heads.score_thresh, heads.detections_per_img = 0.0, 5  # random weights score low; keep a few
    try:
        with torch.no_grad():
            out = model(frames)
    finally:
        heads.score_thresh, heads.detections_per_img = 0.05, 100
    assert len(out["disp"]) == 1 and out["disp"][0].shape == (B, 1, H, W)
    assert ((out["disp"][0] >= 0) & (out["disp"][0] <= 1)).all()
    assert out["depth"].shape == (B, 1, H, W) and out["depth"].dtype == torch.float32
    assert ((out["depth"] >= 0.1 - 1e-5) & (out["depth"] <= 100.0 + 1e-3)).all()
    assert out["axisangle"].shape == out["translation"].shape == (B, 2, 3)
    T = out["T"]
    assert T.shape == (B, 2, 4, 4) and T.dtype == torch.float32
    assert torch.allclose(T[..., :3, :3] @ T[..., :3, :3].transpose(-1, -2),
                          torch.eye(3).expand(B, 2, 3, 3), atol=1e-5)
    assert torch.equal(T[..., :3, 3], out["translation"])
    dets = out["detections"]
    assert len(dets) == B
    for d in dets:
        n = d["boxes"].shape[0]
        assert n > 0
        assert d["boxes"].shape == (n, 4) and d["boxes"].dtype == torch.float32
        assert d["labels"].shape == (n,) and d["labels"].dtype == torch.int64
        assert d["scores"].shape == (n,)
        assert d["masks"].shape == (n, 1, H, W)
        # Boxes are in the centre frame's pixels, not the 2x-upsampled encoder input.
        assert (d["boxes"][:, [0, 2]] <= W).all() and (d["boxes"][:, [1, 3]] <= H).all()


@pytest.mark.slow
def test_backbone_runs_once_and_detections_use_its_features(model, frames):
    calls, seen = [], {}
    h1 = model.maskrcnn.backbone.register_forward_hook(
        lambda m, args, out: calls.append((args[0].shape, {k: v.clone() for k, v in out.items()})))
    h2 = model.maskrcnn.rpn.register_forward_pre_hook(
        lambda m, args: seen.update({k: v.clone() for k, v in args[1].items()}))
    try:
        with torch.no_grad():
            model(frames)
    finally:
        h1.remove()
        h2.remove()
    assert len(calls) == 1
    shape, feats = calls[0]
    assert shape == (3 * B, 3, 2 * H, 2 * W)   # all frames in one call, upsampled 2x
    for k, v in feats.items():
        centre = v.view(B, 3, *v.shape[1:])[:, 1]
        assert torch.equal(seen[k], centre)


def test_preprocess_uses_imagenet_rgb_statistics(model):
    frames = torch.zeros(1, 3, 3, 4, 4, dtype=torch.uint8)
    frames[:, :, 0] = 255                                   # pure red
    x = model.preprocess(frames)
    mean, std = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
    expected = [(1 - mean[0]) / std[0], -mean[1] / std[1], -mean[2] / std[2]]
    assert x.shape == (3, 3, 8, 8)
    assert torch.allclose(x[0, :, 0, 0], torch.tensor(expected), atol=1e-5)


def test_encoder_frozen_and_in_eval_mode(model):
    model.train()
    assert not model.maskrcnn.training and not model.maskrcnn.backbone.training
    assert not any(p.requires_grad for p in model.maskrcnn.parameters())
    assert all(p.requires_grad for p in model.pose.parameters())
    assert all(p.requires_grad for p in model.depth.parameters())


@pytest.mark.slow
def test_gradients_reach_branches_only(model, frames):
    model.zero_grad()
    out = model(frames[:1], detect=False)
    (out["depth"].mean() + out["translation"].sum()).backward()
    assert model.pose.net[0].weight.grad is not None
    assert model.depth.head[1].weight.grad is not None
    assert all(p.grad is None for p in model.maskrcnn.parameters())
    assert out["detections"] is None


@pytest.mark.slow
def test_finetune_encoder_trains_backbone_only():
    m = _model(finetune_encoder=True, pose_kernels=(3, 3, 3, 3))
    assert all(p.requires_grad for p in m.maskrcnn.backbone.parameters())
    assert not any(p.requires_grad for p in m.maskrcnn.roi_heads.parameters())
    out = m(torch.zeros(1, 3, 3, H, W, dtype=torch.uint8), detect=False)
    out["depth"].mean().backward()
    assert m.maskrcnn.backbone.fpn.layer_blocks[0][0].weight.grad is not None


@pytest.mark.slow
def test_batch_norm_encoder_trains_its_statistics_from_random_weights():
    """encoder_norm="batch": trainable BatchNorm2d in the backbone (random FrozenBatchNorm is the identity), its
    statistics updated by training steps; refused where it cannot mean that (pretrained weights, a frozen backbone)."""
    m = _model(finetune_encoder=True, encoder_norm="batch", pose_kernels=(3, 3, 3, 3))
    bn = m.maskrcnn.backbone.body.bn1
    assert isinstance(bn, torch.nn.BatchNorm2d) and bn.weight.requires_grad
    m(torch.randint(0, 255, (2, 3, 3, H, W), dtype=torch.uint8), detect=False)
    assert int(bn.num_batches_tracked) == 1 and float(bn.running_mean.abs().sum()) > 0
    with pytest.raises(UsageError, match="finetune_encoder"):
        _model(encoder_norm="batch")
    with pytest.raises(UsageError, match="random weights"):
        SimVODIS(ModelConfig(backbone="resnet18", pretrained=True, maskrcnn_weights="x.pth", encoder_norm="batch",
                             finetune_encoder=True))


@pytest.mark.slow
@pytest.mark.parametrize("kw, n_disp", [({"pose_level": "p3", "pose_kernels": (3, 3, 3, 3)}, 1),
                                        ({"pose_kernels": (7, 5, 3, 7), "scales": 4}, 4)],
                         ids=["p3", "paper_kernels_scales4"])
def test_options(kw, n_disp, frames):
    m = _model(**kw)
    with torch.no_grad():
        out = m(frames, detect=False)
    assert out["T"].shape == (B, 2, 4, 4)
    assert [tuple(d.shape[-2:]) for d in out["disp"]] == [(H // 2 ** s, W // 2 ** s)
                                                          for s in range(n_disp)]


def test_too_small_input_is_a_clear_error(model):
    with pytest.raises(ValueError, match="too small"):
        model(torch.zeros(1, 3, 3, 32, 64, dtype=torch.uint8), detect=False)


def test_missing_coco_weights_explain_how_to_get_them(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    with pytest.raises(FileNotFoundError, match="maskrcnn_resnet50_fpn_coco"):
        build_maskrcnn("resnet50", pretrained=True, weights="coco")


@pytest.mark.slow
def test_weights_from_state_dict_file(tmp_path):
    torch.manual_seed(1)
    source = build_maskrcnn("resnet18", pretrained=False)
    path = tmp_path / "mrcnn.pth"
    torch.save(source.state_dict(), path)
    torch.manual_seed(2)
    loaded = build_maskrcnn("resnet18", pretrained=True, weights=str(path))
    for a, b in zip(source.state_dict().values(), loaded.state_dict().values()):
        assert torch.equal(a, b)


@pytest.mark.slow
def test_resnet50_layout_matches_torchvision_coco_model():
    # The COCO checkpoint is saved from maskrcnn_resnet50_fpn with FrozenBatchNorm (no
    # num_batches_tracked); our builder must produce exactly that key/shape layout.
    from torchvision.models.detection import maskrcnn_resnet50_fpn
    ours = build_maskrcnn("resnet50", pretrained=False).state_dict()
    ref = {k: v for k, v in maskrcnn_resnet50_fpn(weights=None, weights_backbone=None)
           .state_dict().items() if not k.endswith("num_batches_tracked")}
    assert ours.keys() == ref.keys()
    assert all(ours[k].shape == ref[k].shape for k in ref)
