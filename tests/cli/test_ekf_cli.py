"""The `jaxslam demo` and `jaxslam ekf` subcommands (in process, so compiled kernels are shared)."""

from __future__ import annotations

import json

import pytest

from jaxslam.cli.main import main


def test_demo_writes_pictures_and_summary(tmp_path):
    assert main(["demo", "--runs", "8", "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    for png in ("ekf_map.png", "nees.png"):
        assert (tmp_path / png).stat().st_size > 10_000
    assert s["landmarks"] == 36 and s["runs"] == 8 and s["steps"] == 200
    assert 0.0 <= s["nees_in_band_fraction"] <= 1.0
    assert s["mean_landmark_rmse_m"] < 0.3


def test_ekf_utias(tmp_path, data_file):
    data_file("ekf", "utias_mrclam", "MRCLAM_Dataset1")
    assert main(["ekf", "--dataset", "utias", "--robot", "1", "--t-end", "400", "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["ate_m"] < s["odometry_ate_m"]
    assert {"ate_m", "odometry_ate_m", "steps", "landmarks"} <= set(s)
    assert (tmp_path / "utias_trajectories.png").exists()


@pytest.mark.parametrize("argv", [["ekf", "--runs", "0"], ["ekf", "--steps", "0"]])
def test_bad_arguments_fail_cleanly(tmp_path, argv, capsys):
    assert main([*argv, "--out", str(tmp_path)]) == 2
    assert "error" in capsys.readouterr().err


def test_bad_robot_is_a_named_error(tmp_path, data_file, capsys):
    data_file("ekf", "utias_mrclam", "MRCLAM_Dataset1")
    assert main(["ekf", "--dataset", "utias", "--robot", "9", "--out", str(tmp_path)]) == 2
    assert "ConfigError" in capsys.readouterr().err
