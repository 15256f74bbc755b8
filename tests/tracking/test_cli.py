"""``jaxslam track``: the subcommand is discovered and rejects bad input with a named error."""

from __future__ import annotations

import pytest

from jaxslam.cli.main import build_parser, main


def test_track_registered_and_validates(tmp_path, capsys):
    args = build_parser().parse_args(["track", "--scenario", "laser", "--out", str(tmp_path)])
    assert args.scenario == "laser" and args.runs == 10
    assert main(["track", "--runs", "0", "--out", str(tmp_path)]) == 2
    assert "ConfigError" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        build_parser().parse_args(["track", "--scenario", "nope", "--out", str(tmp_path)])
