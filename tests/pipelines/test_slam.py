"""Laser SLAM pipeline on a raw Intel prefix: relations error far below the wheel odometry's."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from jaxslam.errors import ConfigError
from jaxslam.pipelines.slam import SlamConfig, run_slam

PREFIX = 1000


@pytest.fixture(scope="module")
def intel(data_file):
    from jaxslam.io.carmen import read_carmen
    from jaxslam.io.relations import read_relations

    jax.config.update("jax_enable_x64", True)
    log = read_carmen(data_file("lidar", "radish", "intel.clf.bz2"), max_scans=PREFIX)
    rel = read_relations(data_file("lidar", "relations", "intel.relations"))
    return log, (rel.t1, rel.t2, rel.delta)


@pytest.fixture(scope="module")
def intel_run(intel):
    log, rel = intel
    return run_slam(log, SlamConfig(), relations=rel, build_map=False)


def test_intel_prefix_relations_error(intel_run):
    res = intel_run
    s = res.summary()
    assert s["scans"] == PREFIX and s["relations_used"] > 80
    assert s["relations_trans_m"] < 0.05
    # on this prefix the relations are short (no loop crossed yet): wheel odometry is off mostly in
    # rotation, which the matcher must cut several-fold
    assert s["relations_rot_deg"] < s["wheel_relations_rot_deg"] / 3
    assert np.all(np.isfinite(res.poses))


def test_polish_on_the_sharp_field_lowers_the_relations_error(intel, intel_run):
    """The same prefix without the front end's polish (20 steps on the search field alone, the
    configuration before it): measured 0.0253 m / 0.204 deg against the polished 0.0171 m /
    0.186 deg on these 93 relations (before the search margin: 0.0292 / 0.225 against
    0.0163 / 0.171)."""
    import dataclasses

    from jaxslam.registration.correlative import CorrelativeConfig

    log, rel = intel
    base = SlamConfig()
    fe = dataclasses.replace(
        base.frontend, polish_scale=0.0, matcher=CorrelativeConfig(refine_iterations=20)
    )
    off = run_slam(log, dataclasses.replace(base, frontend=fe), relations=rel, build_map=False)
    s, s_off = intel_run.summary(), off.summary()
    assert s["relations_used"] == s_off["relations_used"] > 80
    assert s["relations_trans_m"] < 0.8 * s_off["relations_trans_m"]
    assert s["relations_rot_deg"] < s_off["relations_rot_deg"]


def test_config_errors():
    with pytest.raises(ConfigError):
        SlamConfig(odometry="imu")
    with pytest.raises(ConfigError):
        SlamConfig(backend="ceres")
    with pytest.raises(ConfigError, match="sparse_spacing"):
        SlamConfig(sparse_spacing=0.0)
    from jaxslam.pipelines._slam_frontend import FrontEndConfig

    with pytest.raises(ConfigError, match="polish_scale"):
        FrontEndConfig(polish_scale=1.5)
    with pytest.raises(ConfigError, match="polish_max_shift"):
        FrontEndConfig(polish_max_shift=0.0)
    with pytest.raises(ConfigError, match="search_margin"):
        FrontEndConfig(search_margin=-0.01)
    with pytest.raises(ConfigError, match="search_gate"):
        FrontEndConfig(search_gate=(0.02, 0.01))  # a gate needs the margin
    with pytest.raises(ConfigError, match="search_gate"):
        FrontEndConfig(search_margin=0.01, search_gate=(-0.02, 0.01))


def test_sparse_logs_take_every_search():
    """The prior's basin is kept (margin, gate) on dense logs only: the scans' spacing is the
    median step of the odometry fields."""
    from jaxslam.pipelines.slam import frontend_config, scan_spacing

    odo = np.array([[0.0, 0.0, 0.0], [0.3, 0.4, 0.0], [0.3, 0.4, 1.0], [1.3, 0.4, 0.0]])
    assert scan_spacing(odo) == pytest.approx(0.5)  # steps 0.5, 0, 1.0
    assert scan_spacing(odo[:1]) == 0.0
    cfg = SlamConfig()
    dense, sparse = frontend_config(cfg, 180, 0.05), frontend_config(cfg, 180, 0.97)
    assert dense.search_margin == cfg.frontend.search_margin > 0
    assert dense.search_gate == cfg.frontend.search_gate
    assert sparse.search_margin is None and sparse.search_gate is None
    assert sparse.beams == dense.beams == 180


def test_search_margin_and_gate_at_their_limits(intel):
    """An infinite margin keeps the refinement from the prior: the poses equal a front end whose
    search window is the prior alone. A gate of (0, 0) never skips a search: the poses equal
    those without a gate. On real scans (Intel 300-359, the robot moving)."""
    import dataclasses

    import jax.numpy as jnp

    from jaxslam.io.carmen import scans_to_points
    from jaxslam.pipelines import _slam_frontend as F
    from jaxslam.pipelines.slam import frontend_config
    from jaxslam.registration.correlative import CorrelativeParams

    log, _ = intel
    pts, mask = scans_to_points(log, max_range=20.0)
    s = slice(300, 360)
    X = F.FrontEndInputs(jnp.asarray(pts[s]), jnp.asarray(mask[s]), jnp.asarray(log.odom[s]))
    prm = CorrelativeParams.default(jnp.float64)
    base = dataclasses.replace(frontend_config(SlamConfig(), pts.shape[1]), search_gate=None)

    def poses(cfg):
        return np.asarray(jax.jit(lambda x: F.run_sequence(x, prm, cfg).pose)(X))

    one = dataclasses.replace(
        base.matcher, linear_window=0.0, angular_window=0.0
    )  # the search returns the prior
    np.testing.assert_allclose(
        poses(dataclasses.replace(base, search_margin=float("inf"))),
        poses(dataclasses.replace(base, search_margin=None, matcher=one)),
        rtol=0, atol=1e-9,
    )  # fmt: skip
    margin_only = poses(base)
    np.testing.assert_allclose(
        poses(dataclasses.replace(base, search_gate=(0.0, 0.0))), margin_only, rtol=0, atol=1e-9
    )
    # and the margin matters on these scans: without it the poses differ
    always = poses(dataclasses.replace(base, search_margin=None))
    assert np.max(np.abs(always - margin_only)) > 1e-6


def test_slam_cli_ctrl_c_writes_every_output(intel_run, data_file, tmp_path, ctrl_c_at_update):
    """``jaxslam slam LOG`` interrupted by a SIGINT after its first chunk: it stops at that chunk,
    solves and maps what it has and writes every output, marked ``interrupted``."""
    from jaxslam.cli._common import contract_problems
    from jaxslam.cli.main import main
    from jaxslam.io.mapserver import read_map
    from jaxslam.pipelines.slam import SlamConfig

    ctrl_c_at_update(4)  # update 1 is the CLI's own (scan 0); 2-4 are the first three chunks
    done = 1 + 3 * SlamConfig().chunk
    log_f = data_file("lidar", "radish", "intel.clf.bz2")
    assert main(["slam", str(log_f), "--max-scans", str(PREFIX), "--out", str(tmp_path)]) == 0
    # the CLI contract (tests/cli/test_contract.py lists this test as the one that covers "slam")
    assert contract_problems(tmp_path, "slam") == []
    s = json.loads((tmp_path / "summary.json").read_text())
    assert sorted(o["path"] for o in s["outputs"]) == sorted(
        [
            "trajectory.tum",
            "trajectory.csv",
            "graph.g2o",
            "map.pgm",
            "map.yaml",
            "map.png",
            "loops.png",
        ]
    )
    assert s["interrupted"] is True and s["scans"] == done < PREFIX
    rows = np.loadtxt(tmp_path / "trajectory.csv", delimiter=",", skiprows=1)
    assert rows.shape == (done, 5) and np.all(np.isfinite(rows))
    # the same scans of the uninterrupted run: the cut changes nothing before it but the last
    # solve (a few cm where a loop was closed)
    assert np.max(np.abs(rows[:, 2:4] - intel_run.poses[:done, :2])) < 0.1
    m = read_map(tmp_path / "map.yaml")
    assert s["keyframes"] > 3 and (m.data == 100).sum() > 300 and (m.data == 0).sum() > 3000
    for f in ("trajectory.tum", "graph.g2o", "map.pgm", "map.png"):
        assert (tmp_path / f).stat().st_size > 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left


def test_slam_cli_on_a_corrected_log_with_noisy_odometry(data_file, tmp_path):
    """``--odometry-noise``: a corrected log's odometry (its reference) is replaced by the noisy
    increments of ``jaxslam.sim.odometry``; the ATE against the reference is reported and the
    scan matching brings it well below that odometry's own."""
    from jaxslam.cli.main import main
    from jaxslam.io.carmen import read_carmen
    from jaxslam.pipelines.slam_metrics import ate_se2
    from jaxslam.sim.odometry import OdometryNoise, noisy_odometry

    f = data_file("lidar", "carmen2d", "aces-corrected.log.gz")
    n, noise = 150, ["0.05", "0.05", "0.02"]
    argv = ["slam", str(f), "--max-scans", str(n), "--loops", "none", "--odometry-noise", *noise]
    argv += ["--prior-weights", "3", "3"]  # scans ~1 m apart: a stronger motion prior
    assert main([*argv, "--seed", "4", "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    log = read_carmen(f, max_scans=n)
    odo = noisy_odometry(log.poses, OdometryNoise(*map(float, noise)), seed=4)
    odo_ate = ate_se2(odo[:, :2], log.poses[:, :2])
    assert odo_ate > 0.5  # the prior is far from the answer...
    assert s["scans"] == n and s["ate_m"] < odo_ate / 3  # ...and the matcher corrects it


NOISE = (0.05, 0.05, 0.02)  # the corrected logs' protocol (benchmarks/slam.py): seed 0


def _corrected_runs(data_file, name):
    """The corrected log ``name`` with simulated wheel odometry: (noisy odometry's ATE, the
    summary without loops, the summary with the windowed loop search)."""
    import dataclasses

    from jaxslam.io.carmen import read_carmen
    from jaxslam.pipelines.slam_metrics import ate_se2
    from jaxslam.sim.odometry import OdometryNoise, noisy_odometry

    log = read_carmen(data_file("lidar", "carmen2d", f"{name}-corrected.log.gz"))
    odo = noisy_odometry(log.poses, OdometryNoise(*NOISE), seed=0)
    noisy = dataclasses.replace(log, odom=odo)
    out = [ate_se2(odo[:, :2], log.poses[:, :2])]
    for loops in ("none", "search"):
        cfg = SlamConfig(loops=loops, prior_weights=(3.0, 3.0))
        out.append(run_slam(noisy, cfg, reference=log.poses, build_map=False).summary())
    return out


def test_loop_closure_lowers_the_ate_on_a_corrected_log(data_file):
    """ACES (440 scans ~1 m apart, one large loop and corridors): the front end brings the noisy
    odometry's ATE down several-fold, and the verified loops lower it again by a third or more,
    almost all of them right (both scans within 3 m in the reference)."""
    odo_ate, none, search = _corrected_runs(data_file, "aces")
    assert none["loops_accepted"] == 0 and search["loops_accepted"] >= 20
    assert none["ate_m"] < odo_ate / 5
    assert search["ate_m"] < 0.65 * none["ate_m"]
    assert search["loops_precision"] >= 0.9


@pytest.mark.slow
@pytest.mark.parametrize("name", ["intel", "csail", "freiburg-079"])
def test_loop_closure_lowers_the_ate_on_more_corrected_logs(data_file, name):
    """The same protocol on three more corrected logs (with ACES, the issue's four): loops lower
    the ATE on each."""
    odo_ate, none, search = _corrected_runs(data_file, name)
    assert none["ate_m"] < odo_ate / 2  # measured: Intel 9.1x, CSAIL 12x, FR079 2.9x
    assert search["ate_m"] < 0.9 * none["ate_m"]
    assert search["loops_precision"] >= 0.9
