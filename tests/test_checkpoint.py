"""Loading a trained network for evaluation and inference: the same outputs, clear refusals."""
from __future__ import annotations

import json
import pickle
import shutil
import warnings

import pytest
import torch

from simvodis_data.model.checkpoint import find_checkpoint, load_trained
from simvodis_data.model.train import train
from simvodis_data.core.errors import InputError
from simvodis_data.pipeline.cli.training import save_run
from test_train import _batches, _config


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("run")
    config = _config(folder, epochs=1, max_steps=2)
    save_run(folder, "MIX", None, 0, config)
    result = train(config, lambda epoch, state: _batches(2))
    return folder, result["model"].eval()


@pytest.mark.slow
def test_a_loaded_run_predicts_what_the_trained_network_does(run):
    folder, trained = run
    loaded = load_trained(find_checkpoint(run=folder))
    frames = _batches(1)[0]["frames"]
    with torch.no_grad():
        a, b = trained(frames, detect=False), loaded.model(frames, detect=False)
    assert loaded.step == 2 and not loaded.model.training
    assert torch.equal(a["depth"], b["depth"]) and torch.equal(a["T"], b["T"])


@pytest.mark.slow
def test_refusals_name_the_file(run, tmp_path):
    folder, _ = run
    with pytest.raises(InputError, match="without a checkpoint"):
        find_checkpoint(run=tmp_path)
    evil = tmp_path / "evil.pt"
    evil.write_bytes(pickle.dumps(print))  # weights_only refuses anything that is not plain data
    with pytest.raises(InputError, match="evil.pt: not a loadable SimVODIS checkpoint"):
        load_trained(evil)
    state = torch.load(folder / "checkpoints" / "last.pt", weights_only=True)
    state["config"]["pose_level"] = "p3"  # the pose branch's weights are of a p2 model: they still fit
    state["config"]["scales"] = 4  # extra disparity heads the checkpoint has no weights for
    torch.save(state, tmp_path / "other.pt")
    with pytest.raises(InputError, match="another model config"):
        load_trained(tmp_path / "other.pt")


def test_a_raw_pickle_is_refused_in_one_line_without_torchs_warning(tmp_path):
    raw = tmp_path / "raw.pt"
    raw.write_bytes(pickle.dumps({"model": {}, "config": {}}, protocol=4))  # not torch's format: torch warns
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with pytest.raises(InputError, match="raw.pt: not a loadable SimVODIS checkpoint") as refused:
            load_trained(raw)
    assert [str(w.message) for w in seen] == []
    assert "\n" not in str(refused.value) and "PyTorch 2.6" not in str(refused.value)


@pytest.mark.slow
def test_a_checkpoint_must_be_of_its_runs_model(run, tmp_path):
    folder, _ = run
    copy = shutil.copytree(folder, tmp_path / "copy")
    body = json.loads((copy / "run.json").read_text())
    body["config"]["backbone"] = "resnet50"
    (copy / "run.json").write_text(json.dumps(body))
    with pytest.raises(InputError, match="another model config than its run's run.json.*backbone"):
        load_trained(find_checkpoint(run=copy))


def test_a_trained_size_beyond_what_the_network_runs_is_refused_before_building_it(tmp_path):
    path = tmp_path / "huge.pt"
    torch.save({"model": {}, "config": {"run_dir": ""}, "size": [32000000, 32000000]}, path)
    with pytest.raises(InputError, match="32000000x32000000 is beyond 8192"):
        load_trained(path)
