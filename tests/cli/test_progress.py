"""Progress bars of the CLI: a known total, compilation as its own step, silent off a terminal
(the tracking pipeline's runs in groups, what its bar counts: tests/tracking/test_cli.py)."""

from __future__ import annotations

import io
import sys

from jaxslam.cli._common import CountBar, StageBar


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _lines(text: str) -> list[str]:
    return [t.strip() for t in text.replace("\r", "\n").split("\n") if t.strip()]


def _terminal(monkeypatch) -> _Terminal:
    # set in the test body: pytest's capture resets sys.stderr after fixtures are set up
    err = _Terminal()
    monkeypatch.setattr(sys, "stderr", err)
    return err


def test_stage_bar_counts_stages(monkeypatch):
    terminal = _terminal(monkeypatch)
    bar = StageBar("cmd", ["read", "compile", "solve"])
    bar("read")
    bar("compile")
    bar("solve")
    bar.close()
    lines = _lines(terminal.getvalue())
    assert any("cmd: compile" in t and "stage 1/3" in t for t in lines)
    assert "stage 3/3" in lines[-1] and "cmd: solve" in lines[-1]


def test_count_bar_shows_compilation_then_counts(monkeypatch):
    terminal = _terminal(monkeypatch)
    bar = CountBar("track")
    bar("F", 0, 10)  # starts: compiling
    bar("F", 0, 10)  # compiled
    bar("F", 4, 10)
    bar("F", 10, 10)
    bar("G", 0, 5)  # a second filter: its own bar
    bar.close()
    lines = _lines(terminal.getvalue())
    assert any("track F: compiling" in t and "0/10" in t for t in lines)
    # (tqdm skips redraws closer than 0.1 s: the 4/10 may not be drawn; the bar's end is)
    assert any("track F (compiled in" in t and "10/10" in t for t in lines)
    assert "track G: compiling" in lines[-1] and "0/5" in lines[-1]


def test_bars_are_silent_off_a_terminal(monkeypatch):
    err = io.StringIO()  # isatty() is False
    monkeypatch.setattr(sys, "stderr", err)
    bar = StageBar("cmd", ["a", "b"])
    bar("a")
    bar("b")
    bar.close()
    cb = CountBar("x")
    cb("F", 0, 3)
    cb("F", 3, 3)
    cb.close()
    assert err.getvalue() == ""


def test_loops_stages_are_the_ones_reported(data_file):
    """``jaxslam loops`` shows the stages ``loop_stages`` lists; ``detect_loops`` reports exactly
    those, in order (Scan Context without verification here: one cheap stage; the verified and
    search paths add their odometry and verification, as listed)."""
    from jaxslam.io.carmen import read_carmen
    from jaxslam.place.loops import LoopOptions, detect_loops, loop_stages

    assert loop_stages(LoopOptions(method="search")) == ["odometry", "detect"]
    assert loop_stages(LoopOptions(method="scancontext", verify=True)) == [
        "odometry", "detect", "verify",
    ]  # fmt: skip
    assert loop_stages(LoopOptions(method="adaboost", verify=False)) == ["train + detect"]
    log = read_carmen(data_file("lidar", "carmen2d", "aces-corrected.log.gz"), max_scans=80)
    opts = LoopOptions(method="scancontext", verify=False, exclude_recent=20)
    seen = []
    res = detect_loops(log, opts, stage=seen.append)
    assert seen == loop_stages(opts) == ["detect"] and len(res.query) > 0
