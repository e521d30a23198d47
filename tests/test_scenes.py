"""The scene generator's painted rooms and streets: the same geometry as the wave-textured ones, surfaces that
show their boundaries, and brightness that does not depend on the viewpoint (so the warp test still holds)."""
from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr

from warping import triplet_error
from simvodis_data.pipeline.fixtures.render import cluttered_room, handheld_path, render, street_scene
from simvodis_data.pipeline.fixtures.tum import write_tum
from simvodis_data.pipeline.ingest.run import IngestOptions, ingest

K = np.array([[60.0, 0, 47.5], [0, 60.0, 35.5], [0, 0, 1]])


def _views(scene, c2w):
    return render(scene, K, (96, 72), c2w)


def test_painting_keeps_the_geometry_and_colours_the_surfaces():
    c2w = handheld_path(np.array([1.0]), 3)[0]
    waves_rgb, waves_depth = _views(cluttered_room(3), c2w)
    painted_rgb, painted_depth = _views(cluttered_room(3, painted=True), c2w)
    np.testing.assert_array_equal(painted_depth, waves_depth)
    assert np.abs(painted_rgb.astype(int) - waves_rgb).mean() > 10
    # the wave texture averages to grey on every surface; painted surfaces differ from each other in colour
    assert np.ptp(painted_rgb.reshape(-1, 3).mean(0)) > np.ptp(waves_rgb.reshape(-1, 3).mean(0))


def test_painted_blocks_are_lit_from_above():
    # each block has one colour, so its faces differ only by the light: tops (-y, y points down) brightest,
    # undersides among the darkest
    for block in cluttered_room(5, painted=True).boxes[1:]:
        top, bottom, sides = block.paint[2].sum(), block.paint[3].sum(), block.paint[[0, 1, 4, 5]].sum(1)
        assert top > sides.max() and bottom <= sides.min() < sides.max(), block.paint


def test_painted_street_keeps_the_geometry():
    c2w = np.eye(4)
    c2w[:3, 3] = [0.0, 0.0, 10.0]
    waves_rgb, waves_depth = _views(street_scene(2, length=60.0), c2w)
    painted_rgb, painted_depth = _views(street_scene(2, length=60.0, painted=True), c2w)
    np.testing.assert_array_equal(painted_depth, waves_depth)
    assert not np.array_equal(painted_rgb, waves_rgb)


@pytest.mark.slow  # renders five 640x480 frames
def test_warp_reproduces_a_painted_room(tmp_path):
    """A face's brightness is fixed in the world: warping with the true pose reproduces the centre frame."""
    seq = write_tum(tmp_path / "raw", frames=5, freiburg=3, name="painted", seed=7, layout="painted", fps=10.0)
    ingest("tum", [seq], tmp_path / "data", IngestOptions(size=(256, 80), triplet_dt=0.1), progress=False)
    group = zarr.open_group(str(tmp_path / "data" / "tum" / "store.zarr"), mode="r")[seq.name]
    trips = pq.read_table(tmp_path / "data" / "tum" / "triplets.parquet").to_pandas()
    assert len(trips) >= 2
    offset = np.eye(4)
    offset[0, 3] = 0.05
    for row in trips.itertuples():
        good = triplet_error(group, row.prev, row.center, row.next)
        bad = triplet_error(group, row.prev, row.center, row.next, pose_offset=offset)
        assert good < 4.0, f"warp error {good:.2f} grey levels with the true pose"
        assert bad > 3 * good, f"a 5 cm pose error should show: {bad:.2f} vs {good:.2f}"
