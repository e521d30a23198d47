"""The CLI's two kinds of failure: a user's mistake is one `error:` line and exit code 2; a bug keeps its
traceback and exits 1, whatever builtin exception it is (ValueError and KeyError included)."""
from __future__ import annotations

import pytest

import simvodis_data.pipeline.ingest.run

from simvodis_data import pipeline
import simvodis_data.pipeline.mix.materialize  # noqa: F401 (binds pipeline.mix.materialize)
from conftest import cli
from simvodis_data.core.errors import InputError, MissingInput, UsageError


def _raiser(exc: BaseException):
    def run(*args, **kwargs):
        raise exc
    return run


@pytest.mark.parametrize("bug", [ZeroDivisionError("division by zero"), ValueError("an internal invariant"),
                                 KeyError("a missing dict key"), FileNotFoundError("a file the code forgot")])
def test_a_bug_keeps_its_traceback_and_exit_1(bug, tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline.ingest.run, "ingest", _raiser(bug))
    res = cli("ingest", "tum", tmp_path, "--out", tmp_path / "data", "--quiet")
    assert res.exit_code == 1 and res.exception is bug and res.exc_info[2] is not None
    assert "error:" not in res.output


@pytest.mark.parametrize("user", [InputError("/data/x.txt", "bad line", line=3), UsageError("--size wants WxH"),
                                  MissingInput("/data/tum", "no ingest.json")])
def test_an_input_error_is_one_line_and_exit_2(user, tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline.mix.materialize, "mix", _raiser(user))
    res = cli("mix", "--variant", "r", "--data", tmp_path, "--out", tmp_path / "mix", "--quiet")
    assert res.exit_code == 2 and res.stderr.strip().splitlines() == [f"error: {user}"]


def test_option_mistakes_are_input_errors(tmp_path):
    res = cli("ingest", "tum", tmp_path, "--out", tmp_path / "data", "--size", "big", "--quiet")
    assert res.exit_code == 2 and res.stderr.strip() == "error: --size wants WIDTHxHEIGHT, e.g. 640x192; got 'big'"
    res = cli("mix", "--data", tmp_path, "--out", tmp_path / "mix")
    assert res.exit_code == 2 and res.stderr.strip() == "error: give one of --variant NAME or --recipe FILE"


def test_a_path_with_a_newline_stays_on_one_error_line(tmp_path):
    odd = tmp_path / "a\nb\x1b[2J"
    for args in (("eval", "trajectory", odd / "est.txt", odd / "gt.txt"), ("inspect", odd)):
        res = cli(*args)
        lines = res.stderr.strip().splitlines()
        assert res.exit_code == 2 and len(lines) == 1 and "a\\nb\\x1b[2J" in lines[0], res.stderr


def test_inputs_read_whole_must_be_regular_files(tmp_path):
    """A device never ends (its st_size is 0) and a FIFO blocks the open: both refused before a byte is read
    (before the fix the FIFO hung this test and /dev/zero ran out of memory)."""
    import os

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    gt = tmp_path / "gt.txt"
    gt.write_text("0 0 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n")
    cases = [("eval", "trajectory", "/dev/zero", gt), ("eval", "trajectory", fifo, gt),
             ("mix", "--recipe", fifo, "--data", tmp_path, "--out", tmp_path / "m"),
             ("import-weights", "maskrcnn-benchmark", fifo, "--out", tmp_path / "w.pth")]
    for args in cases:
        res = cli(*args)
        lines = res.stderr.strip().splitlines()
        assert res.exit_code == 2 and len(lines) == 1 and "not a regular file" in lines[0], (args, res.output)
