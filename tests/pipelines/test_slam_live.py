"""Live SLAM: the emulator serves a robot driving through a generated world, the real driver reads
it over the pty, ``jaxslam slam --port`` maps it; the map and trajectory are checked against the
world and the emulator's truth."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from jaxslam.cli.main import main
from jaxslam.errors import ConfigError
from jaxslam.io.mapserver import read_map
from jaxslam.io.rplidar_emulator import RPLidarEmulator
from jaxslam.pipelines.map_metrics import map_on_world_grid, occupied_iou, seen_world_cells
from jaxslam.pipelines.slam_live import bin_scan, read_truth
from jaxslam.sim.gridworld import generate_world
from jaxslam.sim.laser import LiveWorld

START = (7.5, 1.5, np.pi / 2)  # world seed 3: a room x 6-9 m, y 0-6 m, heading to the route
ROUTE = np.array([[7.5, 4.0], [8.5, 4.0], [8.5, 1.5]])
SCANS = 60
SPEED = 2.0  # the device's stream 2x faster than real time: 11 revolutions/s
IOU_MIN = 0.8
ATE_MAX = 0.03  # metres, world frame, no alignment: measured 0.009; matcher off: 1.98


@pytest.fixture(scope="module")
def world():
    return generate_world(3)


@pytest.fixture(scope="module")
def live_run(world, tmp_path_factory):
    """One live run: emulator (robot on the route, one walker) -> pty -> driver -> SLAM."""
    tmp = tmp_path_factory.mktemp("live")
    # the CLI turns x64 on: turn it on first so the scene's kernels compile once, not again
    # under the first scan request (which would stall the stream past the driver's timeout)
    jax.config.update("jax_enable_x64", True)
    scene = LiveWorld(world, start=START, route=ROUTE, people=1, seed=4)
    emu = RPLidarEmulator(
        seed=5, realtime=True, speed=SPEED, scene=scene, truth_path=tmp / "truth.csv"
    )
    args = [
        "slam",
        "--port",
        None,
        "--scans",
        str(SCANS),
        "--initial-pose",
        *map(str, START),
        "--motor",
        "pwm",
        "--timeout",
        "10",
        "--truth",
        str(tmp / "truth.csv"),
        "--out",
        str(tmp / "out"),
    ]
    with emu:
        args[2] = emu.port
        assert main(args) == 0
    assert emu.error is None
    s = json.loads((tmp / "out" / "summary.json").read_text())
    return tmp, s


def test_live_map_agrees_with_the_world(live_run, world):
    tmp, s = live_run
    assert (
        s["scans_received"] == SCANS
        and s["scans_processed"] == SCANS
        and s["stop_reason"] == "scans"
    )
    assert s["interrupted"] is False and s["scans_dropped_unprocessed"] == 0
    truth = read_truth(tmp / "truth.csv")
    assert len(truth) >= SCANS and np.allclose(truth[0, 2:], START, atol=1e-6)
    assert s["truth_matched"] == SCANS and s["truth_path_m"] > 2.0  # the robot drove
    m = read_map(tmp / "out" / "map.yaml")
    occ, outside = map_on_world_grid(m, world)
    seen = seen_world_cells(world, truth[s["keyframe_scans"], 2:5])
    iou = occupied_iou(occ, seen, outside)
    print(
        f"live SLAM: IoU {iou:.3f}, ATE {s['ate_world_m']:.4f} m, lag mean {s['lag_mean_s']:.3f} s "
        f"max {s['lag_max_s']:.3f} s"
    )
    assert seen.sum() > 300 and occ.sum() > 300
    assert iou >= IOU_MIN
    # the metric can fail: the same map three cells off (a frame error) is far below the bound
    assert occupied_iou(np.roll(occ, 3, axis=1), seen, outside) < 0.6
    assert s["ate_world_m"] < ATE_MAX and s["ate_m"] < ATE_MAX
    rows = np.loadtxt(tmp / "out" / "trajectory.csv", delimiter=",", skiprows=1)
    assert rows.shape == (SCANS, 5) and np.allclose(rows[0, 2:], START, atol=1e-9)
    np.testing.assert_array_equal(rows[:, 0], np.arange(SCANS))
    for f in ("trajectory.tum", "graph.g2o", "map.pgm", "map.png", "loops.png"):
        assert (tmp / "out" / f).stat().st_size > 0


OUTPUTS = (
    "trajectory.tum",
    "trajectory.csv",
    "graph.g2o",
    "map.pgm",
    "map.yaml",
    "map.png",
    "loops.png",
)


def _short_run(world, tmp, faults=None, initial_pose=True):
    scene = LiveWorld(world, start=START, route=ROUTE, people=0, seed=4)
    emu = RPLidarEmulator(seed=6, realtime=False, scene=scene, faults=faults)
    args = ["slam", "--port", None, "--motor", "pwm", "--timeout", "10", "--out", str(tmp)]
    if initial_pose:
        args += ["--initial-pose", *map(str, START)]
    with emu:
        args[2] = emu.port
        assert main(args) == 0
    s = json.loads((tmp / "summary.json").read_text())
    for f in OUTPUTS:
        assert (tmp / f).stat().st_size > 0, f
    assert not [p for p in tmp.iterdir() if p.name.startswith(".")]  # no temporary left
    rows = np.loadtxt(tmp / "trajectory.csv", delimiter=",", skiprows=1)
    assert rows.shape == (s["scans_processed"], 5) and np.all(np.isfinite(rows))
    # the first scan sits at the initial pose, or at the origin of the map frame without one
    np.testing.assert_allclose(
        rows[0, 2:], START if initial_pose else (0.0, 0.0, 0.0), atol=2e-6
    )  # %.6f
    return s


def test_live_stops_on_ctrl_c_and_at_the_end_of_the_stream(
    live_run, world, tmp_path, ctrl_c_at_update
):
    """Ctrl-C in the middle (no --scans): stops after the scan being processed, every output
    written, marked interrupted; the emulator's port closing mid-stream (a disconnect, and no
    --initial-pose: the map frame is the first scan's): the run ends there with what it has."""
    ctrl_c_at_update(12)  # the 12th processed scan
    s = _short_run(world, tmp_path / "c")
    assert s["interrupted"] is True and s["stop_reason"] == "interrupted"
    assert s["scans_processed"] == 12 and s["scans_received"] >= 12
    assert s["scans_dropped_unprocessed"] == s["scans_received"] - 12
    from jaxslam.io.rplidar_emulator import Faults

    s = _short_run(
        world, tmp_path / "e", faults=Faults(disconnect_after=1800 * 15 + 900), initial_pose=False
    )
    assert s["interrupted"] is False and s["stop_reason"] == "end_of_stream"
    assert s["stream_error"] and 10 <= s["scans_processed"] <= 16


def test_bin_scan_keeps_the_nearest_valid_sample():
    # driver angles are clockwise: 10 deg clockwise = bearing -10 deg = bin 350 of 360
    ang = np.deg2rad([10.2, 9.9, 0.4, 180.0, 90.0])
    rng = np.array([2.0, 3.0, 0.0, 20.0, 1.0])  # 0 = no return, 20 m out of range
    pts, mask, r = bin_scan(ang, rng, 360)
    assert mask.sum() == 2 and mask[350] and mask[270]
    assert r[350] == 3.0  # 9.9 deg is nearer the bin centre (10 deg) than 10.2
    np.testing.assert_allclose(
        pts[350], 3.0 * np.array([np.cos(np.deg2rad(-9.9)), np.sin(np.deg2rad(-9.9))])
    )
    np.testing.assert_allclose(pts[270], [0.0, -1.0], atol=1e-12)
    assert r[0] == 0.0 and not mask[0] and not mask[180]


def test_cli_refuses_bad_combinations(capsys):
    assert main(["slam", "--out", "x"]) == 2
    assert "exactly one of LOG" in capsys.readouterr().err
    assert main(["slam", "log.clf", "--port", "/dev/null", "--out", "x"]) == 2
    assert main(["slam", "log.clf", "--scans", "5", "--out", "x"]) == 2
    assert "need --port" in capsys.readouterr().err
    assert main(["slam", "--port", "/dev/null", "--odometry", "wheel", "--out", "x"]) == 2
    assert main(["slam", "--port", "/dev/null", "--scans", "1", "--out", "x"]) == 2
    assert "--scans must be >= 2" in capsys.readouterr().err
    with pytest.raises(ConfigError):
        from jaxslam.pipelines.slam_live import LiveSlam, live_config

        LiveSlam([], live_config(odometry="wheel"))


def test_cli_refuses_bad_odometry_noise(capsys):
    assert main(["slam", "log.clf", "--seed", "3", "--out", "x"]) == 2
    assert "--seed is the seed of --odometry-noise" in capsys.readouterr().err
    assert (
        main(["slam", "--port", "/dev/null", "--odometry-noise", "0.1", "0", "0", "--out", "x"])
        == 2
    )
    assert "need LOG" in capsys.readouterr().err
