"""The `jaxslam ekf` subcommand (in process, so compiled kernels are shared)."""

from __future__ import annotations

import json
import math

import jax
import numpy as np
import pytest
from scipy.stats import chi2

import jaxslam.cli.ekf as cli_ekf
from jaxslam.cli._common import contract_problems
from jaxslam.cli.main import main


class _Bar:
    """Stands in for the tqdm bar: records what the CLI reports and when."""

    log: list = []

    def __init__(self, iterable=None, *, total=None, desc="", disable=None):
        self.total, self.n = total, 0
        _Bar.log.append(("new", total, desc))

    def update(self, k):
        self.n += k
        _Bar.log.append(("update", k, self.total))

    def reset(self, total=None):
        self.total, self.n = total, 0
        _Bar.log.append(("reset", total))

    def set_description(self, d):
        _Bar.log.append(("desc", d))

    def refresh(self):
        pass

    def close(self):
        _Bar.log.append(("close", self.n, self.total))


@pytest.fixture
def bar_log(monkeypatch):
    _Bar.log = []
    monkeypatch.setattr(cli_ekf, "progress", _Bar)
    return _Bar.log


def test_ekf_sim_writes_pictures_and_summary(tmp_path, bar_log, capsys):
    from jaxslam.ekf.state import EkfParams
    from jaxslam.pipelines.ekf_slam import default_config, monte_carlo
    from jaxslam.sim.worlds import CloisterScenario

    assert main(["ekf", "--dataset", "sim", "--runs", "8", "--out", str(tmp_path)]) == 0
    # the CLI contract (tests/cli/test_contract.py lists this test as the one that covers "ekf")
    assert contract_problems(tmp_path, "ekf") == []
    closing = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("jaxslam ekf: ")]
    assert closing == [
        f"jaxslam ekf: wrote 2 files to {tmp_path} (ekf_map.png, nees.png); "
        + closing[0].split("; ", 1)[1]
    ]
    s = json.loads((tmp_path / "summary.json").read_text())
    for png in ("ekf_map.png", "nees.png"):
        assert (tmp_path / png).stat().st_size > 10_000
    assert s["landmarks"] == 36 and s["runs"] == 8 and s["steps"] == 200
    assert s["filter"] == "fej"  # the consistent filter is the default of the simulated runs
    assert s["mean_landmark_rmse_m"] < 0.3
    # the progress bar: compiled first (its own step), then the 8 runs, all of them counted
    assert bar_log[0] == ("new", 8, "Monte Carlo: compiling (1 groups of 8 runs)")
    assert bar_log[1][0] == "desc" and "compiled in" in bar_log[1][1]
    assert [e for e in bar_log if e[0] == "update"] == [("update", 8, 8)]
    # the same Monte Carlo through the library (run i uses key i), its NEES band from scipy
    sc = CloisterScenario(steps=200)
    mc = monte_carlo(
        jax.random.fold_in(jax.random.PRNGKey(0), 1),
        8,
        EkfParams.from_std(sc.q, sc.s),
        sc,
        default_config(sc, linearization="fej"),
    )
    avg = np.asarray(mc.nees).mean(0)
    lo, hi = chi2.ppf([0.025, 0.975], 8 * 3) / 8
    ok = np.isfinite(avg)
    frac = np.mean((avg[ok] >= lo) & (avg[ok] <= hi))
    np.testing.assert_allclose(s["nees_band"], [lo, hi], rtol=1e-12)
    assert s["nees_in_band_fraction"] == pytest.approx(frac, abs=1e-12)
    assert s["mean_nees"] == pytest.approx(np.nanmean(avg), rel=1e-9)
    # FEJ over 8 runs: inside the band on most steps (the standard filter: 0.80 here, drifting
    # above the band over 100 runs; tests/ekf/test_consistency.py compares the two)
    assert s["nees_in_band_fraction"] >= 0.8


def test_groups_pad_and_cover_every_key():
    from jaxslam.pipelines.ekf_slam import monte_carlo_groups

    assert monte_carlo_groups(70, 32) == (3, 24)  # equal: one compiled program
    assert 3 * 24 >= 70 > 2 * 24
    assert monte_carlo_groups(8, 32) == (1, 8)
    assert monte_carlo_groups(64, 32) == (2, 32)


def test_ekf_utias(tmp_path, data_file, bar_log):
    data_file("ekf", "utias_mrclam", "MRCLAM_Dataset1")
    assert (
        main(
            ["ekf", "--dataset", "utias", "--robot", "1", "--t-end", "400", "--out", str(tmp_path)]
        )
        == 0
    )
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["ate_m"] < s["odometry_ate_m"]
    assert {"ate_m", "odometry_ate_m", "steps", "landmarks"} <= set(s)
    assert (tmp_path / "utias_trajectories.png").exists()
    # the bar's total is the real step count, set once compiled; it advances chunk by chunk
    assert bar_log[0] == ("new", None, "UTIAS robot 1: loading and compiling")
    assert bar_log[1] == ("reset", s["steps"])
    ups = [e[1] for e in bar_log if e[0] == "update"]
    assert ups[0] == 0 and len(ups) == 1 + math.ceil(s["steps"] / 5000)
    assert all(k == 5000 for k in ups[1:-1]) and sum(ups) == s["steps"]
    assert bar_log[-1] == ("close", s["steps"], s["steps"])


@pytest.mark.parametrize("argv", [["ekf", "--runs", "0"], ["ekf", "--steps", "0"]])
def test_bad_arguments_fail_cleanly(tmp_path, argv, capsys):
    assert main([*argv, "--out", str(tmp_path)]) == 2
    assert "error" in capsys.readouterr().err


def test_bad_robot_is_a_named_error(tmp_path, data_file, capsys):
    data_file("ekf", "utias_mrclam", "MRCLAM_Dataset1")
    assert main(["ekf", "--dataset", "utias", "--robot", "9", "--out", str(tmp_path)]) == 2
    assert "ConfigError" in capsys.readouterr().err
