"""`simvodis-data download` against a loopback HTTP server serving generated archives: resume after dropped
connections, a wrong length, a 404 and a 500 (one line, exit 2, the URL named), checksums, --dry-run, the
shipped lists. No test touches the internet."""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from simvodis_data.pipeline import download as dl
from simvodis_data.pipeline.cli.main import app
from simvodis_data.pipeline.fixtures.http import Faults, serve


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture
def host(tmp_path):
    """Two generated 'archives' on the server and a download list naming them (sha256 for one)."""
    root = tmp_path / "host"
    (root / "seq").mkdir(parents=True)
    a, b = os.urandom(300_000), os.urandom(120_000)
    (root / "seq" / "a.tgz").write_bytes(a)
    (root / "seq" / "b.tgz").write_bytes(b)
    listing = tmp_path / "list.toml"
    listing.write_text('dataset = "gen"\nsource = "generated"\nbase_url = "https://example.invalid/"\n[archives]\n'
                       f'a = {{ path = "seq/a.tgz", sha256 = "{hashlib.sha256(a).hexdigest()}" }}\n'
                       f'b = {{ path = "seq/b.tgz", size = {len(b)} }}\n')
    return root, listing, {"a.tgz": a, "b.tgz": b}


def run(base: str, listing: Path, to: Path, *args):
    return invoke("download", "gen", *args, "--to", to, "--list", listing, "--mirror", base, "--quiet")


def test_fetches_and_resumes_after_dropped_connections(host, tmp_path, monkeypatch):
    monkeypatch.setattr(dl, "BACKOFF", 0.0)
    root, listing, want = host
    faults = Faults(drop={"a.tgz": [50_000, 70_000], "b.tgz": [10_000]})
    with serve(root, faults) as base:
        res = run(base, listing, tmp_path / "dl")
    assert res.exit_code == 0, res.output
    for name, data in want.items():
        assert (tmp_path / "dl" / name).read_bytes() == data
    assert not list((tmp_path / "dl").glob("*.part"))
    ranges = [r for p, r in faults.requests if p.endswith("a.tgz")]
    assert ranges == [None, "bytes=50000-", "bytes=120000-"]  # each resume starts where the last stopped


def test_resumes_a_part_left_by_an_earlier_run(host, tmp_path):
    root, listing, want = host
    (tmp_path / "dl").mkdir()
    (tmp_path / "dl" / "a.tgz.part").write_bytes(want["a.tgz"][:1234])
    faults = Faults()
    with serve(root, faults) as base:
        assert run(base, listing, tmp_path / "dl", "a").exit_code == 0
    assert (tmp_path / "dl" / "a.tgz").read_bytes() == want["a.tgz"]
    assert ("/seq/a.tgz", "bytes=1234-") in faults.requests


def test_wrong_length_is_never_complete(host, tmp_path, monkeypatch):
    monkeypatch.setattr(dl, "BACKOFF", 0.0)
    root, listing, _ = host
    with serve(root, Faults(short={"b.tgz": 1000})) as base:
        res = run(base, listing, tmp_path / "dl", "b")
    assert res.exit_code == 2
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and "/seq/b.tgz" in err[0] and "closed early" in err[0], res.output
    assert not (tmp_path / "dl" / "b.tgz").exists()  # only the .part, which the next run resumes


def test_size_the_list_gives_is_checked(host, tmp_path):
    root, listing, want = host
    (root / "seq" / "b.tgz").write_bytes(want["b.tgz"] + b"x")
    with serve(root) as base:
        res = run(base, listing, tmp_path / "dl", "b")
    assert res.exit_code == 2 and "120001 bytes, the download list says 120000" in res.stderr
    assert not (tmp_path / "dl").exists()  # found before anything was fetched


def test_checksum_mismatch_keeps_nothing(host, tmp_path):
    root, listing, want = host
    (root / "seq" / "a.tgz").write_bytes(bytes(len(want["a.tgz"])))
    with serve(root) as base:
        res = run(base, listing, tmp_path / "dl", "a")
    assert res.exit_code == 2 and "sha256" in res.stderr and "a.tgz" in res.stderr
    assert not list((tmp_path / "dl").iterdir())


@pytest.mark.parametrize("fault,code", [({"error": {"a.tgz": 500}}, "HTTP 500"), ({}, "HTTP 404")])
def test_http_errors_one_line_before_any_fetch(host, tmp_path, fault, code):
    root, listing, _ = host
    if not fault:
        (root / "seq" / "a.tgz").unlink()
    faults = Faults(**fault)
    with serve(root, faults) as base:
        res = run(base, listing, tmp_path / "dl")
    assert res.exit_code == 2
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and code in err[0] and f"{base}/seq/a.tgz" in err[0], res.output
    assert not [p for p, _ in faults.requests if p.endswith("b.tgz")]  # nothing fetched: a HEAD pass first


def test_host_that_refuses_head(host, tmp_path):
    """A host answering HEAD with 405 is asked for one byte instead; every archive is asked for before the first
    is fetched, and a missing one stops the run before any."""
    root, listing, want = host
    faults = Faults(no_head={"a.tgz", "b.tgz"})
    with serve(root, faults) as base:
        res = run(base, listing, tmp_path / "dl")
    assert res.exit_code == 0, res.output
    assert [(tmp_path / "dl" / n).read_bytes() == d for n, d in want.items()] == [True, True]
    probes = [i for i, (_, r) in enumerate(faults.requests) if r == "bytes=0-0"]
    assert len(probes) == 2 and max(probes) < min(set(range(len(faults.requests))) - set(probes))
    (root / "seq" / "b.tgz").unlink()
    faults = Faults(no_head={"a.tgz", "b.tgz"})
    with serve(root, faults) as base:
        res = run(base, listing, tmp_path / "dl2")
    assert res.exit_code == 2 and "HTTP 404" in res.stderr and "/seq/b.tgz" in res.stderr, res.output
    assert all(r == "bytes=0-0" for _, r in faults.requests) and not (tmp_path / "dl2").exists()


def test_ingest_of_a_missing_archive_starts_nothing(tmp_path):
    """A mistyped URL (404), a failing host (500), no host, an archive not downloaded yet: one line, exit 2,
    before the ingest takes --out (nothing is made there); then the same archive, once there, ingests."""
    from simvodis_data.pipeline.fixtures.archives import pack
    from simvodis_data.pipeline.fixtures.tum import write_tum

    (tmp_path / "host").mkdir()
    seq = write_tum(tmp_path / "raw", frames=6, freiburg=1, name="desk")
    with serve(tmp_path / "host", Faults(error={"down.zip": 500})) as base:
        for where, what in [(f"{base}/rgbd_dataset_freiburg1_dsk.zip", "HTTP 404"),
                            (f"{base}/down.zip", "HTTP 500"), ("http://127.0.0.1:9/x.tgz", "cannot connect"),
                            (tmp_path / "dl" / f"{seq.name}.tgz", "no such archive"),
                            (tmp_path / "raw" / "rgbd_dataset_freiburg1_dsk", "no such file or folder")]:
            res = invoke("ingest", "tum", where, "--out", tmp_path / "out", "--quiet", "--scheduler", "threads")
            err = res.stderr.strip().splitlines()
            assert res.exit_code == 2 and len(err) == 1 and what in err[0] and str(where) in err[0], res.output
            assert not (tmp_path / "out").exists()
    (tmp_path / "dl").mkdir()
    pack(tmp_path / "dl" / f"{seq.name}.tgz", seq.parent, [seq], "tgz")
    res = invoke("ingest", "tum", tmp_path / "dl" / f"{seq.name}.tgz", "--out", tmp_path / "out", "--quiet",
                 "--size", "160x48", "--triplet-dt", "0.1", "--scheduler", "threads")
    assert res.exit_code == 0, res.output


def test_dry_run_prints_urls_and_gb(host, tmp_path):
    root, listing, _ = host
    with serve(root) as base:
        res = run(base, listing, tmp_path / "dl", "--dry-run")
    assert res.exit_code == 0, res.output
    assert f"{base}/seq/a.tgz  0.000 GB" in res.stdout and "2 archives, 0.000 GB" in res.stdout
    assert not (tmp_path / "dl").exists()


def test_shipped_lists():
    """The lists name their source; KITTI's eigen_zhou needs its drives' calibration zips; unknown items fail."""
    for name in ("kitti", "tum", "7scenes"):
        spec = dl.load_list(name)
        assert spec["source"] and spec["base_url"].startswith("http")
    spec = dl.load_list("kitti")
    found = dl.archives_of(spec)
    assert len(found) == 66
    zhou = dl.select(spec, found, [], "eigen_zhou")
    names = {a.name for a in zhou}
    assert "2011_09_26_calib.zip" in names and "2011_09_26_drive_0022_sync.zip" in names
    assert "2011_09_26_drive_0002_sync.zip" not in names  # an Eigen test drive
    tum = dl.load_list("tum")
    picked = dl.select(tum, dl.archives_of(tum, "http://mirror/"), ["fr1/desk", "fr2/xyz"], None)
    assert [a.url for a in picked] == ["http://mirror/freiburg1/rgbd_dataset_freiburg1_desk.tgz",
                                       "http://mirror/freiburg2/rgbd_dataset_freiburg2_xyz.tgz"]
    res = invoke("download", "tum", "fr9/desk", "--to", "unused", "--dry-run")
    assert res.exit_code == 2 and "fr9/desk" in res.stderr


@pytest.mark.slow
def test_download_then_ingest(tmp_path):
    """Generated TUM .tgz served as the benchmark publishes it, fetched with --mirror, then ingested in place."""
    from simvodis_data.pipeline.fixtures.archives import pack
    from simvodis_data.pipeline.fixtures.tum import write_tum
    from simvodis_data.pipeline.ingest.run import IngestOptions, ingest

    seq = write_tum(tmp_path / "raw", frames=6, freiburg=1, name="desk")
    (tmp_path / "host" / "freiburg1").mkdir(parents=True)
    pack(tmp_path / "host" / "freiburg1" / f"{seq.name}.tgz", seq.parent, [seq], "tgz")
    with serve(tmp_path / "host") as base:
        res = invoke("download", "tum", "fr1/desk", "--to", tmp_path / "dl", "--mirror", base, "--quiet")
    assert res.exit_code == 0, res.output
    summary = ingest("tum", [tmp_path / "dl" / f"{seq.name}.tgz"], tmp_path / "data",
                     IngestOptions(size=(160, 48), triplet_dt=0.1, scheduler="threads"), progress=False)
    assert summary["counts"]["frames"] == 6
