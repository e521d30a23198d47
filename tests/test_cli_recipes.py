"""Mixes a user can write: README documents each recipe weight with the shipped weighted recipe as its example,
and a mix of the val split that finds none says where val triplets come from."""
from __future__ import annotations

import re
from pathlib import Path

from conftest import cli
from simvodis_data.manifests import ROOT as MANIFESTS
from simvodis_data.pipeline.mix.recipes import WEIGHTS, load_recipe, target_counts

README = Path(__file__).resolve().parents[1] / "README.md"
EXAMPLE = MANIFESTS / "recipes" / "examples" / "indoor-outdoor.toml"


def test_readme_shows_the_shipped_weighted_recipe(tmp_path):
    text = README.read_text()
    block, = re.findall(r"```toml\n(.*?)```", text, re.S)
    (tmp_path / "readme.toml").write_text(block)
    shown, shipped = load_recipe(tmp_path / "readme.toml"), load_recipe(EXAMPLE)
    assert shown.sources == shipped.sources and shown.name == shipped.name
    assert {s.weight for s in shipped.sources} == {"proportion", "choose"}
    for weight in WEIGHTS:  # each weight has its row in the table, with what it does beyond n
        assert re.search(rf"^\| `{weight} = ", text, re.M), weight


def test_the_shipped_recipe_balances_indoor_and_outdoor():
    sources = list(load_recipe(EXAMPLE).sources)
    counts = dict(zip((s.dataset for s in sources), target_counts(sources, [40000, 9000, 90000, 8000, 3000])))
    assert counts == {"kitti": 20000, "malaga": 5000, "scannet": 15000, "nyu": 5000, "tum": 5000}


def test_a_val_mix_without_val_triplets_says_how_to_get_them(tum_store, tmp_path):
    res = cli("mix", "--variant", "r", "--split", "val", "--data", tum_store.parent, "--out", tmp_path / "mix",
              "--quiet", "--scheduler", "threads")
    assert res.exit_code == 2, res.output
    line, = res.stderr.strip().splitlines()
    assert "selects no val triplets" in line and "manifests/splits/" in line and "--split val" in line
