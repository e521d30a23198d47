"""The `simvodis-data` command line: thin wrappers over the Python API, one line of error on bad input."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer
from typer.core import TyperOption

from ...core.errors import UsageError
from .common import HELP, USER_ERRORS, fail
from .ingest import at_least, group as ingest_group

app = typer.Typer(add_completion=False, no_args_is_help=True, context_settings=HELP,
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


def _min_motion(text: str) -> tuple[float, float]:
    import math

    try:
        trans, rot = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"--min-motion wants METRES,DEGREES (two numbers), got {text!r}") from None
    if not (math.isfinite(trans) and math.isfinite(rot) and trans >= 0 and rot >= 0):
        raise UsageError(f"--min-motion wants two numbers of at least 0, got {text!r}")
    return trans, rot


def run_ingest(dataset: str, paths: List[Path], *, out: str, size: str, fit: str, triplet_dt: Optional[float],
               split: str, min_motion: str, on_error: str, max_skipped: float, allow_no_triplets: bool,
               overwrite: bool, workers: int, scheduler: Optional[str],
               sequences: Optional[str], storage_options: Optional[str], quiet: bool, extra: dict) -> None:
    """`ingest DATASET PATHS...` (pipeline/cli/ingest.py builds one per adapter, with the adapter's options)."""
    from ..ingest.run import IngestOptions, dataset_dir, ingest
    from ..ingest.normalize import parse_size

    try:
        trans, rot = _min_motion(min_motion)
        options = IngestOptions(size=parse_size(size), fit=fit, triplet_dt=triplet_dt, split=split,
                                min_motion=(trans, rot), on_error=on_error, max_skipped=max_skipped,
                                allow_no_triplets=allow_no_triplets, overwrite=overwrite, workers=workers,
                                scheduler=scheduler, sequences=sequences.split(",") if sequences else None,
                                extra={k: v for k, v in extra.items() if v is not None})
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
    from ..ingest.normalize import parse_size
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


@app.command(context_settings=HELP)
def train(
    mix: Optional[str] = typer.Option(None, "--mix", help="Training mix folder (or fsspec URL)."),
    val_mix: Optional[str] = typer.Option(None, "--val-mix", help="Validation mix, evaluated every epoch."),
    out: Optional[Path] = typer.Option(None, "--out", help="Run folder: checkpoints, metrics.jsonl, epoch PNGs."),
    resume: Optional[Path] = typer.Option(None, "--resume", help="Continue the run in this folder from its last checkpoint."),
    epochs: int = typer.Option(25, help="Epochs (the paper's 25)."),
    batch_size: int = typer.Option(4, help="Triplets per step and process."),
    lr: float = typer.Option(2e-5, help="Adam learning rate (StepLR: times --lr-gamma every --lr-step epochs)."),
    lr_step: int = typer.Option(15, min=1, help="Epochs between learning-rate steps (the paper: 15)."),
    lr_gamma: float = typer.Option(0.1, min=0.0, max=1.0, help="Factor of each learning-rate step."),
    max_steps: Optional[int] = typer.Option(None, min=0, help="Stop after this many steps (short runs); 0 saves the initialised network (an untrained baseline with the run's seed)."),
    checkpoint_every: Optional[int] = typer.Option(None, min=1, help="Also checkpoint every N steps (default: epoch ends only)."),
    log_every: Optional[int] = typer.Option(None, min=1, help="Log every N steps to metrics.jsonl (default 10; the last step of each epoch always)."),
    seed: int = typer.Option(0, help="Seed of the stream order, augmentation and initialisation."),
    workers: int = typer.Option(2, help="DataLoader worker processes per training process.", callback=at_least(0)),
    device: str = typer.Option("auto", help="auto (CUDA when present) | cpu | cuda | cuda:N."),
    backbone: str = typer.Option("resnet50", help="resnet50 (the paper's Mask R-CNN R50-FPN) or resnet18 (only for fast tests: random weights, no COCO weights exist for it)."),
    maskrcnn_weights: str = typer.Option("coco", help="coco (torchvision's cache) or a state-dict file path (also one of `import-weights maskrcnn-benchmark`)."),
    init: Optional[Path] = typer.Option(None, "--init", help="Fine-tune: start from this checkpoint's weights and network (a run's, or an imported release: `import-weights`)."),
    encoder: Optional[str] = typer.Option(None, help="Mask R-CNN semantics: torchvision or maskrcnn-benchmark (default: what --maskrcnn-weights holds)."),
    input_norm: Optional[str] = typer.Option(None, help="Encoder input: imagenet (torchvision's weights), simvodis (the official trainer's; default for maskrcnn-benchmark's) or bgr255 (maskrcnn-benchmark's own)."),
    no_pretrained: bool = typer.Option(False, "--no-pretrained", help="Random Mask R-CNN weights (tests, smoke runs)."),
    finetune_encoder: bool = typer.Option(False, help="Train the Mask R-CNN backbone too (SimVODIS freezes it)."),
    encoder_norm: str = typer.Option("frozen", help="frozen (Mask R-CNN's FrozenBatchNorm) or batch (trainable BatchNorm: "
                                                    "for a backbone trained from random weights, with --no-pretrained "
                                                    "--finetune-encoder)."),
    pose_level: str = typer.Option("p2", help="FPN level of the pose branch: p2 (the paper) or p3 (cheaper)."),
    pose_kernels: str = typer.Option("7,5,5,3", help="Pose branch kernel sizes. The default is what SimVODIS's released code uses; the paper's architecture table lists 7,5,3,7."),
    scales: int = typer.Option(1, help="Loss scales: 1 (the paper) or 4 (ablation)."),
    no_automask: bool = typer.Option(False, "--no-automask", help="Ablation: no auto-masking."),
    no_min_reprojection: bool = typer.Option(False, "--no-min-reprojection", help="Ablation: average, not minimum."),
    no_ssim: bool = typer.Option(False, "--no-ssim", help="Ablation: L1 only."),
    min_depth: float = typer.Option(0.1, min=1e-3, help="Nearest depth the network can predict (metres, up to scale)."),
    max_depth: float = typer.Option(100.0, min=1e-2, help="Farthest depth the network can predict (metres, up to scale)."),
    smoothness_weight: float = typer.Option(1e-3, min=0.0, help="Weight of the edge-aware disparity smoothness."),
    norm_batches: int = typer.Option(8, min=0, help="Training batches over which the trainable BatchNorms' running statistics are recomputed at the current weights before each checkpoint and validation (0: not; training only)."),
    bn_momentum: float = typer.Option(0.1, min=1e-4, max=1.0, help="Momentum of the trainable BatchNorms' running statistics between those recomputations (training only: an imported network computes the same)."),
    storage_options: Optional[str] = typer.Option(None, help="JSON of fsspec storage options for URL mixes."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Train SimVODIS from a mix (CPU or CUDA; DDP under torchrun)."""
    import json

    if resume is None and (not mix or not out):  # before torch is imported: the error comes at once
        fail(UsageError("give --mix MIX and --out RUN (or --resume RUN)"))
    if resume is not None or workers:
        from ..stream import workers as stream_workers

        # the workers' server, forked before this process opens a store or runs cv2: it shares torch's memory
        stream_workers.worker_context(fork_here=True)
    import dataclasses

    from ...model.official import network_fields  # the network --init or the weights name
    from ...model.config import TrainConfig
    from ...model.train import Stopped
    from .training import load_run, train_from_mix

    try:
        if resume is not None:
            mix_path, val_path, workers, config = load_run(  # run_dir: where run.json is, also if moved since
                resume, run_dir=str(resume.expanduser()), resume=True, progress=not quiet, max_steps=max_steps,
                checkpoint_every=checkpoint_every, log_every=log_every)
        else:
            kernels = tuple(int(k) for k in pose_kernels.split(","))
            if len(kernels) != 4:
                raise UsageError(f"--pose-kernels wants 4 sizes, got {pose_kernels!r}")
            if min_depth >= max_depth:
                raise UsageError(f"--min-depth {min_depth:g} must be below --max-depth {max_depth:g}")
            mix_path, val_path, config = mix, val_mix, TrainConfig(
                run_dir=str(out.expanduser()), epochs=epochs, batch_size=batch_size, lr=lr, lr_step=lr_step,
                lr_gamma=lr_gamma, max_steps=max_steps,
                checkpoint_every=checkpoint_every, log_every=log_every or 10, seed=seed, device=device,
                backbone=backbone, pretrained=not no_pretrained, maskrcnn_weights=maskrcnn_weights,
                finetune_encoder=finetune_encoder, encoder_norm=encoder_norm, pose_kernels=kernels, pose_level=pose_level, scales=scales,
                no_automask=no_automask, no_min_reprojection=no_min_reprojection, no_ssim=no_ssim,
                min_depth=min_depth, max_depth=max_depth,
                smoothness_weight=smoothness_weight, norm_batches=norm_batches, bn_momentum=bn_momentum,
                progress=not quiet)
            # --init's checkpoint names the network (its fields replace the options'), else the weights' semantics
            config = dataclasses.replace(config, **network_fields(init, maskrcnn_weights, encoder, input_norm))
        result = train_from_mix(mix_path, config, val_path, workers=workers,
                                storage_options=json.loads(storage_options) if storage_options else None)
    except USER_ERRORS as exc:
        fail(exc)
    except Stopped as stop:
        typer.echo(f"{config.run_dir}: {stop}; continue with `simvodis-data train --resume {config.run_dir}`", err=True)
        raise typer.Exit(128 + stop.signum)
    typer.echo(f"{result['run_dir']}: step {result['step']}, epoch {result['epoch']}, loss {result['loss']:.4f}; "
               f"checkpoint {result['checkpoint']}")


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


@app.command(context_settings=HELP)
def infer(
    source: Path = typer.Argument(..., help="A video file, an image folder, or an ingested DATA/<dataset> (with --sequence)."),
    out: Path = typer.Option(..., "--out", help="Output folder (written as OUT.partial, renamed when complete)."),
    run: Optional[Path] = typer.Option(None, "--run", help="A training run folder: its last checkpoint."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="A checkpoint file."),
    sequence: Optional[str] = typer.Option(None, help="The sequence of an ingested DATA/<dataset>."),
    intrinsics: Optional[str] = typer.Option(None, help="Video/folder: fx,fy,cx,cy in source pixels."),
    calib: Optional[Path] = typer.Option(None, help="Video/folder: OpenCV YAML/XML or JSON calibration file."),
    fov: Optional[float] = typer.Option(None, help="Video/folder: horizontal field of view in degrees (approximate K)."),
    fps: Optional[float] = typer.Option(None, help="Folder: frame rate when file names are not times."),
    triplet_dt: Optional[float] = typer.Option(None, help="Triplet step in seconds (default: the run's, else by --environment, or the store's)."),
    environment: Optional[str] = typer.Option(None, help="Video/folder: indoor | outdoor (sets the default triplet step; default: the run's, else outdoor)."),
    size: Optional[str] = typer.Option(None, help="Video/folder: WIDTHxHEIGHT the network sees (default: the size the run trained on, else 640x192)."),
    fit: str = typer.Option("crop", help="Video/folder: crop (centre-crop to the aspect, then resize) or resize."),
    score: float = typer.Option(0.7, help="Keep detections scoring at least this."),
    max_detections: int = typer.Option(100, help="At most this many detections per frame (the best scoring)."),
    device: str = typer.Option("auto", help="auto (CUDA when present) | cpu | cuda | cuda:N."),
    batch_size: int = typer.Option(4, help="Frames per backbone call."),
    rerun: Optional[Path] = typer.Option(None, "--rerun", help="Also write a Rerun recording (needs the `rerun` extra)."),
    overwrite: bool = typer.Option(False, help="Replace an OUT (and --rerun file) that infer wrote before."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Camera trajectory, depth, boxes, classes and masks of a video in one pass of a trained SimVODIS."""
    from ..infer.plan import InferOptions, plan
    from ..ingest.normalize import parse_size

    try:
        camera = {"intrinsics": intrinsics, "calib": calib, "fov": fov, "fps": fps, "environment": environment}
        options = InferOptions(run=run, checkpoint=checkpoint, sequence=sequence, fit=fit, triplet_dt=triplet_dt,
                               size=parse_size(size) if size else None, camera=camera, score=score,
                               max_detections=max_detections, device=device, batch_size=batch_size, rerun=rerun,
                               overwrite=overwrite, progress=not quiet)
        # every usage error before torch and the model are imported (seconds on a small machine)
        prepared = plan(source, out, options, warn=lambda line: typer.echo(line, err=True))
        from ..infer.run import infer as run_infer

        summary = run_infer(source, out, options, prepared=prepared)
    except USER_ERRORS as exc:
        fail(exc)
    typer.echo(f"{out}: {summary['frames']} frames ({summary['triplets']} triplets), {summary['detections']} "
               f"detections, {summary['frames_per_s']:.2f} frames/s on {summary['device']}")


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
