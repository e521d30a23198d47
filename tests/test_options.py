"""Options declared once (core/options.py): every option of `train`, `ingest` and `infer` is a flag of its command,
and a training configuration goes through the command line, run.json, --resume and a checkpoint unchanged; a
hostile run.json is refused with the checks the flags have, in one line naming the file."""
from __future__ import annotations

import dataclasses
import json
import types
import typing

import pytest
import torch
import typer

from conftest import cli
from simvodis_data import adapters
from simvodis_data.core.errors import InputError
from simvodis_data.core.options import NETWORK, RUN, TRAINING, declared, default_of, flag_of, hints, problems
from simvodis_data.model import checkpoint
from simvodis_data.model.config import MODEL_FIELDS, NETWORK_FIELDS, LossConfig, ModelConfig, TrainConfig
from simvodis_data.pipeline.cli.main import app
from simvodis_data.pipeline.cli.options import given, text
from simvodis_data.pipeline.infer.plan import InferOptions, camera_options
from simvodis_data.pipeline.ingest.options import IngestOptions, check_ingest_options
from simvodis_data.pipeline.cli.training import load_run, save_run

NOT_OPTIONS = {"resume"}  # set by the command: a fresh run continues where its folder has a checkpoint


def _other(cls: type, f: dataclasses.Field):
    """A value of option `f` that is not its default and passes its check (so the test needs no list of them)."""
    default, spec = default_of(f), f.metadata["option"]
    if isinstance(default, bool):
        return not default
    if getattr(spec.check, "choices", None):
        return next(c for c in spec.check.choices if c != default)
    hint = hints(cls)[f.name]
    if typing.get_origin(hint) in (typing.Union, types.UnionType):  # the option's kind, not None
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    kind = typing.get_origin(hint) or hint
    if kind is int:
        candidates = [3] if default is None else [default * 2 + 1, default + 1]
    elif kind is float:
        candidates = [0.25] if default is None else [default * 2, default / 2]
    elif kind is tuple:
        candidates = [(32, 32)] if default is None else [tuple(v + 2 for v in default)]
    elif kind is list:
        candidates = [["a", "b"]]
    else:
        candidates = ["cuda:1" if f.name == "device" else f"x-{f.name}"]
    for value in candidates:
        if not problems(dataclasses.replace(cls(), **{f.name: value})):
            return value
    raise AssertionError(f"no other value of {f.name} passes its check")


def _flags_for(cls: type) -> tuple[list[str], dict]:
    """Command-line arguments giving every option of `cls` a value other than its default, and those values."""
    args, wanted = [], {}
    for f, spec in declared(cls):
        if spec.cli:
            wanted[f.name] = _other(cls, f)
            args += [flag_of(f)] if isinstance(f.default, bool) else [flag_of(f), text(f, wanted[f.name])]
    return args, wanted


def _params(path: list[str], args: list) -> dict:
    """The values a command's options parse `args` into, without running it."""
    command = typer.main.get_command(app)
    for name in path:
        command = command.get_command(None, name)
    return command.make_context(path[-1], [str(a) for a in args]).params


def test_every_train_option_is_a_flag_and_round_trips_through_run_json_resume_and_a_checkpoint(tmp_path):
    options = [f for f, spec in declared(TrainConfig) if spec.cli]
    assert {f.name for f in dataclasses.fields(TrainConfig)} - {f.name for f in options} == {"run_dir"} | NOT_OPTIONS
    args, wanted = _flags_for(TrainConfig)
    chosen = given(TrainConfig, _params(["train"], args))
    assert chosen == wanted and len(wanted) == len(options)  # each flag reaches its own field
    config = TrainConfig(run_dir=str(tmp_path), **chosen)
    assert problems(config) == []
    save_run(tmp_path, "/mixes/a", None, 3, config)
    assert load_run(tmp_path) == ("/mixes/a", None, 3, config)
    path = tmp_path / "x.pt"
    torch.save({"model": {}, "config": dataclasses.asdict(config)}, path)
    assert checkpoint._config(path, torch.load(path, weights_only=True)) == config
    assert config.model_config() == ModelConfig(**{n: wanted[n] for n in MODEL_FIELDS})
    assert dataclasses.asdict(config.loss_config()) == {n: wanted[n] for n in dataclasses.asdict(LossConfig())}


def test_every_ingest_and_infer_option_is_a_flag_of_its_command(tmp_path):
    args, wanted = _flags_for(IngestOptions)
    options = IngestOptions(**given(IngestOptions, _params(["ingest", "tum"], [tmp_path, *args])))
    assert {f.name: getattr(options, f.name) for f, _ in declared(IngestOptions)} == wanted
    check_ingest_options(adapters.get("tum"), options)
    args, wanted = _flags_for(InferOptions)
    camera = {o.name: o.kind("3") for o in camera_options()}  # the video and folder adapters' own
    params = _params(["infer"], [tmp_path, "--out", tmp_path / "out", *args,
                                 *[a for name, value in camera.items() for a in (f"--{name}", value)]])
    assert {name: params.pop(name) for name in camera} == camera
    assert given(InferOptions, params) == wanted
    shown = cli("infer", "--help").stdout
    assert all(flag_of(f) in shown for f, spec in declared(InferOptions) if spec.cli) and "--intrinsics" in shown


def test_each_option_says_what_it_changes_and_has_help():
    roles = {f.name: spec.role for f, spec in declared(TrainConfig) if spec.cli}
    assert set(roles.values()) == {NETWORK, TRAINING, RUN}
    # what an imported network computes is apart from what only training uses (the learning regression)
    assert {"input_norm", "encoder", "encoder_norm", "pose_kernels", "min_depth"} <= set(NETWORK_FIELDS)
    assert not {"finetune_encoder", "lr", "ssim_weight", "smoothness_weight"} & set(NETWORK_FIELDS)
    assert set(NETWORK_FIELDS) < set(MODEL_FIELDS)
    assert all(spec.help.strip() for _, spec in declared(TrainConfig))
    shown = cli("train", "--help").stdout
    assert all(flag_of(f) in shown for f, spec in declared(TrainConfig) if spec.cli)
    assert "--ssim-weight" in shown and "photometric error" in shown


def _run_json(tmp_path, **config):
    save_run(tmp_path, str(tmp_path / "mix"), None, 0, TrainConfig(run_dir=str(tmp_path)))
    body = json.loads((tmp_path / "run.json").read_text())
    body["workers"] = config.pop("workers", 0)
    body["config"].update(config)
    (tmp_path / "run.json").write_text(json.dumps(body))


@pytest.mark.parametrize("field, value, problem", [
    ("batch_size", "x", "batch_size must be an integer, got 'x'"),
    ("lr", "abc", "lr must be a number, got 'abc'"),
    ("epochs", None, "epochs must be an integer, got None"),
    ("workers", -5, "workers must be an integer of at least 0, got -5"),
    ("log_every", 0, "log_every must be at least 1, got 0"),
    ("backbone", "evil", "backbone must be one of resnet50, resnet18, got 'evil'"),
    ("device", "gpu", "device must be auto, cpu, cuda or cuda:N, got 'gpu'"),
    ("pose_kernels", [3, 3], "pose_kernels must be a list of 4 integers, got [3, 3]"),
    ("min_depth", 50.0, "min_depth 50 must be below max_depth 20"),
])
def test_a_hostile_run_json_is_refused_with_the_flags_checks(tmp_path, field, value, problem):
    _run_json(tmp_path, **{field: value}, **({"max_depth": 20.0} if field == "min_depth" else {}))
    with pytest.raises(InputError) as caught:
        load_run(tmp_path)
    assert caught.value.path == str(tmp_path / "run.json") and problem in caught.value.message


@pytest.mark.parametrize("args, line", [
    (["--device", "gpu"], "error: --device must be auto, cpu, cuda or cuda:N, got 'gpu'"),
    (["--backbone", "evil"], "error: --backbone must be one of resnet50, resnet18, got 'evil'"),
    (["--storage-options", "{bad"], "error: --storage-options is not JSON"),
    (["--log-every", "0"], "error: --log-every must be at least 1, got 0"),
    (["--pose-kernels", "7,5"], "error: --pose-kernels wants 4 numbers separated by ',', got '7,5'"),
    (["--ssim-weight", "1.5"], "error: --ssim-weight must be from 0 to 1, got 1.5"),
])
def test_bad_train_options_are_one_line_before_any_work(tmp_path, args, line):
    res = cli("train", "--mix", tmp_path / "mix", "--out", tmp_path / "run", "--workers", "0", *args)
    assert res.exit_code == 2 and res.stderr.strip().startswith(line), res.output
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "run").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="the message names the devices this machine has")
@pytest.mark.parametrize("where", ["flag", "run.json"])
def test_a_cuda_device_the_machine_lacks_is_one_line(tmp_path, where):
    if where == "flag":
        res = cli("train", "--mix", tmp_path / "mix", "--out", tmp_path / "run", "--workers", "0",
                  "--device", "cuda:7")
    else:
        _run_json(tmp_path, device="cuda:7")
        res = cli("train", "--resume", tmp_path)
    assert res.exit_code == 2, res.output
    assert res.stderr.strip().splitlines() == [
        "error: --device cuda:7: this machine has no CUDA device; give --device cpu or auto"]


def test_resume_changes_only_run_options(tmp_path):
    _run_json(tmp_path)
    res = cli("train", "--resume", tmp_path, "--lr", "1e-3", "--no-ssim")
    assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 1, res.output
    assert "leave out --no-ssim, --lr (a resume may change only the run's own: --max-steps," in res.stderr
    _, _, _, config = load_run(tmp_path, **given(TrainConfig, _params(["train"], ["--max-steps", "7", "--quiet"])))
    assert (config.max_steps, config.progress, config.lr) == (7, False, TrainConfig.lr)
