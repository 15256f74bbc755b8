"""Laser SLAM pipeline on a raw Intel prefix: relations error far below the wheel odometry's."""

from __future__ import annotations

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


def test_intel_prefix_relations_error(intel):
    log, rel = intel
    res = run_slam(log, SlamConfig(), relations=rel, build_map=False)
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
