"""`simvodis-data eval table`: the paper's dataset-heterogeneity table (variants k, o, r, i, a tested on KITTI,
Make3D, TUM RGB-D and 7-Scenes; ARD, SRD, RMSE each). Models trained only indoors get "-" on the outdoor
columns, as in the paper (it did not test them there)."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from ...core import durable
from . import report
from .depth import DepthOptions, evaluate_depth
from .predict import Predictor
from ...core.errors import UsageError
from ...core.run_folder import run_file

COLUMNS = (("KITTI", "eigen", "outdoor"), ("Make3D", "make3d", "outdoor"), ("RGB-D", "tum", "indoor"),
           ("7-Scenes", "7scenes", "indoor"))
METRIC_TITLES = (("ARD", "abs_rel"), ("SRD", "sq_rel"), ("RMSE", "rmse"))
ORDER = ("k", "o", "r", "i", "a")
INDOOR_VARIANTS = ("r", "i")


def parse_runs(specs: list[str]) -> dict[str, Path]:
    """`--run LABEL=RUN` (repeated) -> {label: folder}, in the paper's row order (k, o, r, i, a, then others)."""
    runs = {}
    for spec in specs:
        label, sep, path = spec.partition("=")
        if not sep or not label or not path:
            raise UsageError(f"--run wants LABEL=RUN_FOLDER (e.g. k=runs/k), got {spec!r}")
        if label in runs:
            raise UsageError(f"--run {label} is given twice")
        runs[label] = Path(path).expanduser()
    if not runs:
        raise UsageError("give at least one --run LABEL=RUN")
    return dict(sorted(runs.items(), key=lambda kv: (ORDER.index(kv[0]) if kv[0] in ORDER else len(ORDER), kv[0])))


def indoor_only(label: str, run: Path) -> bool:
    """True for a run trained without outdoor triplets: from its mix's counts where readable, else its label."""
    try:
        mix = Path(json.loads(run_file(run).read_text())["mix"])
        environments = json.loads((mix / "mix.json").read_text())["counts"]["environments"]
        return environments.get("outdoor", 0) == 0
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return label in INDOOR_VARIANTS


def heterogeneity_table(runs: dict[str, Path], options: DepthOptions, device: str = "auto", batch_size: int = 8,
                        echo=None) -> dict:
    """Evaluate each run on each column's split (per-run outputs under options.out/<label>/<split>/) and write
    table.md, table.csv and table.json to options.out; returns the table."""
    out = report.prepare(options.out)
    if out is not None:
        (out / "table.json").unlink(missing_ok=True)
    predictors = {label: Predictor.load(run=run, device=device, batch_size=batch_size) for label, run in runs.items()}
    rows: dict[str, dict] = {}
    for label, run in runs.items():
        indoor = indoor_only(label, run)
        rows[label] = {"run": str(run), "indoor_only": indoor, "splits": {}}
        for name, split, environment in COLUMNS:
            if indoor and environment == "outdoor":
                continue
            if echo:
                echo(f"{label}: {split}")
            split_options = replace(options, split=split, cap=options.cap if split in ("tum", "7scenes") else None,
                                    out=out / label / split if out else None)
            body = evaluate_depth(split_options, predictor=predictors[label])
            rows[label]["splits"][split] = {"metrics": body["metrics"], "counts": body["counts"]}
    result = {"columns": [c[0] for c in COLUMNS], "metrics": [m[0] for m in METRIC_TITLES], "rows": rows}
    if out is not None:
        durable.write_text(out / "table.md", markdown(result) + "\n")
        durable.write_text(out / "table.csv", csv_text(result))
        report.write_json(out / "table.json", result)
        report.write_json(out / report.METRICS_FILE, result)  # as every eval command: last, marks the folder complete
    return result


def _cells(result: dict, label: str) -> list[str]:
    splits = result["rows"][label]["splits"]
    cells = []
    for _, split, _ in COLUMNS:
        values = splits.get(split, {}).get("metrics", {})
        cells += [f"{values[m]:.3f}" if m in values else "-" for _, m in METRIC_TITLES]
    return cells


def markdown(result: dict) -> str:
    head = "| Model | " + " | ".join(f"{c} {m}" for c, _, _ in COLUMNS for m, _ in METRIC_TITLES) + " |"
    rule = "| --- |" + " --- |" * (len(COLUMNS) * len(METRIC_TITLES))
    body = [f"| SimVODIS_{label} | " + " | ".join(_cells(result, label)) + " |" for label in result["rows"]]
    return "\n".join([head, rule, *body])


def csv_text(result: dict) -> str:
    head = ["model"] + [f"{c} {m}" for c, _, _ in COLUMNS for m, _ in METRIC_TITLES]
    lines = [",".join(head)] + [",".join([label, *_cells(result, label)]) for label in result["rows"]]
    return "\n".join(lines) + "\n"
