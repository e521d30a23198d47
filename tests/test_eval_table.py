"""`eval table`'s own rules, without a network: the paper's row order, the refusals of --run, which runs are
indoor-only, and the "-" cells of the columns a run was not tested on (the end-to-end table is in test_eval.py)."""
from __future__ import annotations

import json

import pytest

from simvodis_data.core.errors import UsageError
from simvodis_data.pipeline.evaluate import table


def test_runs_come_in_the_papers_row_order():
    runs = table.parse_runs(["zz=runs/zz", "a=runs/a", "k=runs/k", "r=runs/r"])
    assert list(runs) == ["k", "r", "a", "zz"]


@pytest.mark.parametrize("specs,message", [([], "at least one"), (["k"], "LABEL=RUN"), (["=runs/k"], "LABEL=RUN"),
                                           (["k=runs/1", "k=runs/2"], "twice")])
def test_bad_runs_are_one_line(specs, message):
    with pytest.raises(UsageError, match=message):
        table.parse_runs(specs)


def test_indoor_only_reads_the_mix_and_falls_back_to_the_label(tmp_path):
    mix = tmp_path / "mix"
    mix.mkdir()
    (mix / "mix.json").write_text(json.dumps({"counts": {"environments": {"indoor": 10}}}))
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"mix": str(mix)}))
    assert table.indoor_only("k", run)  # the mix says indoor only, whatever the label
    (mix / "mix.json").write_text(json.dumps({"counts": {"environments": {"indoor": 10, "outdoor": 3}}}))
    assert not table.indoor_only("r", run)
    missing = tmp_path / "gone"
    assert table.indoor_only("r", missing) and not table.indoor_only("k", missing)


def test_untested_columns_are_dashes_in_markdown_and_csv():
    metrics = {"abs_rel": 0.1234, "sq_rel": 0.5, "rmse": 2.0}
    result = {"rows": {"r": {"splits": {"tum": {"metrics": metrics}}}}}
    md = table.markdown(result).splitlines()
    assert md[0].startswith("| Model | KITTI ARD") and len(md) == 3
    cells = md[2].strip("| ").split(" | ")
    assert cells[0] == "SimVODIS_r" and cells[1:7] == ["-"] * 6 and cells[7:10] == ["0.123", "0.500", "2.000"]
    assert table.csv_text(result).splitlines()[1] == "r," + ",".join(["-"] * 6 + ["0.123", "0.500", "2.000"] + ["-"] * 3)
