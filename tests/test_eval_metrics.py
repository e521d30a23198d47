"""Depth metrics and snippet ATE against hand-computed cases (issue 11's "must hold" list)."""
from __future__ import annotations

import numpy as np
import pytest

from simvodis_data.pipeline.evaluate import metrics
from simvodis_data.pipeline.evaluate.trajectory_error import compute_ate, snippet_ates, snippet_positions
from simvodis_data.core.trajectory import steps_from_poses


def test_median_scaled_hand_case():
    scores, ratio = metrics.score_image(np.array([1.0, 2.0, 4.0]), np.array([1.0, 1.0, 1.0]))
    assert ratio == 2.0  # median(gt) / median(pred)
    assert scores["abs_rel"] == pytest.approx(0.5)  # |1-2|/1, 0, |4-2|/4 -> 1.5 / 3
    assert scores["a1"] == scores["a2"] == scores["a3"] == pytest.approx(1 / 3)  # ratios 2, 1, 2; 1.25^3 < 2
    assert scores["sq_rel"] == pytest.approx((1 + 0 + 4 / 4) / 3)
    assert scores["rmse"] == pytest.approx(np.sqrt((1 + 0 + 4) / 3))
    assert scores["rmse_log"] == pytest.approx(np.sqrt((np.log(0.5) ** 2 + np.log(2) ** 2) / 3))


def test_without_median_scaling_and_with_a_factor_and_the_cap():
    gt = np.array([10.0, 20.0, 90.0])
    scores, ratio = metrics.score_image(gt, np.array([5.0, 10.0, 45.0]), median_scaling=False, scale_factor=2.0)
    assert ratio is None  # 2 x pred = gt, except 90 m: the prediction is clamped to the 80 m cap
    assert scores["abs_rel"] == pytest.approx((10 / 90) / 3)
    scores, _ = metrics.score_image(gt, np.array([5.0, 10.0, 45.0]), median_scaling=False, cap=100.0, scale_factor=2.0)
    assert scores["abs_rel"] == pytest.approx(0.0)


def test_log10_and_no_deltas():
    scores, _ = metrics.score_image(np.array([1.0, 10.0]), np.array([10.0, 10.0]), median_scaling=False, log10=True,
                                    deltas=False)
    assert scores["rmse_log"] == pytest.approx(np.sqrt(0.5)) and "a1" not in scores


def test_garg_crop_of_a_kitti_map():
    rows, cols = metrics.garg_crop((375, 1242))
    assert (rows.start, rows.stop, cols.start, cols.stop) == (153, 371, 44, 1197)


def test_images_are_averaged_not_pooled():
    a = metrics.score_image(np.full(1000, 10.0), np.full(1000, 10.0), median_scaling=False)[0]
    b = metrics.score_image(np.array([10.0]), np.array([20.0]), median_scaling=False)[0]
    summary = metrics.summarise([a, b], [1.0, 3.0])
    assert summary["metrics"]["abs_rel"] == pytest.approx(0.5)  # pooled over pixels it would be ~0.001
    assert summary["ratios"] == {"median": 2.0, "std": pytest.approx(np.std([0.5, 1.5])), "count": 2}


def test_compute_ate_hand_cases():
    gt = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    assert compute_ate(gt, np.array([[0, 0, 0], [0.5, 0, 0], [1, 0, 0]], float))[0] == pytest.approx(0.0, abs=1e-12)
    ate, scale = compute_ate(gt, np.array([[0, 0, 0], [1, 1, 0], [2, 0, 0]], float))
    assert scale == pytest.approx(5 / 6) and ate == pytest.approx(np.sqrt(30 / 36) / 3)


def test_snippets_start_at_every_frame_and_shrink_at_the_end():
    rng = np.random.default_rng(0)
    G = np.tile(np.eye(4), (8, 1, 1))
    G[:, :3, 3] = np.cumsum(rng.normal(0, 1, (8, 3)), 0)
    steps = steps_from_poses(G)
    ates, scales = snippet_ates(steps, steps, 5)
    assert len(ates) == 7 and np.allclose(ates, 0, atol=1e-12) and np.allclose(scales, 1)
    assert len(snippet_positions(steps[5:9])) == 3  # the snippet at step 5: two steps left, three points
    wrong = steps.copy()
    wrong[6, :3, 3] += [0.5, 0, 0]  # one step wrong by a known amount: only the snippets holding it move
    ates, _ = snippet_ates(wrong, steps, 5)
    assert np.allclose(ates[:3], 0, atol=1e-12) and (ates[3:] > 0).all()
