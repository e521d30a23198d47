"""Ingest straight from the archives as published (adapters/archives.py): the store's arrays equal those from
the unpacked folder, for TUM's .tgz, KITTI's zips, 7-Scenes' zips of zips, local, on S3 (moto) and over HTTP
with range requests; hostile archives stop with one line naming archive:member and exit 2."""
from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from simvodis_data.adapters import archives
from simvodis_data.adapters.base import InputError
from simvodis_data.adapters.files import read_bytes
from simvodis_data.pipeline.cli.main import app
from simvodis_data.pipeline.fixtures import archives as packs
from simvodis_data.pipeline.fixtures.http import Faults, serve
from simvodis_data.pipeline.ingest.run import IngestOptions, ingest

OPTIONS = IngestOptions(size=(160, 48), triplet_dt=0.1, scheduler="threads")


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def arrays(data: Path, dataset: str) -> dict[str, np.ndarray]:
    root = zarr.open_group(str(data / dataset / "store.zarr"), mode="r")
    return {f"{seq}/{name}": root[seq][name][...] for seq in sorted(root.group_keys())
            for name in sorted(root[seq].array_keys())}


def same_arrays(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key], equal_nan=True), key


@pytest.fixture(scope="module")
def tum(tmp_path_factory):
    """A short TUM sequence, its store from the folder, and the folder packed as .tgz and .zip."""
    from simvodis_data.pipeline.fixtures.tum import write_tum

    root = tmp_path_factory.mktemp("tum")
    seq = write_tum(root / "raw", frames=12, freiburg=1)
    ingest("tum", [seq], root / "from_folder", OPTIONS, progress=False)
    dl = root / "dl"
    dl.mkdir()
    return {"seq": seq, "folder": arrays(root / "from_folder", "tum"), "root": root,
            "tgz": packs.pack(dl / f"{seq.name}.tgz", seq.parent, [seq], "tgz"),
            "zip": packs.pack(dl / f"{seq.name}.zip", seq.parent, [seq], "zip")}


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["tgz", "zip"])
def test_tum_archive_gives_the_folders_arrays(tum, kind, tmp_path):
    summary = ingest("tum", [tum[kind]], tmp_path, OPTIONS, progress=False)
    same_arrays(arrays(tmp_path, "tum"), tum["folder"])
    where = str(tum[kind])
    assert list(summary["archives"]) == [where] and summary["archives"][where].startswith(("zip-", "tar-"))
    recorded = json.loads((tmp_path / "tum" / "ingest.json").read_text())
    assert recorded["archives"] == summary["archives"]
    assert zarr.open_group(str(tmp_path / "tum" / "store.zarr"), mode="r")[tum["seq"].name].attrs["source"] == \
        f"{where}:/{tum['seq'].name}"


@pytest.mark.slow
def test_folder_of_archives_and_a_mix(tum, tmp_path):
    """A folder holding archives is searched as a folder of sequences; a folder and an archive mix."""
    from simvodis_data.pipeline.fixtures.tum import write_tum

    only_tgz = tmp_path / "dl"
    only_tgz.mkdir()
    shutil.copy(tum["tgz"], only_tgz)
    ingest("tum", [only_tgz], tmp_path / "from_dl", OPTIONS, progress=False)
    same_arrays(arrays(tmp_path / "from_dl", "tum"), tum["folder"])
    other = write_tum(tmp_path / "raw", frames=6, freiburg=3, name="other", seed=1)
    summary = ingest("tum", [tum["tgz"], other], tmp_path / "out", OPTIONS, progress=False)
    assert summary["counts"]["sequences"] == 2
    got = arrays(tmp_path / "out", "tum")
    same_arrays({k: v for k, v in got.items() if k.startswith(tum["seq"].name)}, tum["folder"])


@pytest.mark.slow
def test_errors_name_the_archive_and_member(tum, tmp_path):
    """A truncated PNG inside a zip says so as for the folder, naming archive:member."""
    with zipfile.ZipFile(tum["zip"]) as src, zipfile.ZipFile(tmp_path / "bad.zip", "w") as dst:
        first_png = sorted(n for n in src.namelist() if n.endswith(".png") and "/rgb/" in n)[0]
        for info in src.infolist():
            data = src.read(info)
            dst.writestr(info, data[:2000] if info.filename == first_png else data)
    res = invoke("ingest", "tum", tmp_path / "bad.zip", "--out", tmp_path / "out", "--size", "160x48",
                 "--scheduler", "threads", "--quiet")
    assert res.exit_code == 2, res.output
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and f"bad.zip:/{first_png}: truncated PNG" in err[0], res.stderr
    assert not (tmp_path / "out" / "tum" / "ingest.json").exists()


@pytest.mark.parametrize("kind,what", [("climb", "climbs out"), ("absolute", "absolute"), ("link", "is a link"),
                                       ("duplicate", "appears twice"), ("bomb", "larger than any such file"),
                                       ("cut", "not a readable zip")])
def test_hostile_zip_one_line_exit_2(kind, what, tmp_path):
    bad = packs.hostile_zip(tmp_path / "rgbd_dataset_freiburg1_x.zip", kind)
    res = invoke("ingest", "tum", bad, "--out", tmp_path / "out", "--quiet", "--scheduler", "threads")
    assert res.exit_code == 2, res.output
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and what in err[0] and "x.zip" in err[0], res.stderr
    if kind not in ("cut",):
        assert "x.zip:" in err[0]  # archive:member
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").rglob("ingest.json"))


def test_bomb_refused_before_inflating(tmp_path, monkeypatch):
    """The central directory's size is checked against the reader's limit before a byte is inflated."""
    bad = packs.hostile_zip(tmp_path / "b.zip", "bomb")
    monkeypatch.setattr(zipfile.ZipFile, "open", lambda *a, **k: pytest.fail("inflated a bomb"))
    with pytest.raises(InputError, match="larger than any such file"):
        read_bytes(f"{archives.mount(bad)}/rgbd_dataset_freiburg1_x/rgb.txt", 1 << 20)


@pytest.mark.slow
def test_cut_tgz_one_line(tum, tmp_path):
    bad = packs.cut_tgz(tmp_path / f"{tum['seq'].name}.tgz", tum["seq"])
    res = invoke("ingest", "tum", bad, "--out", tmp_path / "out", "--quiet", "--scheduler", "threads")
    assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 1, res.output
    assert f"{tum['seq'].name}.tgz" in res.stderr


def test_member_names_checked(tmp_path):
    """Names that climb, absolute ones, and a tar's links are refused when the archive opens."""
    import io
    import tarfile

    path = tmp_path / "l.tar"
    with tarfile.open(path, "w") as tar:
        info = tarfile.TarInfo("seq/link")
        info.type, info.linkname = tarfile.SYMTYPE, "/etc/passwd"
        tar.addfile(info)
        tar.addfile(tarfile.TarInfo("seq/a.txt"), io.BytesIO(b""))
    with pytest.raises(InputError, match=r"l\.tar:seq/link: is a link"):
        archives.children(archives.mount(path))


@pytest.mark.slow
def test_nested_7scenes_zips(tmp_path):
    """7-Scenes' scene zip holding a zip per sequence, stored or deflated: the folder's arrays, its splits."""
    from simvodis_data.pipeline.fixtures.sevenscenes import write_7scenes

    scene = write_7scenes(tmp_path / "raw", frames=4)
    opts = IngestOptions(size=(160, 48), triplet_dt=1 / 30, scheduler="threads")
    ingest("7scenes", [scene], tmp_path / "folder", opts, progress=False)
    want = arrays(tmp_path / "folder", "7scenes")
    for n, inner in enumerate((zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED)):
        (tmp_path / f"dl{n}").mkdir()
        packed = packs.pack_7scenes(tmp_path / f"dl{n}" / "office.zip", scene, inner)
        summary = ingest("7scenes", [packed], tmp_path / f"zip{n}", opts, progress=False)
        same_arrays(arrays(tmp_path / f"zip{n}", "7scenes"), want)
        assert set(summary["sequences"]) == {"office_seq-01", "office_seq-02"}
        splits = zarr.open_group(str(tmp_path / f"zip{n}" / "7scenes" / "store.zarr"), mode="r")
        assert splits["office_seq-02"].attrs["source"].endswith("office.zip:/office/seq-02.zip:/seq-02")


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    from simvodis_data.pipeline.fixtures.kitti import write_kitti_raw

    root = tmp_path_factory.mktemp("kitti")
    raw = write_kitti_raw(root / "raw", drives=("2011_09_26_drive_0001_sync", "2011_09_26_drive_0002_sync"),
                          frames=8, size=(248, 75), cameras=(2,))
    ingest("kitti", [raw], root / "folder", OPTIONS, progress=False)
    (root / "dl").mkdir()
    return {"raw": raw, "root": root, "folder": arrays(root / "folder", "kitti"),
            "zips": packs.pack_kitti(root / "dl", raw)}


@pytest.mark.slow
def test_kitti_zips_as_published(kitti, tmp_path):
    """`<date>_calib.zip` and a zip per drive, given together: the calibration is found in its own zip."""
    zips = kitti["zips"]
    assert [z.name for z in zips][0] == "2011_09_26_calib.zip"
    res = invoke("ingest", "kitti", *zips, "--out", tmp_path, "--size", "160x48", "--triplet-dt", "0.1",
                 "--scheduler", "threads", "--quiet")
    assert res.exit_code == 0, res.output
    same_arrays(arrays(tmp_path, "kitti"), kitti["folder"])
    assert set(json.loads((tmp_path / "kitti" / "ingest.json").read_text())["archives"]) == {str(z) for z in zips}


@pytest.mark.slow
def test_kitti_drive_zip_without_its_calibration(kitti, tmp_path):
    res = invoke("ingest", "kitti", kitti["zips"][1], "--out", tmp_path, "--quiet", "--scheduler", "threads")
    assert res.exit_code == 2
    assert "2011_09_26_drive_0001_sync.zip:/2011_09_26/calib_cam_to_cam.txt: file is missing" in res.stderr


@pytest.mark.slow
def test_zip_on_s3(kitti, s3, tmp_path, monkeypatch):
    """Zips read from the moto server, member by member: the folder's arrays."""
    import fsspec

    fs, options = s3
    fs.call_s3("create_bucket", Bucket="raw")
    for z in kitti["zips"]:
        fs.put(str(z), f"raw/kitti/{z.name}")
    monkeypatch.setitem(fsspec.config.conf, "s3", options)  # input archives take fsspec's configuration
    ingest("kitti", [f"s3://raw/kitti/{z.name}" for z in kitti["zips"]], tmp_path, OPTIONS, progress=False)
    same_arrays(arrays(tmp_path, "kitti"), kitti["folder"])


@pytest.mark.slow
def test_archives_over_http_ranges(tum, tmp_path):
    """A .zip and a .tgz served on loopback: the zip is read by ranges, never whole."""
    faults = Faults()
    with serve(tum["zip"].parent, faults) as base:
        ingest("tum", [f"{base}/{tum['zip'].name}"], tmp_path / "zip", OPTIONS, progress=False)
        ingest("tum", [f"{base}/{tum['tgz'].name}"], tmp_path / "tgz", OPTIONS, progress=False)
    same_arrays(arrays(tmp_path / "zip", "tum"), tum["folder"])
    same_arrays(arrays(tmp_path / "tgz", "tum"), tum["folder"])
    zip_gets = [r for p, r in faults.requests if p.endswith(".zip")]
    assert zip_gets and all(r is not None for r in zip_gets)  # every request a range one
    # in blocks kept in an LRU, each fetched once: not a request per member (ingest reads rgb i, depth i, …)
    assert len(zip_gets) <= -(-tum["zip"].stat().st_size // archives.REMOTE_BLOCK) + 1, zip_gets


def test_missing_remote_archive(tmp_path):
    with serve(tmp_path) as base:
        res = invoke("ingest", "tum", f"{base}/nothing.zip", "--out", tmp_path / "out", "--quiet")
    assert res.exit_code == 2 and "nothing.zip" in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.output


def _make3d(root: Path, dl: Path) -> list[Path]:
    from simvodis_data.pipeline.fixtures.make3d import write_make3d

    raw = write_make3d(root, test=2, image_size=(170, 227))
    return [raw, packs.pack(dl / "Test134.tar.gz", raw, [raw / "Test134"], "tgz"),
            packs.pack(dl / "Test134Depth.tar.gz", raw, [raw / "Gridlaserdata"], "tgz")]


def _malaga(root: Path, dl: Path) -> list[Path]:
    from simvodis_data.pipeline.fixtures.malaga import write_malaga

    raw = write_malaga(root, extracts=("02",), frames=6, size=(256, 192))
    extract = next(p for p in raw.iterdir() if p.is_dir())
    return [raw, packs.pack(dl / f"{extract.name}.zip", raw, [extract])]


def _nyu(root: Path, dl: Path) -> list[Path]:
    from simvodis_data.pipeline.fixtures.nyu import write_nyu_raw

    scene = write_nyu_raw(root, frames=3)
    return [scene, packs.pack(dl / "bedroom_0001.zip", root, [scene])]


def _odometry(root: Path, dl: Path) -> list[Path]:
    from simvodis_data.pipeline.fixtures.kitti import write_kitti_odometry

    dataset = write_kitti_odometry(root, sequences=("00",), frames=6, size=(248, 75))
    return [dataset, packs.pack(dl / "data_odometry.zip", root, [dataset])]


@pytest.mark.slow
@pytest.mark.parametrize("adapter,make", [("make3d", _make3d), ("malaga", _malaga), ("nyu", _nyu),
                                          ("kitti-odometry", _odometry)])
def test_other_adapters_read_their_archives(adapter, make, tmp_path):
    """Make3D's two tarballs (images, depths), a Málaga extract's zip, an NYU scene's zip, a KITTI odometry zip
    holding dataset/: the folder's arrays."""
    (tmp_path / "dl").mkdir()
    folder, *packed = make(tmp_path / "raw", tmp_path / "dl")
    opts = IngestOptions(size=(160, 48), triplet_dt=0.1, scheduler="threads", allow_no_triplets=True)
    ingest(adapter, [folder], tmp_path / "folder", opts, progress=False)
    summary = ingest(adapter, packed, tmp_path / "packed", opts, progress=False)
    same_arrays(arrays(tmp_path / "packed", adapter), arrays(tmp_path / "folder", adapter))
    assert set(summary["archives"]) == {str(p) for p in packed}


@pytest.fixture(scope="module")
def odometry(tmp_path_factory):
    """Two KITTI odometry sequences, their store from the unpacked dataset/, and the zips as KITTI publishes
    them (colour, calibration, poses: each a part of dataset/)."""
    from simvodis_data.pipeline.fixtures.kitti import write_kitti_odometry

    root = tmp_path_factory.mktemp("odometry")
    dataset = write_kitti_odometry(root / "raw", sequences=("00", "11"), frames=5, size=(248, 75), poses=False)
    write_kitti_odometry(root / "raw", sequences=("00",), frames=5, size=(248, 75))  # poses for 00 only
    opts = IngestOptions(size=(160, 48), triplet_dt=0.1, scheduler="threads")
    ingest("kitti-odometry", [dataset], root / "folder", opts, progress=False)
    (root / "dl").mkdir()
    return {"dataset": dataset, "root": root, "folder": arrays(root / "folder", "kitti-odometry"),
            "zips": packs.pack_kitti_odometry(root / "dl", dataset)}


@pytest.mark.slow
def test_kitti_odometry_zips_overlay_one_tree(odometry, tmp_path):
    """`ingest kitti-odometry data_odometry_color.zip data_odometry_poses.zip data_odometry_calib.zip`: the
    unpacked tree's arrays (poses from their own zip, calibration from its own, times.txt in two of them)."""
    color, calib, poses = odometry["zips"]
    res = invoke("ingest", "kitti-odometry", color, poses, calib, "--out", tmp_path, "--size", "160x48",
                 "--triplet-dt", "0.1", "--scheduler", "threads", "--quiet")
    assert res.exit_code == 0, res.output
    same_arrays(arrays(tmp_path, "kitti-odometry"), odometry["folder"])
    root = zarr.open_group(str(tmp_path / "kitti-odometry" / "store.zarr"), mode="r")
    assert "pose" in root["00_image_2"] and "pose" not in root["11_image_2"]
    assert set(json.loads((tmp_path / "kitti-odometry" / "ingest.json").read_text())["archives"]) == \
        {str(z) for z in odometry["zips"]}


def test_kitti_odometry_zips_that_disagree(odometry, tmp_path):
    """A member two of the zips hold with different content: one line naming both archives, exit 2."""
    color, calib, poses = odometry["zips"]
    changed = tmp_path / calib.name
    with zipfile.ZipFile(calib) as src, zipfile.ZipFile(changed, "w") as dst:
        for info in src.infolist():
            data = src.read(info)
            dst.writestr(info, data + b"1.0e+00\n" if info.filename == "dataset/sequences/00/times.txt" else data)
    res = invoke("ingest", "kitti-odometry", color, poses, changed, "--out", tmp_path / "out", "--quiet",
                 "--scheduler", "threads")
    assert res.exit_code == 2, res.output
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and "sequences/00/times.txt" in err[0] and "differs from" in err[0], res.stderr
    assert f"{color}:/" in err[0] and f"{changed}:/" in err[0]
    assert not (tmp_path / "out" / "kitti-odometry" / "ingest.json").exists()


def test_kitti_odometry_calibration_zip_alone(odometry, tmp_path):
    """The calibration and poses zips alone hold no images: said so, not ingested as sequences without frames."""
    _, calib, poses = odometry["zips"]
    res = invoke("ingest", "kitti-odometry", calib, poses, "--out", tmp_path / "out", "--quiet")
    assert res.exit_code == 2 and "give the colour or grey zip too" in res.stderr, res.output
    color = odometry["zips"][0]
    res = invoke("ingest", "kitti-odometry", color, poses, "--out", tmp_path / "out", "--quiet",
                 "--scheduler", "threads")
    assert res.exit_code == 2
    assert f"{color}:/dataset/sequences/00/calib.txt: file is missing" in res.stderr, res.stderr
