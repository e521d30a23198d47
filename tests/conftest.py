"""Shared fixtures: generated datasets are rendered once per test session (rendering is the slow part)."""
from __future__ import annotations

from pathlib import Path

import pytest

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real-samples"


@pytest.fixture(scope="session")
def real_samples() -> Path:
    if not REAL.is_dir():
        pytest.fail(f"real sample files expected at {REAL} (../shared/real-samples beside the checkout)")
    return REAL


@pytest.fixture(scope="session")
def tum_sequence(tmp_path_factory) -> Path:
    """A 40-frame generated freiburg1 sequence (distorted lens) in TUM's on-disk layout."""
    from pipeline.scenegen.tum import write_tum

    return write_tum(tmp_path_factory.mktemp("tum_raw"), frames=40, freiburg=1, name="gen")


@pytest.fixture(scope="session")
def tum_store(tum_sequence, tmp_path_factory) -> Path:
    """tum_sequence ingested at 640x192 with a 0.1 s triplet step: DATA/tum/."""
    from pipeline.ingest import IngestOptions, ingest

    out = tmp_path_factory.mktemp("data")
    ingest("tum", [tum_sequence], out, IngestOptions(triplet_dt=0.1), progress=False)
    return out / "tum"
