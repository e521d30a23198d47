"""TUM RGB-D ingest: geometry (the warp test), real files, bad input, interruption, the CLI."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr

from simvodis_data.adapters import tum
from simvodis_data.adapters.base import InputError
from simvodis_data.pipeline.ingest.run import IngestOptions, StoreExistsError, ingest
from warping import triplet_error
from conftest import shifted

SEQ = "rgbd_dataset_freiburg1_gen"


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "simvodis_data.pipeline.cli", *map(str, args)], capture_output=True, text=True)


# --- geometry ----------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("size,fit", [((640, 192), "crop"), ((640, 192), "resize"), ((416, 128), "crop"), ((416, 128), "resize")])
def test_warp_reproduces_centre_frame(tum_sequence, tmp_path, size, fit):
    ingest("tum", [tum_sequence], tmp_path, IngestOptions(size=size, fit=fit, triplet_dt=0.1), progress=False)
    group = zarr.open_group(str(tmp_path / "tum" / "store.zarr"), mode="r")[SEQ]
    trips = pq.read_table(tmp_path / "tum" / "triplets.parquet").to_pandas()
    assert len(trips) >= 10
    for row in trips.iloc[[0, len(trips) // 2, -1]].itertuples():
        good = triplet_error(group, row.prev, row.center, row.next)
        bad = triplet_error(group, row.prev, row.center, row.next, pose_offset=shifted(0.05))
        # Squashing 480 rows into 192 blurs vertically, so "resize" reproduces less exactly than "crop";
        # the mean is dominated by occlusion edges either way (the median error is under 1.5 grey levels).
        assert good < (4.0 if fit == "crop" else 8.0), f"warp error {good:.2f} grey levels with the true pose"
        assert bad > 5 * good, f"a 5 cm pose error should show: {bad:.2f} vs {good:.2f}"


def test_stored_K_projects_scene_points(tum_store):
    """A world point projected with the stored K and pose lands where the stored depth says it is."""
    group = zarr.open_group(str(tum_store / "store.zarr"), mode="r")[SEQ]
    K = np.array(group.attrs["K"])
    depth = group["depth"][5].astype(np.float64) * group["depth"].attrs["scale"]
    c2w = group["pose"][5]
    v, u = 100, 300
    point_cam = depth[v, u] * (np.linalg.inv(K) @ [u, v, 1.0])
    world = c2w[:3, :3] @ point_cam + c2w[:3, 3]
    # the same point seen from frame 9: project and compare with frame 9's depth there
    c2w9 = group["pose"][9]
    p9 = np.linalg.inv(c2w9)[:3] @ np.append(world, 1)
    uv = (K @ p9)[:2] / p9[2]
    d9 = group["depth"][9].astype(np.float64) * group["depth"].attrs["scale"]
    assert abs(d9[int(round(uv[1])), int(round(uv[0]))] - p9[2]) < 0.02


def test_manifests_and_attributes(tum_store, tum_sequence):
    frames = pq.read_table(tum_store / "frames.parquet").to_pandas()
    trips = pq.read_table(tum_store / "triplets.parquet").to_pandas()
    info = json.loads((tum_store / "ingest.json").read_text())
    group = zarr.open_group(str(tum_store / "store.zarr"), mode="r")[SEQ]
    assert len(frames) == 40 == group["rgb"].shape[0] == info["counts"]["frames"]
    assert group["rgb"].shape == (40, 192, 640, 3) and group["depth"].dtype == np.uint16
    assert list(frames.columns) == ["dataset", "sequence", "frame", "timestamp", "source_rgb", "split"]
    assert list(trips.columns) == ["dataset", "sequence", "prev", "center", "next", "dt_prev", "dt_next", "split", "environment"]
    assert set(frames.split) == {"train"} and set(trips.environment) == {"indoor"}
    assert np.all(np.abs(trips.dt_prev - 0.1) <= 0.03) and np.all(np.abs(trips.dt_next - 0.1) <= 0.03)
    assert Path(frames.source_rgb[0]).parent == tum_sequence / "rgb"
    attrs = group.attrs
    assert attrs["native_size"] == [640, 480] and attrs["fit"] == "crop" and attrs["environment"] == "indoor"
    assert attrs["distortion"] == list(tum.CALIBRATION["freiburg1"][1])
    np.testing.assert_allclose(np.array(attrs["K"])[1, 2], 255.313989 - 144)  # 480 -> 192 rows: crop 144 off the top
    assert info["sequences"][SEQ]["checksums"] == attrs["checksums"]
    assert group["rgb"].shards == (32, 192, 640, 3) and group["rgb"].chunks == (1, 192, 640, 3)


def test_static_triplets_dropped(tmp_path):
    """A camera that does not move gives no triplets: not a success (issue 16), and the error says why."""
    from simvodis_data.pipeline.fixtures.tum import write_tum

    seq = write_tum(tmp_path / "raw", frames=12, freiburg=3, name="still")
    gt = seq / "groundtruth.txt"
    lines = gt.read_text().splitlines()
    first_pose = lines[3].split()[1:]
    gt.write_text("\n".join(lines[:3] + [" ".join([l.split()[0], *first_pose]) for l in lines[3:]]) + "\n")
    with pytest.raises(InputError, match=r"still: gives no triplets: 12 frames, .* dropped 6 as static"):
        ingest("tum", [seq], tmp_path / "out", IngestOptions(triplet_dt=0.1), progress=False)
    assert not (tmp_path / "out" / "tum" / "ingest.json").exists()


# --- real files ------------------------------------------------------------------------------------------


def test_real_groundtruth_parses_and_interpolates(real_samples):
    t, gt = tum.read_groundtruth(real_samples / "tum" / "freiburg1_xyz-groundtruth.txt")
    assert len(t) == 3000 and gt.shape == (3000, 7)
    np.testing.assert_allclose(gt[0], [1.3563, 0.6305, 1.6380, 0.6132, 0.5962, -0.3311, -0.3986])
    mid = (t[0] + t[1]) / 2
    pose = tum.interpolate_poses(t, gt, np.array([t[0], mid]))
    np.testing.assert_allclose(pose[0, :3, 3], [1.3563, 0.6305, 1.6380])
    np.testing.assert_allclose(pose[1, :3, 3], (gt[0, :3] + gt[1, :3]) / 2)
    np.testing.assert_allclose(np.linalg.det(pose[:, :3, :3]), 1.0, atol=1e-9)


def test_real_timestamps_associate(real_samples):
    """The real fr1/xyz rgb and depth timestamps: every rgb frame finds its listed depth partner."""
    rows = [l.split() for l in (real_samples / "tum" / "fr1_xyz-associations.txt").read_text().splitlines() if l.strip()]
    t_rgb = np.array([float(r[0]) for r in rows])
    t_depth = np.array(sorted(float(r[2]) for r in rows))
    match = tum.associate(t_rgb, t_depth)
    assert np.all(match >= 0)
    np.testing.assert_allclose(t_depth[match], [float(r[2]) for r in rows])
    t, gt = tum.read_groundtruth(real_samples / "tum" / "freiburg1_xyz-groundtruth.txt")
    poses = tum.interpolate_poses(t, gt, t_rgb)
    # The real groundtruth has one 0.11 s hole (mocap dropout): the frames inside it get no pose.
    gap = np.argmax(np.diff(t))
    assert np.diff(t)[gap] > tum.GT_MAX_GAP
    inside = (t_rgb > t[gap]) & (t_rgb < t[gap + 1])
    unknown = ~np.isfinite(poses).all(axis=(1, 2))
    assert inside.sum() == 4 and np.array_equal(unknown, inside)


def test_real_frames_decode(real_samples, tmp_path):
    folder = tmp_path / "rgbd_dataset_freiburg1_real"
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    shutil.copy(real_samples / "tum" / "TUM_color.png", folder / "rgb" / "1305031102.175304.png")
    shutil.copy(real_samples / "tum" / "TUM_depth.png", folder / "depth" / "1305031102.160407.png")
    (folder / "rgb.txt").write_text("# color images\n# file: 'x.bag'\n# timestamp filename\n1305031102.175304 rgb/1305031102.175304.png\n")
    (folder / "depth.txt").write_text("# depth maps\n# file: 'x.bag'\n# timestamp filename\n1305031102.160407 depth/1305031102.160407.png\n")
    shutil.copy(real_samples / "tum" / "freiburg1_xyz-groundtruth.txt", folder / "groundtruth.txt")
    src = tum.load_sequence(folder)
    data = src.read(src.frames[0])
    raw = cv2.imread(str(real_samples / "tum" / "TUM_depth.png"), cv2.IMREAD_UNCHANGED)
    assert data.image.shape == (480, 640, 3) and data.depth.dtype == np.float32
    np.testing.assert_allclose(data.depth[240, 320], raw[240, 320] / 5000.0)
    pose = src.frames[0].pose
    assert np.isfinite(pose).all() and abs(np.linalg.det(pose[:3, :3]) - 1) < 1e-9


# --- bad input -------------------------------------------------------------------------------------------


@pytest.fixture
def broken(tum_sequence, tmp_path):
    """A fresh copy of the generated sequence to damage."""
    dst = tmp_path / tum_sequence.name
    shutil.copytree(tum_sequence, dst)
    return dst


def _rows(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _damage_missing(seq: Path) -> tuple[str, str]:
    name = _rows(seq / "rgb.txt")[10].split()[1]
    (seq / name).unlink()
    return name, "missing"


def _damage_truncated(seq: Path) -> tuple[str, str]:
    name = _rows(seq / "rgb.txt")[12].split()[1]
    data = (seq / name).read_bytes()
    (seq / name).write_bytes(data[: len(data) // 3])
    return name, "truncated"


def _damage_depth8(seq: Path) -> tuple[str, str]:
    name = _rows(seq / "depth.txt")[8].split()[1]
    cv2.imwrite(str(seq / name), np.zeros((480, 640), np.uint8))
    return name, "16-bit"


def _damage_gt7(seq: Path) -> tuple[str, str]:
    lines = _rows(seq / "groundtruth.txt")
    lines[20] = " ".join(lines[20].split()[:7])
    (seq / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return "groundtruth.txt:21", "expected 8 fields, found 7"


def _quaternion(value: str):
    def damage(seq: Path) -> tuple[str, str]:
        lines = _rows(seq / "groundtruth.txt")
        fields = lines[15].split()
        fields[4:8] = [value] * 4
        lines[15] = " ".join(fields)
        (seq / "groundtruth.txt").write_text("\n".join(lines) + "\n")
        return "groundtruth.txt:16", "not of unit length"
    damage.__name__ = f"_damage_quaternion_{value}"
    return damage


def _listed(name: str):
    def damage(seq: Path) -> tuple[str, str]:
        lines = _rows(seq / "rgb.txt")
        stamp = lines[9].split()[0]
        lines[9] = f"{stamp} {name}"
        (seq / "rgb.txt").write_text("\n".join(lines) + "\n")
        return "rgb.txt:10", "does not lie inside"
    damage.__name__ = f"_damage_listed_{name}"
    return damage


def _damage_header_only(seq: Path) -> tuple[str, str]:
    (seq / "rgb.txt").write_text("\n".join(_rows(seq / "rgb.txt")[:3]) + "\n")
    return "rgb.txt", "lists no frames"


@pytest.mark.slow
@pytest.mark.parametrize("damage", [_damage_missing, _damage_truncated, _damage_depth8, _damage_gt7,
                                    _quaternion("0"), _quaternion("1e200"), _listed("/etc/hostname"),
                                    _listed("../outside.png"), _listed("rgb/../../outside.png"), _damage_header_only])
def test_bad_input_one_line_error(broken, tmp_path, damage):
    where, what = damage(broken)
    res = run_cli("ingest", "tum", broken, "--out", tmp_path / "out", "--quiet")
    assert res.returncode == 2
    err = res.stderr.strip().splitlines()
    assert len(err) == 1, res.stderr
    assert err[0].startswith("error: ") and where in err[0] and what in err[0], err[0]
    assert not (tmp_path / "out" / "tum" / "ingest.json").exists()


@pytest.mark.slow
def test_skip_bad_frames(broken, tmp_path):
    _damage_missing(broken)
    _damage_truncated(broken)
    info = ingest("tum", [broken], tmp_path / "out", IngestOptions(triplet_dt=0.1, on_error="skip"), progress=False)
    assert info["counts"]["skipped_frames"] == 2 and info["counts"]["frames"] == 38
    group = zarr.open_group(str(tmp_path / "out" / "tum" / "store.zarr"), mode="r")[broken.name]
    frames = pq.read_table(tmp_path / "out" / "tum" / "frames.parquet").to_pandas()
    assert group["rgb"].shape[0] == 38 == len(frames)
    assert np.all(np.diff(group["timestamp"][:]) > 0)
    # the compacted frames still line up with their timestamps and poses: the warp test holds
    trips = pq.read_table(tmp_path / "out" / "tum" / "triplets.parquet").to_pandas()
    row = trips.iloc[len(trips) // 2]
    assert triplet_error(group, row.prev, row.center, row.next) < 4.0


@pytest.mark.slow
def test_repeated_and_unsorted_lines_read_as_the_tum_tools_read_them(broken, tmp_path):
    """groundtruth.txt repeating a stamp (as fr2/desk's does) and rgb.txt with two lines swapped and one repeated:
    the later line of a repeat wins, each file gives one warning line, the lines are sorted, and nothing is lost,
    --on-error skip or not."""
    gt = _rows(broken / "groundtruth.txt")
    body = [k for k, line in enumerate(gt) if not line.startswith("#")]
    repeat = gt[body[30]].split()
    repeat[1] = f"{float(repeat[1]) + 1e-4:.4f}"  # the later line's pose: it must be the one kept
    gt.insert(body[30] + 1, " ".join(repeat))
    (broken / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    rgb = _rows(broken / "rgb.txt")
    rgb[6], rgb[7] = rgb[7], rgb[6]
    rgb.insert(12, rgb[11])  # the same frame listed twice
    (broken / "rgb.txt").write_text("\n".join(rgb) + "\n")
    res = run_cli("ingest", "tum", broken, "--out", tmp_path / "out", "--quiet", "--triplet-dt", "0.1",
                  "--on-error", "skip")
    assert res.returncode == 0, res.stderr
    assert res.stderr.splitlines() == [
        f"warning: {broken / 'rgb.txt'}:13: 1 line repeats an earlier timestamp (first {rgb[11].split()[0]}): "
        "the later line of each is kept, as the TUM tools read them",
        f"warning: {broken / 'groundtruth.txt'}:{body[30] + 2}: 1 line repeats an earlier timestamp (first "
        f"{float(repeat[0]):.6f}): the later line of each is kept, as the TUM tools read them"], res.stderr
    frames = pq.read_table(tmp_path / "out" / "tum" / "frames.parquet").to_pandas()
    assert len(frames) == 40 and np.all(np.diff(frames.timestamp) > 0)
    t, poses = tum.read_groundtruth(broken / "groundtruth.txt")
    k = int(np.flatnonzero(t == float(repeat[0]))[0])
    assert len(t) == len(body) and poses[k, 0] == float(repeat[1])


def test_complete_store_is_not_overwritten(tum_sequence, tum_store, tmp_path):
    out = tum_store.parent
    before = (tum_store / "ingest.json").read_text()
    with pytest.raises(StoreExistsError):
        ingest("tum", [tum_sequence], out, IngestOptions(triplet_dt=0.1), progress=False)
    res = run_cli("ingest", "tum", tum_sequence, "--out", out, "--triplet-dt", "0.1", "--quiet")
    assert res.returncode == 2 and "--overwrite" in res.stderr
    assert (tum_store / "ingest.json").read_text() == before


def test_unknown_camera_needs_intrinsics(broken, tmp_path):
    renamed = broken.rename(broken.parent / "my_own_rgbd_sequence")
    with pytest.raises(InputError, match="--intrinsics"):
        ingest("tum", [renamed], tmp_path / "out", progress=False)
    info = ingest("tum", [renamed], tmp_path / "out",
                  IngestOptions(extra={"intrinsics": "500,500,320,240"}, triplet_dt=0.1), progress=False)
    K = np.array(zarr.open_group(str(tmp_path / "out" / "tum" / "store.zarr"))[renamed.name].attrs["K"])
    np.testing.assert_allclose(K, [[500, 0, 320], [0, 500, 240 - 144], [0, 0, 1]])
    assert info["counts"]["frames"] == 40


@pytest.mark.slow
def test_interrupted_ingest_reruns_to_a_complete_store(tum_sequence, tum_store, tmp_path, monkeypatch):
    """A crash halfway leaves no ingest.json; the rerun finishes and equals an uninterrupted ingest."""
    second = tmp_path / "raw" / "rgbd_dataset_freiburg1_two"
    shutil.copytree(tum_sequence, second)
    real_load = tum.load_sequence

    def crashing_load(folder, intrinsics=None):
        src = real_load(folder, intrinsics)
        if folder.name.endswith("two"):
            read = src.read

            def read_until(ref):
                if ref is src.frames[35]:
                    raise KeyboardInterrupt  # as if killed mid-write
                return read(ref)

            src.read = read_until
        return src

    out = tmp_path / "out"
    monkeypatch.setattr(tum, "load_sequence", crashing_load)
    with pytest.raises(KeyboardInterrupt):
        ingest("tum", [tum_sequence, second], out, IngestOptions(triplet_dt=0.1, workers=1), progress=False)
    assert not (out / "tum" / "ingest.json").exists()
    monkeypatch.setattr(tum, "load_sequence", real_load)
    info = ingest("tum", [tum_sequence, second], out, IngestOptions(triplet_dt=0.1), progress=False)
    clean = json.loads((tum_store / "ingest.json").read_text())
    for name in (SEQ, second.name):
        assert info["sequences"][name]["checksums"] == clean["sequences"][SEQ]["checksums"]
    assert info["counts"]["frames"] == 80


@pytest.mark.slow
def test_cli_ingest_and_inspect(tum_sequence, tmp_path):
    res = run_cli("ingest", "tum", tum_sequence, "--out", tmp_path, "--size", "416x128", "--triplet-dt", "0.1")
    assert res.returncode == 0, res.stderr
    assert "40 frames" in res.stdout and "frame/s" in res.stderr  # the progress bar
    res = run_cli("inspect", tmp_path / "tum")
    assert res.returncode == 0, res.stderr
    assert SEQ in res.stdout and "416x128" in res.stdout
    preview = cv2.imread(str(tmp_path / "tum" / "preview.png"))
    assert preview is not None and preview.shape[1] == 3 * 416
    res = run_cli("ingest", "--list")
    assert res.returncode == 0 and "tum" in res.stdout


@pytest.mark.slow
def test_ingest_tables_without_pandas(tum_sequence, tmp_path):
    """Importing pandas (which pa.array and pq.read_table do) cost every ingest 0.3 s of its serial end."""
    code = ("import sys; from simvodis_data.pipeline.ingest.run import IngestOptions, ingest; "
            f"ingest('tum', [{str(tum_sequence)!r}], {str(tmp_path)!r}, IngestOptions(size=(416, 128), triplet_dt=0.1), "
            "progress=False); print('pandas' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split()[-1] == "False"
    frames = pq.read_table(tmp_path / "tum" / "frames.parquet")
    assert frames.column("sequence").to_pylist() == [SEQ] * 40 and frames.column("frame").to_pylist() == list(range(40))
    assert str(frames.schema.field("timestamp").type) == "double"


def test_ingest_table_columns_round_trip():
    from simvodis_data.pipeline.ingest.run import _table

    t = _table({"s": ["a", "", "é/ü"], "i": np.array([1, -2, 3]), "f": np.arange(6.0)[::2]})
    assert t.column("s").to_pylist() == ["a", "", "é/ü"] and t.column("i").to_pylist() == [1, -2, 3]
    assert t.column("f").to_pylist() == [0.0, 2.0, 4.0]  # a strided view, copied
    empty = _table({"s": [], "i": np.zeros(0, np.int64), "f": np.zeros(0)})
    assert empty.schema == t.schema and empty.num_rows == 0
    with pytest.raises(TypeError):
        _table({"b": np.array([True, False])})
