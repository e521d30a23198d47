import pytest
import torch

from simvodis_data.model.losses import LossConfig, combine_reprojection, compute_losses, photometric_error, smoothness, ssim
from simvodis_data.model.synthetic import plane_batch


def test_ssim_identical_images_is_zero():
    x = torch.rand(1, 3, 8, 8, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(ssim(x, x), torch.zeros_like(x), atol=1e-6)


def test_ssim_constant_patches_hand_computed():
    a, b, c1 = 0.2, 0.6, 0.01 ** 2
    x, y = torch.full((1, 1, 5, 5), a), torch.full((1, 1, 5, 5), b)
    # Zero variance: SSIM reduces to the luminance term (2ab + c1) / (a^2 + b^2 + c1).
    expected = (1 - (2 * a * b + c1) / (a * a + b * b + c1)) / 2
    assert torch.allclose(ssim(x, y), torch.full_like(x, expected), atol=1e-4)


def test_ssim_uses_reflection_padding_and_3x3_windows():
    # A single bright column in x; y is x shifted. With reflection padding the border pixel's
    # window holds the column twice (it is mirrored), so SSIM there is computable by hand.
    x = torch.zeros(1, 1, 3, 3)
    x[..., 1] = 1.0
    y = torch.zeros(1, 1, 3, 3)
    mu_x = 1 / 3                           # centre window: one bright column of three
    sigma_x = 1 / 3 - mu_x ** 2
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    expected_centre = (1 - (c1 * c2) / ((mu_x ** 2 + c1) * (sigma_x + c2))) / 2
    assert ssim(x, y)[0, 0, 1, 1].item() == pytest.approx(expected_centre, rel=1e-4)
    mu_corner = 2 / 3                      # reflection mirrors the bright column into the window
    sigma_corner = 2 / 3 - mu_corner ** 2
    expected_corner = (1 - (c1 * c2) / ((mu_corner ** 2 + c1) * (sigma_corner + c2))) / 2
    assert ssim(x, y)[0, 0, 0, 0].item() == pytest.approx(expected_corner, rel=1e-4)


def test_photometric_error_mix():
    x, y = torch.full((1, 3, 4, 4), 0.2), torch.full((1, 3, 4, 4), 0.6)
    l1 = 0.4
    assert torch.allclose(photometric_error(x, y, use_ssim=False), torch.full((1, 1, 4, 4), l1))
    expected = 0.85 * ssim(x, y).mean() + 0.15 * l1
    assert torch.allclose(photometric_error(x, y), torch.full((1, 1, 4, 4), expected.item()))


def test_smoothness_hand_computed():
    disp = torch.tensor([[[[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]]]])  # mean 2 -> normalised 0.5, 1, 1.5
    flat = torch.zeros(1, 3, 2, 3)
    # |dx| = 0.5 everywhere, dy = 0; weights exp(0) = 1.
    assert smoothness(disp, flat).item() == pytest.approx(0.5)
    edge = flat.clone()
    edge[..., 2:] = 1.0                      # an image edge between columns 1 and 2
    expected = (0.5 + 0.5 * torch.exp(torch.tensor(-1.0)).item()) / 2
    assert smoothness(disp, edge).item() == pytest.approx(expected, rel=1e-5)
    assert smoothness(torch.full((1, 1, 2, 3), 3.0), edge).item() == 0.0


def test_automask_and_min_reprojection_hand_cases():
    reproj = torch.tensor([[0.1, 0.5], [0.3, 0.2]]).view(1, 2, 1, 2)    # (B, sources, H, W)
    identity = torch.tensor([[0.2, 0.05], [0.4, 0.6]]).view(1, 2, 1, 2)
    loss, mask = combine_reprojection(reproj, identity)
    # pixel 0: warped prev 0.1 beats everything; pixel 1: unwarped prev 0.05 wins -> masked out
    assert torch.allclose(loss, torch.tensor([[[0.1, 0.05]]]), atol=1e-4)
    assert mask.tolist() == [[[True, False]]]
    loss, mask = combine_reprojection(reproj, None)
    assert torch.allclose(loss, torch.tensor([[[0.1, 0.2]]]))
    assert mask.all()
    loss, _ = combine_reprojection(reproj, None, min_reprojection=False)
    assert torch.allclose(loss, torch.tensor([[[0.2, 0.35]]]))
    loss, mask = combine_reprojection(reproj, identity, min_reprojection=False)
    assert torch.allclose(loss, torch.tensor([[[0.2, 0.325]]]), atol=1e-4)
    assert mask.tolist() == [[[True, False]]]


def _true_outputs(batch, cfg, scales=1, shift=0.0):
    """Network-like outputs from ground truth (disparity inverting disp_to_depth)."""
    min_disp, max_disp = 1 / cfg.max_depth, 1 / cfg.min_depth
    disp = (1 / batch["depth"] - min_disp) / (max_disp - min_disp)
    poses = batch["poses"]
    T = torch.stack([torch.linalg.inv(poses[:, 0]) @ poses[:, 1],
                     torch.linalg.inv(poses[:, 2]) @ poses[:, 1]], 1)
    T[..., 0, 3] += shift
    disps = [torch.nn.functional.interpolate(disp, scale_factor=0.5 ** s) if s else disp
             for s in range(scales)]
    return {"disp": disps, "T": T}


@pytest.mark.parametrize("cfg", [LossConfig(), LossConfig(no_automask=True),
                                 LossConfig(no_min_reprojection=True, no_automask=True),
                                 LossConfig(no_ssim=True), LossConfig(scales=4)],
                         ids=["default", "no_automask", "no_min", "no_ssim", "scales4"])
def test_true_pose_gives_near_zero_loss_perturbed_clearly_larger(cfg):
    batch = plane_batch(2, 48, 96, motion=(0.15, 0.0, 0.4))
    images = batch["frames"].float() / 255
    good = compute_losses(images, _true_outputs(batch, cfg, cfg.scales), batch["K"],
                          batch["inv_K"], cfg)
    bad = compute_losses(images, _true_outputs(batch, cfg, cfg.scales, shift=0.1), batch["K"],
                         batch["inv_K"], cfg)
    assert good["photometric"] < 0.02
    assert bad["photometric"] > 2 * good["photometric"]
    if cfg.scales == 1:
        expected = good["photometric"] + cfg.smoothness_weight * good["smoothness"]
        assert torch.allclose(good["loss"], expected)


def test_scales_mismatch_is_an_error():
    batch = plane_batch(1, 32, 64)
    out = _true_outputs(batch, LossConfig())
    with pytest.raises(ValueError):
        compute_losses(batch["frames"].float() / 255, out, batch["K"], batch["inv_K"],
                       LossConfig(scales=4))
