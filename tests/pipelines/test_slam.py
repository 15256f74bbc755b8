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


def test_config_errors():
    with pytest.raises(ConfigError):
        SlamConfig(odometry="imu")
    with pytest.raises(ConfigError):
        SlamConfig(backend="ceres")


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
