"""Recipe files: names that could leave DATA/ are refused, numbers are bounded, errors name the file and line."""
from __future__ import annotations

import pytest

from simvodis_data.core.errors import InputError
from simvodis_data.pipeline.mix.recipes import load_recipe, variant, variants


def write(tmp_path, text: str):
    path = tmp_path / "r.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("dataset", ["..", ".", "../tum", "/etc", "tum/../..", "", "a b", "tüm"])
def test_dataset_must_be_a_plain_name(tmp_path, dataset):
    path = write(tmp_path, f'name = "x"\n\n[[source]]\ndataset = "tum"\n\n[[source]]\ndataset = "{dataset}"\n')
    with pytest.raises(InputError, match=r"\[\[source\]\] #2: dataset must be a DATA folder name") as err:
        load_recipe(path)
    assert err.value.path == str(path) and err.value.line == 6  # the second [[source]] table


@pytest.mark.parametrize("pattern", ["..", "../x", "a/b", "/abs"])
def test_sequences_are_names_or_patterns_of_names(tmp_path, pattern):
    path = write(tmp_path, f'[[source]]\ndataset = "kitti"\nsequences = ["2011_*", "{pattern}"]\n')
    with pytest.raises(InputError, match="sequences must be"):
        load_recipe(path)


def test_names_and_patterns_that_are_fine(tmp_path):
    path = write(tmp_path, '[[source]]\ndataset = "kitti-odometry_v2.1"\nsequences = ["2011_09_2[68]_*", "0?_image_2"]\n'
                           'repeat = 2\n')
    source, = load_recipe(path).sources
    assert source.dataset == "kitti-odometry_v2.1" and source.sequences == ("2011_09_2[68]_*", "0?_image_2")


@pytest.mark.parametrize("weight", ["repeat = 10000000000000000000000000000000000000000",
                                    "choose = 99999999999999999999999999", "repeat = 1e400", "repeat = nan",
                                    "proportion = 1.5", "choose = 2.5"])
def test_weights_are_bounded(tmp_path, weight):
    path = write(tmp_path, f'[[source]]\ndataset = "tum"\n{weight}\n')
    with pytest.raises(InputError) as err:
        load_recipe(path)
    assert err.value.path == str(path) and err.value.line == 1


def test_toml_errors_carry_the_line(tmp_path):
    path = write(tmp_path, '[[source]]\ndataset = "tum"\nrepeat = = 2\n')
    with pytest.raises(InputError, match="not a valid TOML recipe") as err:
        load_recipe(path)
    assert err.value.line == 3 and "(at line" not in err.value.message


def test_shipped_variants_still_load():
    assert {variant(v).name for v in variants()} == {"a", "i", "k", "o", "r"}
