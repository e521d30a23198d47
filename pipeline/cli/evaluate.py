"""`simvodis-data eval depth | pose | trajectory | table`: thin wrappers over pipeline/evaluate (docs/EVAL.md)."""
from __future__ import annotations

from inspect import Parameter, Signature, signature
from pathlib import Path
from typing import Callable, List, Optional

import typer

from ...core.errors import UsageError
from .common import HELP, USER_ERRORS, fail

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Evaluate depth, pose and trajectories with the field's protocols (docs/EVAL.md).")
# Options that the commands share, worded once (typer reads a default's OptionInfo; nothing mutates it).
DEVICE = typer.Option("auto", help="auto | cpu | cuda | cuda:N.")
QUIET = typer.Option(False, "--quiet", help="No progress bar.")

# The options of the commands that run the network over stored frames one at a time (depth, table), added to each
# one's own parameters, which take them as `**network`.
OVER_FRAMES = [Parameter(name, Parameter.KEYWORD_ONLY, annotation=kind, default=default) for name, kind, default in (
    ("frames_step", int, typer.Option(1, help="tum / 7scenes: every Nth frame.")),
    ("batch_size", int, typer.Option(8, "--batch-size", help="Frames per network call.")),
    ("device", str, DEVICE), ("quiet", bool, QUIET))]


def _over_frames(command: Callable) -> Callable:
    """`command` registered with OVER_FRAMES after its own parameters."""
    own = [p for p in signature(command).parameters.values() if p.kind != p.VAR_KEYWORD]
    command.__signature__ = Signature(own + OVER_FRAMES)  # type: ignore[attr-defined]
    return app.command(context_settings=HELP)(command)


def _predictor(run: Optional[Path], checkpoint: Optional[Path], predictions, device: str, batch_size: int):
    given = sum(x is not None and x != [] for x in (run, checkpoint, predictions))
    if given != 1:
        raise UsageError("give exactly one of --run RUN, --checkpoint FILE or --predictions FILE.npy")
    from ..evaluate.predict import Predictor  # after the check: it imports torch

    return Predictor.load(run, checkpoint, device, batch_size) if predictions in (None, []) else None


@_over_frames
def depth(
    split: str = typer.Option(..., "--split", help="eigen (697 KITTI frames), eigen_benchmark (652), make3d (134), "
                                                   "nyu (654), tum, 7scenes (every frame of the test-split sequences)."),
    data: Path = typer.Option(..., "--data", help="DATA folder holding the ingested DATA/<dataset> stores."),
    run: Optional[Path] = typer.Option(None, "--run", help="A training run folder (its last checkpoint)."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="A checkpoint file."),
    predictions: Optional[Path] = typer.Option(None, "--predictions", help="Anyone's (N, h, w) .npy of disparities in "
                                               "the order of the split's list, predicted on the whole source image."),
    predictions_are: str = typer.Option("disparity", help="disparity (monodepth2's --ext_disp_to_eval) or depth."),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for metrics.json, per_frame.csv and PNG panels."),
    protocol: str = typer.Option("paper", help="make3d only: paper (the 1704x511 band vs laser rows 21:33) or godard "
                                               "(2:1 centre crop, rows 17:38, 70 m, log10; a model needs a Make3D store "
                                               "ingested at a 2:1 --size, e.g. 640x320)."),
    cap: Optional[float] = typer.Option(None, help="tum and 7scenes only: depth cap in metres (default 80 as "
                                                   "SimVODIS; 10 is the common indoor choice)."),
    no_median_scaling: bool = typer.Option(False, "--no-median-scaling", help="For metric-depth models."),
    scale_factor: float = typer.Option(1.0, help="Multiply predicted depths by this before any scaling."),
    partial: bool = typer.Option(False, "--partial", help="Evaluate the frames found when some of the split's are not in DATA."),
    sequences: Optional[List[str]] = typer.Option(None, "--sequences", help="tum / 7scenes: test sequences to evaluate "
                                                                        "(comma-separated or repeated)."),
    **network,
) -> None:
    """Depth metrics of one split (abs_rel sq_rel rmse rmse_log a1 a2 a3, per image then averaged)."""
    from ..evaluate.depth import DepthOptions, evaluate_depth, format_result

    try:
        predictor = _predictor(run, checkpoint, predictions, network["device"], network["batch_size"])
        options = DepthOptions(split=split, data=data, out=out, cap=cap, protocol=protocol,
                               median_scaling=not no_median_scaling, scale_factor=scale_factor, partial=partial,
                               sequences=[n for s in sequences or [] for n in s.split(",") if n] or None,
                               frames_step=network["frames_step"], progress=not network["quiet"])
        body = evaluate_depth(options, predictor, predictions, predictions_are)
    except USER_ERRORS as exc:
        fail(exc)
    typer.echo(format_result(body))


@app.command(context_settings=HELP)
def pose(
    data: Path = typer.Option(..., "--data", help="DATA folder holding DATA/kitti-odometry (or DATA/tum, DATA/7scenes)."),
    split: str = typer.Option("kitti", "--split", help="kitti (KITTI odometry's test lists), tum or 7scenes (every "
                                                      "stored frame of the sequences, against their stored poses)."),
    sequences: Optional[List[str]] = typer.Option(None, "--sequences", help="kitti: odometry sequences (default 09,10); "
                                                  "tum / 7scenes: store sequences (default: its test-split ones, as "
                                                  "eval depth; a named sequence may be of any split). Comma-separated "
                                                  "or repeated."),
    run: Optional[Path] = typer.Option(None, "--run", help="A training run folder (its last checkpoint)."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="A checkpoint file."),
    predictions: Optional[List[Path]] = typer.Option(None, "--predictions", help="Per sequence (in --sequences order) "
                                                     "an (N, 4, 4) .npy of relative poses frame k -> k+1 (monodepth2's "
                                                     "poses.npy): N = the test list's lines (kitti) or the evaluated "
                                                     "frames - 1 (tum / 7scenes)."),
    snippet: int = typer.Option(5, help="Snippet length in frames (monodepth2: 5; SimVODIS's own script: 3)."),
    rpe_delta: str = typer.Option("1", help="RPE over N frames, Nm metres, Ndeg degrees or Nrad radians."),
    align: str = typer.Option("sim3", help="Alignment of each whole predicted trajectory before APE, RPE and (kitti) "
                                           "the KITTI benchmark's segment errors: sim3 (monocular), scale, se3 or "
                                           "none."),
    frames_step: int = typer.Option(1, help="tum / 7scenes: every Nth stored frame (the network's triplets are "
                                            "consecutive evaluated frames)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for metrics.json, per_frame.csv, trajectories, top "
                                                           "views (kitti: also the segment errors' CSVs and plots)."),
    partial: bool = typer.Option(False, "--partial", help="kitti: evaluate the steps found when the store lacks some."),
    batch_size: int = typer.Option(8, help="Triplets per network call."),
    device: str = DEVICE,
    quiet: bool = QUIET,
) -> None:
    """Snippet ATE (monodepth2's protocol) with APE/RPE of the whole predicted trajectories: KITTI odometry, TUM
    RGB-D or 7-Scenes."""
    from ..evaluate.pose import PoseOptions, evaluate_pose, format_pose

    try:
        predictor = _predictor(run, checkpoint, predictions or None, device, batch_size)
        names = [n.strip() for s in sequences or [] for n in s.split(",") if n.strip()]
        if split == "kitti":
            names = [f"{int(n):02d}" if n.isdigit() else n for n in names]
        options = PoseOptions(data=data, sequences=tuple(names) or None, out=out, snippet=snippet,
                              rpe_delta=rpe_delta, partial=partial, progress=not quiet, split=split,
                              frames_step=frames_step, align=align)
        body = evaluate_pose(options, predictor, predictions or None)
    except USER_ERRORS as exc:
        fail(exc)
    typer.echo(format_pose(body))


@app.command(context_settings=HELP)
def trajectory(
    estimate: Path = typer.Argument(..., help="The estimated trajectory file."),
    groundtruth: Path = typer.Argument(..., help="The ground-truth trajectory file."),
    format: Optional[str] = typer.Option(None, "--format", help="tum (timestamp tx ty tz qx qy qz qw) or kitti "
                                                                "(12 numbers, 3x4 camera-to-world); default: from the files."),
    align: Optional[str] = typer.Option(None, help="Umeyama alignment: se3, sim3, scale or none. Default sim3 (for "
                                                   "monocular methods; none with --align-origin), where evo aligns "
                                                   "nothing unless asked (evo's -a = se3, -as = sim3, -s = scale)."),
    align_origin: bool = typer.Option(False, "--align-origin", help="Move the estimate rigidly so that its first pose "
                                                                    "is the ground truth's (evo's --align_origin; with "
                                                                    "--align none or scale)."),
    n_to_align: Optional[int] = typer.Option(None, help="Fit the alignment on the first N paired poses (evo's "
                                                        "--n_to_align; default: all)."),
    pose_relation: str = typer.Option("trans", help="Error of APE and RPE: trans (translation, m), rot (||R - I||), "
                                                    "full (||E - I||), angle_deg, angle_rad, point_distance (m) "
                                                    "(evo's --pose_relation; trans = evo's trans_part)."),
    rpe_delta: str = typer.Option("1", help="RPE pairs over N frames, Nm metres of path, Ndeg degrees or Nrad "
                                            "radians of rotation (evo's --delta and --delta_unit f|m|d|r)."),
    all_pairs: bool = typer.Option(False, "--all-pairs", help="RPE from every pose, not consecutive pairs (evo's "
                                                              "--all_pairs)."),
    delta_tol: float = typer.Option(0.1, help="With --all-pairs and a delta in m, deg or rad: relative tolerance "
                                              "of a pair's delta (evo's --delta_tol)."),
    pairs_from_reference: bool = typer.Option(False, "--pairs-from-reference", help="RPE pairs chosen on the ground "
                                                                                    "truth, not the aligned estimate."),
    association: str = typer.Option("tum", help="TUM files: tum (default: the TUM benchmark's one-to-one "
                                                "association, evaluate_ate.py) or evo (each pose of the shorter file "
                                                "to its nearest, evo's default)."),
    max_dt: Optional[float] = typer.Option(None, help="TUM: largest time difference of a pair in s (default 0.02 "
                                                      "with --association tum, 0.01 with evo: evo's --t_max_diff)."),
    offset: float = typer.Option(0.0, help="TUM: seconds added to the estimate's timestamps (evo's --t_offset)."),
    t_start: Optional[float] = typer.Option(None, help="TUM: only ground-truth poses stamped at or after this time "
                                                       "(s, as in the file; evo's --t_start)."),
    t_end: Optional[float] = typer.Option(None, help="TUM: only ground-truth poses stamped at or before this time "
                                                     "(evo's --t_end)."),
    snippet: Optional[int] = typer.Option(None, help="Also monodepth2's snippet ATE over N-frame snippets."),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for metrics.json, per_frame.csv and a top view "
                                                           "(KITTI files: also the segment errors' CSVs and plots)."),
) -> None:
    """APE and RPE of a trajectory against ground truth, with evo's definitions (docs/EVAL.md maps every option
    to evo's); for KITTI files also the KITTI odometry benchmark's segment errors."""
    from ..evaluate.trajectory_files import Metrics, TrajectoryOptions, evaluate_trajectory, format_trajectory

    try:
        if format is not None and format not in ("tum", "kitti"):
            raise UsageError(f"--format must be tum or kitti, got {format!r}")
        metrics = Metrics(relation=pose_relation, all_pairs=all_pairs, delta_tol=delta_tol,
                          pairs_from_reference=pairs_from_reference, n_to_align=n_to_align, align_origin=align_origin)
        options = TrajectoryOptions(format=format, align=align, rpe_delta=rpe_delta, snippet=snippet, max_dt=max_dt,
                                    offset=offset, out=out, association=association, t_start=t_start, t_end=t_end,
                                    metrics=metrics)
        body = evaluate_trajectory(estimate, groundtruth, options)
    except USER_ERRORS as exc:
        fail(exc)
    typer.echo(format_trajectory(body))


@_over_frames
def table(
    run: List[str] = typer.Option(..., "--run", help="LABEL=RUN_FOLDER, repeated: k, o, r, i, a (any subset)."),
    data: Path = typer.Option(..., "--data", help="DATA folder with kitti, make3d, tum and 7scenes stores."),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for table.md, table.csv, table.json and each run's metrics."),
    cap: Optional[float] = typer.Option(None, help="Depth cap of the tum and 7scenes columns (default 80)."),
    partial: bool = typer.Option(False, "--partial", help="Evaluate the frames found where DATA lacks some."),
    **network,
) -> None:
    """The heterogeneity table: ARD, SRD and RMSE on KITTI, Make3D, RGB-D (TUM) and 7-Scenes per variant."""
    from ..evaluate.depth import DepthOptions
    from ..evaluate.table import heterogeneity_table, markdown, parse_runs

    try:
        runs = parse_runs(run)
        options = DepthOptions(split="eigen", data=data, out=out, cap=cap, partial=partial,
                               frames_step=network["frames_step"], progress=not network["quiet"])
        result = heterogeneity_table(runs, options, network["device"], network["batch_size"])
    except USER_ERRORS as exc:
        fail(exc)
    typer.echo(markdown(result))
