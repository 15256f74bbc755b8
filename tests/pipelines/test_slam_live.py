"""Live SLAM: the emulator serves a robot driving through a generated world, the real driver reads
it over the pty, ``jaxslam slam --port`` maps it; the map and trajectory are checked against the
world and the emulator's truth."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import binary_dilation

from jaxslam.cli.main import main
from jaxslam.errors import ConfigError
from jaxslam.io.mapserver import OCCUPIED, read_map
from jaxslam.io.rplidar_emulator import RPLidarEmulator
from jaxslam.pipelines.slam_live import bin_scan, read_truth
from jaxslam.sim.gridworld import generate_world
from jaxslam.sim.laser import LiveWorld, grid_world, raycast

START = (7.5, 1.5, np.pi / 2)  # world seed 3: a room x 6-9 m, y 0-6 m, heading to the route
ROUTE = np.array([[7.5, 4.0], [8.5, 4.0], [8.5, 1.5]])
SCANS = 60
SPEED = 2.0  # the device's stream 2x faster than real time: 11 revolutions/s
IOU_MIN = 0.8
ATE_MAX = 0.03  # metres, world frame, no alignment: measured 0.009; matcher off: 1.98


def seen_world_cells(world, poses, beams: int = 360, max_range: float = 12.0, min_hits: int = 3):
    """World cells the sensor saw: occupied cells where at least ``min_hits`` noise-free beams
    (``beams`` per pose, line of sight, within ``max_range``) from the true ``poses`` first hit a
    wall. The test passes the true poses of the keyframe scans (the scans the map integrates) and
    ``min_hits=3``: the map calls a cell occupied above log-odds 0.4, which takes three net hits
    (3 x logit(0.55) = 0.60; two give 0.40). Returns an (H, W) bool mask on the world's grid."""
    w = grid_world(world)
    b = jnp.asarray(np.arange(beams) * (2 * np.pi / beams), jnp.float32)
    ranges = np.asarray(jax.vmap(lambda p: raycast(w, p, b))(jnp.asarray(poses, jnp.float32)), np.float64)
    a = poses[:, 2:3] + np.asarray(b, np.float64)[None]
    ok = np.isfinite(ranges) & (ranges <= max_range)
    # a hair past the hit point, so that it lands inside the occupied cell it stopped at
    r = ranges + 0.25 * world.resolution
    x = poses[:, :1] + r * np.cos(a)
    y = poses[:, 1:2] + r * np.sin(a)
    res, (ox, oy, _) = world.resolution, world.origin
    ix = np.floor((x[ok] - ox) / res).astype(int)
    iy = np.floor((y[ok] - oy) / res).astype(int)
    H, W = world.data.shape
    inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    hits = np.zeros((H, W), np.int64)
    np.add.at(hits, (iy[inside], ix[inside]), 1)
    return (hits >= min_hits) & (np.asarray(world.data) == OCCUPIED)


def map_on_world_grid(m, world):
    """The map's occupied cells resampled onto the world's grid (cell centre -> world cell), and
    the count of occupied map cells off the world image (errors)."""
    H, W = world.data.shape
    iy, ix = np.nonzero(np.asarray(m.data) == OCCUPIED)
    cx = m.origin[0] + (ix + 0.5) * m.resolution
    cy = m.origin[1] + (iy + 0.5) * m.resolution
    jx = np.floor((cx - world.origin[0]) / world.resolution).astype(int)
    jy = np.floor((cy - world.origin[1]) / world.resolution).astype(int)
    inside = (jx >= 0) & (jx < W) & (jy >= 0) & (jy < H)
    out = np.zeros((H, W), bool)
    out[jy[inside], jx[inside]] = True
    return out, int((~inside).sum())


def occupied_iou(map_occ: np.ndarray, world_seen: np.ndarray, outside: int = 0) -> float:
    """Intersection over union of occupied cells with one cell of tolerance.

    With ``D`` = dilation by one cell (3x3, diagonals included): the intersection is the seen
    world cells that have an occupied map cell within one cell, ``|W & D(M)|``; the union is the
    seen world cells plus the map cells that no seen world cell explains, ``|W| + |M - D(W)|``
    (plus ``outside``, occupied map cells off the world image). A perfect map scores 1, a map one
    cell off scores 1, missing walls lower it through the intersection, spurious walls through the
    union.
    """
    k = np.ones((3, 3), bool)
    inter = (world_seen & binary_dilation(map_occ, k)).sum()
    union = world_seen.sum() + (map_occ & ~binary_dilation(world_seen, k)).sum() + outside
    return float(inter / union) if union else 0.0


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
    emu = RPLidarEmulator(seed=5, realtime=True, speed=SPEED, scene=scene, truth_path=tmp / "truth.csv")
    args = ["slam", "--port", None, "--scans", str(SCANS), "--initial-pose", *map(str, START),
            "--motor", "pwm", "--timeout", "10", "--truth", str(tmp / "truth.csv"), "--out", str(tmp / "out")]
    with emu:
        args[2] = emu.port
        assert main(args) == 0
    assert emu.error is None
    s = json.loads((tmp / "out" / "summary.json").read_text())
    return tmp, s


def test_live_map_agrees_with_the_world(live_run, world):
    tmp, s = live_run
    assert s["scans_received"] == SCANS and s["scans_processed"] == SCANS and s["stop_reason"] == "scans"
    assert s["interrupted"] is False and s["scans_dropped_unprocessed"] == 0
    truth = read_truth(tmp / "truth.csv")
    assert len(truth) >= SCANS and np.allclose(truth[0, 2:], START, atol=1e-6)
    assert s["truth_matched"] == SCANS and s["truth_path_m"] > 2.0  # the robot drove
    m = read_map(tmp / "out" / "map.yaml")
    occ, outside = map_on_world_grid(m, world)
    seen = seen_world_cells(world, truth[s["keyframe_scans"], 2:5])
    iou = occupied_iou(occ, seen, outside)
    print(f"live SLAM: IoU {iou:.3f}, ATE {s['ate_world_m']:.4f} m, lag mean {s['lag_mean_s']:.3f} s "
          f"max {s['lag_max_s']:.3f} s")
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


OUTPUTS = ("trajectory.tum", "trajectory.csv", "graph.g2o", "map.pgm", "map.yaml", "map.png", "loops.png")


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
    np.testing.assert_allclose(rows[0, 2:], START if initial_pose else (0.0, 0.0, 0.0), atol=2e-6)  # %.6f
    return s


def test_live_stops_on_ctrl_c_and_at_the_end_of_the_stream(live_run, world, tmp_path, ctrl_c_at_update):
    """Ctrl-C in the middle (no --scans): stops after the scan being processed, every output
    written, marked interrupted; the emulator's port closing mid-stream (a disconnect, and no
    --initial-pose: the map frame is the first scan's): the run ends there with what it has."""
    ctrl_c_at_update(12)  # the 12th processed scan
    s = _short_run(world, tmp_path / "c")
    assert s["interrupted"] is True and s["stop_reason"] == "interrupted"
    assert s["scans_processed"] == 12 and s["scans_received"] >= 12
    assert s["scans_dropped_unprocessed"] == s["scans_received"] - 12
    from jaxslam.io.rplidar_emulator import Faults

    s = _short_run(world, tmp_path / "e", faults=Faults(disconnect_after=1800 * 15 + 900), initial_pose=False)
    assert s["interrupted"] is False and s["stop_reason"] == "end_of_stream"
    assert s["stream_error"] and 10 <= s["scans_processed"] <= 16


def test_bin_scan_keeps_the_nearest_valid_sample():
    # driver angles are clockwise: 10 deg clockwise = bearing -10 deg = bin 350 of 360
    ang = np.deg2rad([10.2, 9.9, 0.4, 180.0, 90.0])
    rng = np.array([2.0, 3.0, 0.0, 20.0, 1.0])  # 0 = no return, 20 m out of range
    pts, mask, r = bin_scan(ang, rng, 360)
    assert mask.sum() == 2 and mask[350] and mask[270]
    assert r[350] == 3.0  # 9.9 deg is nearer the bin centre (10 deg) than 10.2
    np.testing.assert_allclose(pts[350], 3.0 * np.array([np.cos(np.deg2rad(-9.9)), np.sin(np.deg2rad(-9.9))]))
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
