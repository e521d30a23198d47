import math

import torch

from simvodis_data.model.geometry import axis_angle_to_matrix, backproject, disp_to_depth, pixel_grid, project, transformation_from_parameters, warp
from simvodis_data.model.synthetic import intrinsics, plane_triplet


def test_backproject_project_round_trip():
    g = torch.Generator().manual_seed(0)
    K = intrinsics(12, 20).expand(2, 3, 3)
    depth = 0.5 + 10 * torch.rand(2, 1, 12, 20, generator=g)
    points = backproject(depth, torch.linalg.inv(K))
    assert torch.allclose(points[:, 2], depth.reshape(2, -1))  # z-depth, not ray length
    pix = project(points, K)
    assert torch.allclose(pix, pixel_grid(12, 20)[:2].expand(2, 2, -1), atol=1e-3)


def test_project_applies_rigid_transform():
    K = intrinsics(10, 10)[None]
    point = torch.tensor([[[0.0], [0.0], [4.0]]])
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = 1.0  # move 1 m to the right of the camera: x = cx + fx * 1 / 4
    pix = project(point, K, T)
    assert torch.allclose(pix[0, :, 0], torch.tensor([K[0, 0, 2] + K[0, 0, 0] / 4, K[0, 1, 2]]))


def test_axis_angle_to_matrix_known_rotation():
    rot = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2]))
    expected = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert torch.allclose(rot, expected, atol=1e-6)
    assert torch.allclose(axis_angle_to_matrix(torch.zeros(3)), torch.eye(3))


def test_axis_angle_matrix_is_a_rotation_by_the_angle():
    g = torch.Generator().manual_seed(1)
    vec = torch.randn(64, 3, generator=g)
    vec = vec / vec.norm(dim=-1, keepdim=True) * torch.rand(64, 1, generator=g) * 3.0
    rot = axis_angle_to_matrix(vec)
    assert torch.allclose(rot @ rot.transpose(-1, -2), torch.eye(3).expand(64, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(rot), torch.ones(64), atol=1e-5)
    angle = torch.acos(((rot.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    assert torch.allclose(angle, vec.norm(dim=-1), atol=1e-4)
    assert torch.allclose(rot @ vec[..., None], vec[..., None], atol=1e-5)  # the axis is what stays


def test_rotation_gradient_finite_at_zero():
    vec = torch.zeros(1, 3, requires_grad=True)
    axis_angle_to_matrix(vec).sum().backward()
    assert torch.isfinite(vec.grad).all()


def test_transformation_from_parameters_layout():
    aa, t = torch.tensor([[0.1, -0.2, 0.3]]), torch.tensor([[1.0, 2.0, 3.0]])
    T = transformation_from_parameters(aa, t)
    assert torch.allclose(T[0, :3, :3], axis_angle_to_matrix(aa)[0])
    assert torch.equal(T[0, :3, 3], t[0])
    assert torch.equal(T[0, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]))


def test_disp_to_depth_range():
    _, depth = disp_to_depth(torch.tensor([0.0, 1.0]), 0.1, 100.0)
    assert torch.allclose(depth, torch.tensor([100.0, 0.1]))


def test_warp_with_true_geometry_reproduces_centre():
    # Camera moving forward along z past a slanted plane: the previous (rear) frame sees every
    # point of the centre frame.
    t = plane_triplet(40, 80, motion=(0.1, 0.05, 0.4), normal=(0.3, 0.0, 1.0), offset=5.0)
    images = t["frames"].float()[None] / 255
    T = (torch.linalg.inv(t["poses"][0]) @ t["poses"][1])[None]
    warped = warp(images[:, 0], t["depth"][None], T, t["K"][None], t["inv_K"][None])
    error = (warped - images[:, 1]).abs().mean()
    unwarped = (images[:, 0] - images[:, 1]).abs().mean()
    assert error < 0.01
    assert error < unwarped / 10
