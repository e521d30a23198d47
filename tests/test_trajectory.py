"""Trajectory steps, chaining and files: the conventions infer and eval pose rely on."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from simvodis_data.core.trajectory import chain_camera_to_world, steps_from_poses, steps_from_triplets, write_kitti, write_tum


def _poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    G = np.tile(np.eye(4), (n, 1, 1))
    G[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, (n, 3))).as_matrix()
    G[:, :3, 3] = rng.normal(0, 2, (n, 3))
    return G


def test_chained_steps_give_the_trajectory_relative_to_the_first_frame():
    G = _poses(7)
    np.testing.assert_allclose(chain_camera_to_world(steps_from_poses(G)), np.linalg.inv(G[0]) @ G, atol=1e-9)


def test_triplet_poses_pair_without_an_off_by_one():
    """Ground-truth triplet poses (what a perfect network predicts) give back every step, the first included."""
    G = _poses(6, seed=1)
    centres = np.arange(1, 5)
    prev = np.linalg.inv(G[centres - 1]) @ G[centres]   # T_prev_centre: centre points into the previous camera
    nxt = np.linalg.inv(G[centres + 1]) @ G[centres]    # T_next_centre
    np.testing.assert_allclose(steps_from_triplets(prev, nxt), steps_from_poses(G), atol=1e-9)


def test_files_hold_camera_to_world_rows(tmp_path):
    G = _poses(4, seed=2)
    write_tum(tmp_path / "t.tum", np.arange(4) * 0.1 + 5, G, comment="scale: the network's units")
    write_kitti(tmp_path / "t.kitti", G)
    rows = [line.split() for line in (tmp_path / "t.tum").read_text().splitlines() if not line.startswith("#")]
    tum = np.array(rows, float)
    np.testing.assert_allclose(tum[:, 1:4], G[:, :3, 3], rtol=1e-8)
    np.testing.assert_allclose(Rotation.from_quat(tum[:, 4:]).as_matrix(), G[:, :3, :3], atol=1e-8)
    kitti = np.loadtxt(tmp_path / "t.kitti").reshape(-1, 3, 4)
    np.testing.assert_allclose(kitti, G[:, :3, :4], rtol=1e-8, atol=1e-12)
