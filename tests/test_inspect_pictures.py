"""Pictures that explain themselves: depth images carry a colour bar in metres (or 1/depth where that is what they
show), preview.png and the eval panels title their rows and columns, top views have axes in metres or network
units, and infer's overlay labels are legible and apart at 320x96. What a picture says is read back by recording
the text it draws."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from simvodis_data.model import records
from simvodis_data.pipeline.infer import outputs as infer_outputs
from simvodis_data.pipeline.cli import inspect
from simvodis_data.core import pictures
from simvodis_data.pipeline.evaluate import report


@pytest.fixture
def drawn(monkeypatch) -> list[str]:
    """Every text the pictures draw, in order."""
    texts: list[str] = []
    original = pictures.put_text

    def record(img, text, *args, **kwargs):
        texts.append(text)
        original(img, text, *args, **kwargs)

    monkeypatch.setattr(pictures, "put_text", record)
    monkeypatch.setattr(infer_outputs, "put_text", record)
    return texts


def test_inverse_colour_bars_are_ticked_in_metres():
    ticks = pictures.bar_ticks(1 / 80, 1 / 0.5, inverse=True, count=4)
    assert len(ticks) >= 3 and all(abs(place - 1 / value) < 1e-12 for place, value in ticks)
    assert [v for _, v in ticks] == sorted(v for _, v in ticks) and ticks[0][1] == 0.5
    assert pictures.bar_ticks(0, 0.5, inverse=False, count=5) == [(v, v) for v in (0, 0.2, 0.4)]


def test_a_colour_bar_runs_from_the_brightest_colour_at_the_top(drawn):
    bar = pictures.colour_bar(200, 0.0, 1.0, "depth m")
    lut = cv2.applyColorMap(np.array([[0, 255]], np.uint8), cv2.COLORMAP_MAGMA)[0]
    np.testing.assert_array_equal(bar[pictures.TEXT_HEIGHT, 8], lut[1])
    np.testing.assert_array_equal(bar[200 - 7, 8], lut[0])
    assert drawn[0] == "depth m" and "0.4" in drawn and "0.2" in drawn


def test_eval_depth_panel_titles_its_rows_and_bars_them_in_metres(drawn):
    h, w = 60, 200
    gt = np.tile(np.linspace(1, 10, w, dtype=np.float32), (h, 1))
    panel = report.depth_panel(np.zeros((h, w, 3), np.uint8), gt, gt * 1.1, gt > 0, "worst: x  abs_rel 0.100")
    row = round(h * report.PANEL_WIDTH / w)
    assert panel.shape == (pictures.TEXT_HEIGHT * 5 + 4 * row, report.PANEL_WIDTH + pictures.BAR_WIDTH, 3)
    titles = [t for t in drawn if not t.replace(".", "").isdigit()]
    assert titles == ["image", "depth m", "ground truth (black: none)", "depth m", "prediction (scaled as evaluated)",
                      "rel. err", "|error| / ground truth", "worst: x  abs_rel 0.100"]
    ticks = [float(t) for t in drawn[drawn.index("ground truth (black: none)") - 5:drawn.index("ground truth (black: none)")]
             if t.replace(".", "").isdigit()]
    assert ticks and all(1.0 <= v <= 10.0 for v in ticks)  # metres within the ground truth's range


def test_preview_titles_the_triplets_columns_and_depth(tum_store, tmp_path, drawn):
    out = inspect.preview(tum_store, count=2, out=tmp_path / "preview.png")
    sheet = cv2.imread(str(out))
    W, H = 640, 192
    assert sheet.shape == (2 * (3 * pictures.TEXT_HEIGHT + 2 * H + 6), 3 * W, 3)
    assert [t for t in drawn if t.startswith(("t-k", "t ", "t+k"))][:3] == [
        f"{name} frame {i}" for name, i in zip(("t-k", "t", "t+k"), _first_triplet(tum_store))]
    assert drawn.count("depth m") == 2 and drawn.count("depth of t (black: unknown)") == 2


def _first_triplet(store):
    import pyarrow.parquet as pq

    t = pq.read_table(store / "triplets.parquet").to_pandas().iloc[0]
    return int(t.prev), int(t.center), int(t.next)


def test_top_views_are_in_metres_or_network_units(drawn):
    t = np.linspace(0, 6, 30)
    track = np.stack([np.sin(t), 0 * t, t], 1)
    pictures.top_view({"ground truth": track}, "m", "eval pose")
    assert "x (m)" in drawn and "z (m)" in drawn and "6" in drawn
    drawn.clear()
    poses = np.tile(np.eye(4), (30, 1, 1))
    poses[:, :3, 3] = track
    infer_outputs.camera_top_view(poses)
    assert "x (network units)" in drawn and "z (network units)" in drawn and "x (m)" not in drawn


def test_infer_labels_at_320x96_are_legible_and_apart(drawn):
    H, W = 96, 320
    scale = pictures.display_scale(H)
    boxes = [(30, 20, 90, 60), (34, 22, 120, 70), (38, 24, 300, 50), (36, 21, 100, 90)]  # corners close together
    masks = np.zeros((len(boxes), H, W), bool)
    for m, (x0, y0, x1, y1) in zip(masks, boxes):
        m[y0:y1, x0:x1] = True
    dets = {"masks": masks, "boxes": np.array(boxes, float), "labels": np.array([1, 62, 3, 44]),
            "scores": np.array([0.9, 0.5, 0.3, 0.2])}
    overlay = infer_outputs.draw_overlay(np.zeros((H, W, 3), np.uint8), dets, scale)
    assert scale == 2 and overlay.shape == (2 * H, 2 * W, 3)
    assert drawn == ["person 0.90", "chair 0.50", "car 0.30", "bottle 0.20"]
    rects = infer_outputs.place_labels([tuple(2 * v for v in b) for b in boxes], drawn, 2 * W, 2 * H)
    for i, (x, y, w, h) in enumerate(rects):
        assert 0 <= x and x + w <= 2 * W and 0 <= y and y + h <= 2 * H and h >= 14
        for (x2, y2, w2, h2) in rects[:i]:
            assert not (x < x2 + w2 and x2 < x + w and y < y2 + h2 and y2 < y + h), "labels overlap"


def test_infer_depth_pictures_have_a_1_over_depth_bar(drawn):
    picture = infer_outputs.depth_picture(np.full((96, 320), 2.0, np.float32) + np.arange(320) / 100, 2)
    assert picture.shape == (192, 640 + pictures.BAR_WIDTH, 3) and drawn[0] == "1/depth"


def test_training_report_titles_frames_and_disparity(drawn):
    panels = [records.depth_panel(torch.zeros(3, 64, 160, dtype=torch.uint8), torch.rand(64, 160)) for _ in range(3)]
    image = records.report_image([{"step": 1, "loss": 0.3}, {"step": 2, "loss": 0.2}], [], panels)
    assert image.shape[1] == 960
    assert drawn.count("validation frame") == 3 and drawn.count("1/depth") == 3
