"""The installed package adds one top-level name, simvodis_data, and nothing generic like `model` or `pipeline`."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # builds and installs the wheel (the two-minute tier is `-m "not slow"`)

REPO = Path(__file__).resolve().parents[1]
PROBE = """
import importlib, importlib.util, json
GENERIC = ("core", "model", "pipeline", "adapters", "manifests")
found = {name: importlib.util.find_spec(name) is not None for name in GENERIC}
# no deps installed: only modules without imports
import simvodis_data.core, simvodis_data.model, simvodis_data.pipeline, simvodis_data.adapters
from simvodis_data.manifests import split_file
print(json.dumps({"generic": found, "split": split_file("eigen", "test_files.txt").is_file(),
                  "where": simvodis_data.model.__file__}))
"""


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out, src = tmp_path_factory.mktemp("wheel"), tmp_path_factory.mktemp("source") / "p"
    # built from a copy: setuptools leaves build/ and *.egg-info in the tree it builds
    for top in ("core", "adapters", "manifests", "model", "pipeline"):
        shutil.copytree(REPO / top, src / top, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out),
                    str(src)], check=True, capture_output=True)
    return next(out.glob("simvodis_data-*.whl"))


def test_the_wheel_holds_one_top_level_name_and_every_package(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")} == {"simvodis_data"}
    packages = {str(p.parent.relative_to(REPO)) for top in ("core", "adapters", "manifests", "model", "pipeline")
                for p in (REPO / top).rglob("__init__.py")}
    assert {f"simvodis_data/{p}/__init__.py" for p in packages} <= set(names), "a package missing in pyproject.toml"


def test_a_fresh_venv_imports_simvodis_data_and_not_model(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], check=True,
                   capture_output=True)
    res = subprocess.run([str(python), "-c", PROBE], cwd=tmp_path, capture_output=True, text=True)  # cwd: not the repo
    assert res.returncode == 0, res.stderr

    got = json.loads(res.stdout)
    assert got["generic"] == dict.fromkeys(("core", "model", "pipeline", "adapters", "manifests"), False)
    assert got["split"] and str(venv) in got["where"]
