"""The `simvodis-data` command line: thin wrappers over the Python API, one line of error on bad input."""
from __future__ import annotations

import functools
import sys
from inspect import Signature, signature
from pathlib import Path
from typing import List, Optional

import typer
from typer.core import TyperGroup, TyperOption

from ...core.errors import UsageError
from ...core.options import NETWORK, RUN, names, role_of
from ...model.config import TrainConfig
from .common import HELP, USER_ERRORS, fail
from .ingest import at_least, group as ingest_group
from .options import check, flags, given, parameters

class Commands(TyperGroup):
    """The commands; `infer` is built when asked for (`_infer_command`): its camera options are the video and
    folder adapters', and the other commands need not import those."""

    def list_commands(self, ctx: typer.Context) -> list[str]:
        names = super().list_commands(ctx)
        return names if "infer" in names else [*names[:names.index("demo")], "infer", *names[names.index("demo"):]]

    def get_command(self, ctx: typer.Context, name: str):
        if name == "infer" and name not in self.commands:
            self.add_command(typer.main.get_command(_infer_command()), name)
        return super().get_command(ctx, name)


app = typer.Typer(cls=Commands, add_completion=False, no_args_is_help=True, context_settings=HELP,
                  help="Ingest monocular video datasets into Zarr stores, mix them, stream them, train SimVODIS, run it on videos.")

_type_label = TyperOption.display_type_rich


def _flag_label(self: TyperOption, ctx: typer.Context) -> str | None:
    """Typer labels every flag `<bool>` in the help, which reads as if the flag took a value: flags get no label."""
    return None if self.is_flag else _type_label(self, ctx)


TyperOption.display_type_rich = _flag_label

def _storage_options(text: str | None) -> dict | None:
    """--storage-options: a JSON object of fsspec options."""
    import json

    try:
        options = json.loads(text) if text else None
    except json.JSONDecodeError as exc:
        raise UsageError(f"--storage-options is not JSON: {exc}") from None
    if options is not None and not isinstance(options, dict):
        raise UsageError("--storage-options must be a JSON object")
    return options


def run_ingest(dataset: str, paths: List[Path], *, out: str, storage_options: Optional[str], quiet: bool,
               extra: dict, **values) -> None:
    """`ingest DATASET PATHS...` (pipeline/cli/ingest.py builds one per adapter: IngestOptions' options and the
    adapter's own, `extra`)."""
    from ..ingest.run import IngestOptions, dataset_dir, ingest

    try:
        options = IngestOptions(**given(IngestOptions, values), extra={k: v for k, v in extra.items() if v is not None})
        check(options)  # as each option is read: before the ingest takes its lock under --out
        summary = ingest(dataset, paths, out, options, progress=not quiet,
                         storage_options=_storage_options(storage_options))
    except USER_ERRORS as exc:
        fail(exc)
    from .inspect import counts_line

    typer.echo(f"{dataset_dir(out, dataset)}: {counts_line(summary['counts'])}")


app.add_typer(ingest_group(run_ingest), name="ingest")


@app.command()
def inspect(path: str = typer.Argument(..., help="An ingested DATA/<dataset> folder, or a mix folder (an fsspec URL with --html)."),
            html: bool = typer.Option(False, "--html", help="Write the QA page: one self-contained HTML file (PATH/qa.html unless --page)."),
            page: Optional[str] = typer.Option(None, help="With --html: where to write the page (a file or fsspec URL)."),
            storage_options: Optional[str] = typer.Option(None, help="JSON of fsspec storage options for URL paths."),
            quiet: bool = typer.Option(False, "--quiet", help="No progress bar.")) -> None:
    """Print a table of what a store or mix holds and write a preview PNG beside it; --html writes the QA page."""
    from ..storage import location

    try:
        if html or page is not None:
            from .qa_page import write_page

            typer.echo(f"QA page: {write_page(path, page, _storage_options(storage_options), progress=not quiet)}")
            return
        from .inspect import inspect_dataset, inspect_mix

        local = location.local_path(path)
        if local is None:
            raise UsageError(f"{path}: a URL; inspect reads URLs only with --html")
        if (local / "mix.json").is_file():
            typer.echo(inspect_mix(local))
        else:
            typer.echo(inspect_dataset(local))
    except USER_ERRORS as exc:
        fail(exc)


@app.command(context_settings=HELP)
def mix(
    variant: Optional[str] = typer.Option(None, help="A shipped variant: k (KITTI), o (outdoor: KITTI + Malaga), r (RGB-D: TUM RGB-D), i (indoor: ScanNet + NYU + TUM), a (all five)."),
    recipe: Optional[Path] = typer.Option(None, help="A recipe TOML file (datasets, sequences, weights)."),
    data: str = typer.Option("data", "--data", help="DATA folder (or fsspec URL) holding DATA/<dataset>/ stores."),
    out: str = typer.Option(..., "--out", help="Mix folder (or fsspec URL) to write."),
    seed: int = typer.Option(0, help="Shuffle seed: the order is a pure function of it."),
    split: str = typer.Option("train", help="train, or val for the validation mix."),
    size: Optional[str] = typer.Option(None, help="WIDTHxHEIGHT to resize every source to (K follows)."),
    workers: int = typer.Option(2, help="Workers of the local Dask cluster (or threads).", callback=at_least(1)),
    scheduler: Optional[str] = typer.Option(None, help="threads | processes (local Dask cluster) | a Dask scheduler address (default: a local cluster of --workers processes when --workers is above 1, else threads in this process)."),
    storage_options: Optional[str] = typer.Option(None, help="JSON of fsspec storage options for URL paths."),
    shard_triplets: int = typer.Option(32, help="Triplets per shard file."),
    overwrite: bool = typer.Option(False, help="Replace a complete mix at --out."),
    verify: bool = typer.Option(False, "--verify", help="First check every source file against its ingest.json (`verify`)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Mix ingested stores into one shuffled, sharded training set (MIX/: triplets.zarr, manifest.parquet, mix.json)."""
    from ..mix import mix as run_mix
    from ..ingest.options import parse_size
    from ..mix.recipes import variant as shipped

    try:
        if (variant is None) == (recipe is None):
            raise UsageError("give one of --variant NAME or --recipe FILE")
        options = _storage_options(storage_options)
        summary = run_mix(shipped(variant) if variant else recipe, data, out, seed=seed, split=split, workers=workers, scheduler=scheduler,
                          size=parse_size(size) if size else None, storage_options=options,
                          shard_triplets=shard_triplets, overwrite=overwrite, progress=not quiet,
                          verify_sources=verify)
    except USER_ERRORS as exc:
        fail(exc)
    counts = ", ".join(f"{k} {v}" for k, v in summary["counts"]["datasets"].items())
    typer.echo(f"{out}: {summary['triplets']} triplets ({counts}) in {summary['shards']} shards, "
               f"{summary['size'][0]}x{summary['size'][1]}")


@app.command(name="verify")
def verify_command(
    path: str = typer.Argument(..., help="An ingested DATA/<dataset> folder or a mix folder (or fsspec URL)."),
    storage_options: Optional[str] = typer.Option(None, help="JSON of fsspec storage options for URL paths."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Check every shard file against the checksums ingest.json / mix.json record; name each damaged, missing or extra file."""
    from ..storage.verify import verify

    try:
        report = verify(path, _storage_options(storage_options), progress=not quiet)
    except USER_ERRORS as exc:
        fail(exc)
    for line in report.problems + report.notes:
        typer.echo(line, err=True)
    typer.echo(report.summary())
    if not report.ok:
        raise typer.Exit(2)


def train(
    mix: Optional[str] = typer.Option(None, "--mix", help="Training mix folder (or fsspec URL)."),
    val_mix: Optional[str] = typer.Option(None, "--val-mix", help="Validation mix, evaluated every epoch."),
    out: Optional[Path] = typer.Option(None, "--out", help="Run folder: checkpoints, metrics.jsonl, epoch PNGs."),
    resume: Optional[Path] = typer.Option(None, "--resume", help="Continue the run in this folder from its last "
                                          "checkpoint (it keeps run.json's options; the run's own, such as "
                                          "--max-steps, may be given again)."),
    workers: int = typer.Option(2, help="DataLoader worker processes per training process.", callback=at_least(0)),
    storage_options: Optional[str] = typer.Option(None, help="JSON of fsspec storage options for URL mixes."),
    **values,
) -> None:
    """Train SimVODIS from a mix (CPU or CUDA; DDP under torchrun)."""
    try:
        if resume is None and (not mix or not out):  # before torch is imported: the error comes at once
            raise UsageError("give --mix MIX and --out RUN (or --resume RUN)")
        chosen, options = given(TrainConfig, values), _storage_options(storage_options)
        check(TrainConfig(**chosen))  # each option given, before any work
        if resume is not None and (fixed := [n for n in chosen if role_of(TrainConfig, n) != RUN]):
            raise UsageError(f"--resume continues the run with its run.json's options: leave out "
                             f"{flags(TrainConfig, fixed)} (a resume may change only the run's own: "
                             f"{flags(TrainConfig, names(TrainConfig, RUN))})")
    except USER_ERRORS as exc:
        fail(exc)
    if resume is not None or workers:
        from ..stream import workers as stream_workers

        # the workers' server, forked before this process opens a store or runs cv2: it shares torch's memory
        stream_workers.worker_context(fork_here=True)
    from ...model.stopping import Stopped
    from .training import load_run, train_from_mix

    try:
        if resume is not None:
            mix_path, val_path, workers, config = load_run(  # run_dir: where run.json is, also if moved since
                resume, run_dir=str(resume.expanduser()), resume=True, **chosen)
        else:
            mix_path, val_path = mix, val_mix
            config = _fresh_config(str(out.expanduser()) if out else "", chosen)
        check(config)
        check_device(config.device)
        result = train_from_mix(mix_path, config, val_path, workers=workers, storage_options=options)
    except USER_ERRORS as exc:
        fail(exc)
    except Stopped as stop:
        typer.echo(f"{config.run_dir}: {stop}; continue with `simvodis-data train --resume {config.run_dir}`", err=True)
        raise typer.Exit(128 + stop.signum)
    typer.echo(f"{result['run_dir']}: step {result['step']}, epoch {result['epoch']}, loss {result['loss']:.4f}; "
               f"checkpoint {result['checkpoint']}")


def _fresh_config(run_dir: str, chosen: dict) -> TrainConfig:
    """A new run's TrainConfig from the options given: --init's checkpoint names the network (then no network
    option may be given), else the Mask R-CNN weights' semantics decide --encoder and --input-norm."""
    import dataclasses

    from ...model.official import network_fields

    init = chosen.pop("init", None)
    encoder, input_norm = chosen.pop("encoder", None), chosen.pop("input_norm", None)
    if init is not None and (network := [n for n in chosen if role_of(TrainConfig, n) == NETWORK]):
        raise UsageError(f"--init takes the network from its checkpoint: leave out {flags(TrainConfig, network)}")
    config = TrainConfig(run_dir=run_dir, **chosen)
    return dataclasses.replace(config, **network_fields(init, config.maskrcnn_weights, encoder, input_norm))


def check_device(name: str) -> None:
    """A CUDA device the machine has (torch would fail later with a traceback)."""
    if not name.startswith("cuda"):
        return
    import torch

    count, index = torch.cuda.device_count(), int(name.partition(":")[2] or 0)
    if index >= count:
        have = "no CUDA device" if count == 0 else f"{count} CUDA device{'s' if count > 1 else ''} (cuda:0..cuda:{count - 1})"
        raise UsageError(f"--device {name}: this machine has {have}; give --device cpu or auto")


# `train`'s signature: its own parameters, then one option per TrainConfig option (model/config.py)
train.__signature__ = Signature(
    [p for p in signature(train).parameters.values() if p.kind != p.VAR_KEYWORD] + parameters(TrainConfig))
app.command(context_settings=HELP)(train)


@app.command(name="import-weights")
def import_weights(
    kind: str = typer.Argument(..., help="simvodis (a folder of encoder.pth, depth.pth, pose.pth) or maskrcnn-benchmark (its COCO .pth)."),
    source: Path = typer.Argument(..., help="The release folder, or the maskrcnn-benchmark checkpoint file."),
    out: Path = typer.Option(..., "--out", help="simvodis: the checkpoint to write (eval, infer, train --init); maskrcnn-benchmark: the weights file (train --maskrcnn-weights)."),
) -> None:
    """Import the official SimVODIS release or maskrcnn-benchmark's COCO Mask R-CNN, weight for weight."""
    from ...model.official import import_maskrcnn_benchmark, import_simvodis

    try:
        if kind == "simvodis":
            summary = import_simvodis(source, out)
            typer.echo(f"{out}: {summary['tensors']} tensors of the SimVODIS release, trained at "
                       f"{summary['size'][0]}x{summary['size'][1]}; use it with --checkpoint or train --init")
        elif kind == "maskrcnn-benchmark":
            summary = import_maskrcnn_benchmark(source, out)
            typer.echo(f"{out}: {summary['tensors']} Mask R-CNN tensors; use it with train --maskrcnn-weights")
        else:
            raise UsageError(f"import-weights: KIND is simvodis or maskrcnn-benchmark, got {kind!r}")
    except USER_ERRORS as exc:
        fail(exc)


def infer(
    source: Path = typer.Argument(..., help="A video file, an image folder, or an ingested DATA/<dataset> (with --sequence)."),
    out: Path = typer.Option(..., "--out", help="Output folder (written as OUT.partial, renamed when complete)."),
    **values,
) -> None:
    """Camera trajectory, depth, boxes, classes and masks of a video in one pass of a trained SimVODIS."""
    from ..infer.plan import InferOptions, camera_options, plan

    try:
        camera = {o.name: values.pop(o.name) for o in camera_options()}
        options = InferOptions(**given(InferOptions, values), camera=camera)
        # every usage error before torch and the model are imported (seconds on a small machine)
        prepared = plan(source, out, options, warn=lambda line: typer.echo(line, err=True))
        from ..infer.run import infer as run_infer

        summary = run_infer(source, out, options, prepared=prepared)
    except USER_ERRORS as exc:
        fail(exc)
    typer.echo(f"{out}: {summary['frames']} frames ({summary['triplets']} triplets), {summary['detections']} "
               f"detections, {summary['frames_per_s']:.2f} frames/s on {summary['device']}")


@functools.cache  # infer's signature is set once: the root group is built anew by each CliRunner call
def _infer_command() -> typer.Typer:
    """`infer`, built when asked for: its options are InferOptions' and the camera options of the video and
    folder adapters, whose modules (cv2, PIL) other commands need not import."""
    from ..infer.plan import InferOptions, camera_options
    from .ingest import adapter_option

    camera = [adapter_option(o, help_prefix="Video/folder: ") for o in camera_options()]
    own = parameters(InferOptions)
    after = [p.name for p in own].index("sequence") + 1
    infer.__signature__ = Signature(
        [p for p in signature(infer).parameters.values() if p.kind != p.VAR_KEYWORD]
        + own[:after] + camera + own[after:])
    single = typer.Typer(add_completion=False)
    single.command("infer", context_settings=HELP)(infer)
    return single


@app.command()
def demo(out: Optional[Path] = typer.Option(None, help="Folder to keep the demo in (default: a temporary one, removed at the end unless --keep)."),
         keep: bool = typer.Option(False, "--keep", help="Keep the temporary folder (its path is printed)."),
         frames: int = typer.Option(48, help="Frames of the generated sequence.")) -> None:
    """Run the whole pipeline on a generated TUM-format sequence (no download): ingest, inspect, mix, stream, train,
    eval, then infer on a generated video clip."""
    from .demo import run_demo

    try:
        run_demo(out, frames, echo=typer.echo, keep=keep)
    except USER_ERRORS as exc:
        fail(exc)


# `simvodis-data download DATASET [ITEMS...] --to DIR` (download.py)
from .download import command as _download  # noqa: E402

app.command(name="download", context_settings=HELP)(_download)

# `simvodis-data eval depth | pose | trajectory | table` (evaluate.py)
from .evaluate import app as eval_app  # noqa: E402

app.add_typer(eval_app, name="eval")


def main() -> None:
    app()


if __name__ == "__main__":
    sys.exit(main())
