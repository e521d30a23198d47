"""The quirks of the real files each adapter reads, one test each, read the way the dataset's own tools read them.

Where tests/data/real holds a real file showing the quirk, the test reads it (or a copy changed only where the
quirk needs it); elsewhere the file is the layout the dataset's own exporter writes. Quirks tested beside their
adapter: KITTI raw's nanosecond timestamps.txt (test_kitti.py::test_real_timestamps), ScanNet's -inf poses
(test_scannet.py::test_timestamps_and_lost_pose, ::test_exporter_folders)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr

from conftest import cli
from simvodis_data.adapters import malaga, sevenscenes, tum
from simvodis_data.adapters.kitti_odometry import read_poses
from simvodis_data.core.errors import InputError
from simvodis_data.pipeline.fixtures.malaga import write_malaga
from simvodis_data.pipeline.fixtures.render import indoor_path
from simvodis_data.pipeline.fixtures.scannet import write_scannet
from simvodis_data.core.trajectory import read_kitti, read_tum


def _with_repeat(real: Path, out: Path) -> tuple[Path, int, str]:
    """The real fr1/xyz groundtruth.txt with its 101st pose repeated under the same stamp and a changed tx, as the
    benchmark's own fr2/desk groundtruth.txt repeats 1311868229.5760 (lines 10862-10863)."""
    lines = real.read_text().split("\n")
    k = next(i for i, l in enumerate(lines) if not l.startswith("#")) + 100
    fields = lines[k].split()
    fields[1] = f"{float(fields[1]) + 0.25:.4f}"
    lines.insert(k + 1, " ".join(fields))
    out.write_text("\n".join(lines))
    return out, k + 2, fields[0]


def test_tum_repeated_timestamp_keeps_the_later_line(real_samples, tmp_path, capsys):
    """fr2/desk's quirk on the real fr1/xyz file: the adapter and `eval trajectory`'s reader both keep the later
    line (associate.py's dict) and each says so in one warning line with the count and the line."""
    path, line, stamp = _with_repeat(real_samples / "tum" / "freiburg1_xyz-groundtruth.txt", tmp_path / "gt.txt")
    t_real, gt_real = tum.read_groundtruth(real_samples / "tum" / "freiburg1_xyz-groundtruth.txt")
    capsys.readouterr()
    t, gt = tum.read_groundtruth(path)
    t2, poses = read_tum(path)
    err = capsys.readouterr().err.splitlines()
    want = (f"warning: {path}:{line}: 1 line repeats an earlier timestamp (first {float(stamp):.6f}): the later "
            "line of each is kept, as the TUM tools read them")
    assert err == [want, want]
    k = int(np.flatnonzero(t == float(stamp))[0])
    np.testing.assert_array_equal(t, t_real)
    np.testing.assert_array_equal(t2, t_real)
    assert gt[k, 0] == pytest.approx(gt_real[k, 0] + 0.25) and poses[k][0, 3] == gt[k, 0]
    np.testing.assert_array_equal(np.delete(gt, k, 0), np.delete(gt_real, k, 0))


def test_tum_unsorted_file_is_sorted(real_samples, tmp_path):
    """associate.py sorts what it reads: two real lines swapped read as the real file."""
    lines = (real_samples / "tum" / "freiburg1_xyz-groundtruth.txt").read_text().split("\n")
    lines[10], lines[11] = lines[11], lines[10]
    (tmp_path / "gt.txt").write_text("\n".join(lines))
    t_real, gt_real = tum.read_groundtruth(real_samples / "tum" / "freiburg1_xyz-groundtruth.txt")
    t, gt = tum.read_groundtruth(tmp_path / "gt.txt")
    np.testing.assert_array_equal(t, t_real)
    np.testing.assert_array_equal(gt, gt_real)
    np.testing.assert_array_equal(read_tum(tmp_path / "gt.txt")[0], t_real)


def test_sevenscenes_poses_with_tabs_crlf_and_three_digit_exponents(real_samples):
    """All 12 real pose.txt files (`9.3817085e-001\\t...\\r\\n`) parse to rigid camera-to-world matrices; KinectFusion's
    rotations are orthonormal to ~1e-4 only, inside the 1e-3 rotation rule."""
    paths = sorted((real_samples / "7scenes" / "stairs").glob("seq-*/frame-*.pose.txt"))
    assert len(paths) == 12
    for path in paths:
        raw = path.read_bytes()
        assert b"\t" in raw and raw.count(b"\r\n") == 4 and b"e-00" in raw
        pose = sevenscenes.read_pose(path)
        first = raw.split(b"\r\n")[0].split(b"\t")[0].strip()
        assert pose[0, 0] == float(first.decode())
        R = pose[:3, :3]
        assert np.abs(R.T @ R - np.eye(3)).max() < 1e-3 and np.linalg.det(R) > 0
        assert pose[3].tolist() == [0, 0, 0, 1]


def test_kitti_real_poses_pass_the_rotation_rule_and_a_broken_one_is_one_line(real_samples, tmp_path):
    """The real 00.txt (9-digit rotations, not exactly orthonormal) reads both as odometry poses and as an
    eval trajectory; the same file with one line's 3x3 part zeroed is refused at that line by both."""
    real = real_samples / "kitti_odometry" / "00.txt"
    np.testing.assert_array_equal(read_poses(real), read_kitti(real))
    lines = real.read_text().split("\n")
    fields = lines[99].split()
    for i in (0, 1, 2, 4, 5, 6, 8, 9, 10):
        fields[i] = "0"
    lines[99] = " ".join(fields)
    (tmp_path / "00.txt").write_text("\n".join(lines))
    for reader in (read_poses, read_kitti):
        with pytest.raises(InputError, match=r"00\.txt:100: the 3x3 part is not a rotation"):
            reader(tmp_path / "00.txt")


def test_malaga_folder_named_as_the_extracts_readme_names_it(tmp_path):
    """The README of the extracts names the image folders `<extract>_rectified_a=0_<W>x<H>_Images` (the zips
    unpack without `a=0_`): both are found, with the camera-params file of that size."""
    root = write_malaga(tmp_path, frames=3, size=(160, 120), right=False)
    extract = root / "malaga-urban-dataset-extract-02"
    plain = extract / "malaga-urban-dataset-extract-02_rectified_160x120_Images"
    src, = malaga.discover([root], {})
    plain.rename(extract / "malaga-urban-dataset-extract-02_rectified_a=0_160x120_Images")
    named, = malaga.discover([root], {})
    assert named.camera.size == src.camera.size == (160, 120) and len(named.frames) == 3
    np.testing.assert_array_equal(named.camera.K, src.camera.K)
    assert [f.timestamp for f in named.frames] == [f.timestamp for f in src.frames]


def test_scannet_export_with_frame_skip_keeps_the_frame_numbers_time(tmp_path):
    """ScanNet's exporter (SensReader reader.py --frame_skip N) names each file by its .sens frame number: 0, N, 2N,
    ... The frames are N / 30 s apart, not 1 / 30: their poses are those of frame number / 30 s."""
    folder = write_scannet(tmp_path / "raw", frames=7, name="scene0003_00", color_size=(96, 72), depth_size=(48, 36),
                           export=True)
    for i in (1, 2, 4, 5):  # --frame_skip 3 exports 0, 3, 6
        for sub, ext in (("color", "jpg"), ("depth", "png"), ("pose", "txt")):
            (folder / sub / f"{i}.{ext}").unlink()
    res = cli("ingest", "scannet", folder, "--out", tmp_path / "out", "--size", "96x72", "--scheduler", "threads",
              "--quiet", "--allow-no-triplets")
    assert res.exit_code == 0, res.output
    group = zarr.open_group(str(tmp_path / "out" / "scannet" / "store.zarr"), mode="r")["scene0003_00"]
    np.testing.assert_allclose(group["timestamp"][:], [0, 0.1, 0.2])
    np.testing.assert_allclose(group["pose"][:], indoor_path(np.array([0, 3, 6]) / 30), atol=1e-5)
