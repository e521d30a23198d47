"""Shared fixtures: generated datasets are rendered once per test session (rendering is the slow part)."""
from __future__ import annotations

from pathlib import Path

import pytest

REAL = Path(__file__).resolve().parent / "data" / "real"  # the project's own copies (see its README)


@pytest.hookimpl(tryfirst=True)  # before `-m` deselects
def pytest_collection_modifyitems(items) -> None:
    """Property tests (hypothesis: a hundred examples each) belong to the slow tier wherever they are written."""
    for item in items:
        if getattr(getattr(item, "obj", None), "is_hypothesis_test", False):
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="module")
def one_thread():
    """Tiny tensors: a second intra-op thread only adds contention on a shared machine (modules ask for it with
    `pytestmark = pytest.mark.usefixtures("one_thread")`)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def real_samples() -> Path:
    if not REAL.is_dir():
        pytest.fail(f"real sample files expected at {REAL}; they ship with the repository")
    return REAL


@pytest.fixture(scope="session")
def tum_sequence(tmp_path_factory) -> Path:
    """A 40-frame generated freiburg1 sequence (distorted lens) in TUM's on-disk layout."""
    from simvodis_data.pipeline.fixtures.tum import write_tum

    return write_tum(tmp_path_factory.mktemp("tum_raw"), frames=40, freiburg=1, name="gen")


@pytest.fixture(scope="session")
def tum_store(tum_sequence, tmp_path_factory) -> Path:
    """tum_sequence ingested at 640x192 with a 0.1 s triplet step: DATA/tum/."""
    from simvodis_data.pipeline.ingest.run import IngestOptions, ingest

    out = tmp_path_factory.mktemp("data")
    ingest("tum", [tum_sequence], out, IngestOptions(triplet_dt=0.1), progress=False)
    return out / "tum"


@pytest.fixture(scope="session")
def s3():
    """A local S3-compatible endpoint on loopback (moto's server) with buckets `mixes` and `stream`."""
    import socket

    import s3fs
    from moto.server import ThreadedMotoServer

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    options = {"key": "testing", "secret": "testing",
               "client_kwargs": {"endpoint_url": f"http://127.0.0.1:{port}", "region_name": "us-east-1"}}
    fs = s3fs.S3FileSystem(**options)
    for bucket in ("mixes", "stream"):
        fs.call_s3("create_bucket", Bucket=bucket)  # s3fs's mkdir sends a location constraint moto refuses
    yield fs, options
    server.stop()


def cli(*args):
    """The CLI in-process (typer's runner), arguments as strings."""
    from typer.testing import CliRunner

    from simvodis_data.pipeline.cli.main import app

    return CliRunner().invoke(app, [str(a) for a in args])


def assert_cli_fails(args, where: str, what: str, store: Path) -> None:
    """A user error: exit code 2, one `error:` line naming `where` and saying `what`, and no complete store."""
    res = cli(*args)
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert where in lines[0] and what in lines[0], lines[0]
    assert not (store / "ingest.json").exists()


def ingest_fails(args, where: str, what: str, out: Path) -> None:
    """`ingest DATASET ... --out OUT` fails as a user error and leaves no complete OUT/DATASET."""
    assert_cli_fails(args, where, what, Path(out) / str(args[1]))


def shifted(dx: float):
    """A camera-to-world pose moved dx metres along x (the adapters' ground-truth tests)."""
    import numpy as np

    T = np.eye(4)
    T[0, 3] = dx
    return T
