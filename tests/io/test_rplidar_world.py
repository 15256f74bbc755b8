"""The emulator serving a moving robot in an occupancy world, read by the real driver over a pty."""

from __future__ import annotations

import csv
import json
import signal
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam.cli.main import main
from jaxslam.errors import PlanningError
from jaxslam.io.mapserver import write_map
from jaxslam.io.rplidar import RPLidar
from jaxslam.io.rplidar_emulator import Faults, RPLidarEmulator
from jaxslam.sim.gridworld import generate_world, segment_is_free
from jaxslam.sim.laser import LidarConfig, LiveWorld, grid_world, ray_discs, raycast

START = (7.5, 1.5, np.pi / 2)  # world seed 3: a room x 6-9 m, y 0-6 m, heading to the route
ROUTE = np.array([[7.5, 4.0], [8.5, 4.0], [8.5, 1.5]])


@pytest.fixture(scope="module")
def world():
    return generate_world(3)


@pytest.fixture(scope="module")
def cast(world):
    """Noise-free ranges at a pose with people discs (padded to one compiled shape)."""
    w = grid_world(world)

    @jax.jit
    def f(pose, b, people):
        r = raycast(w, pose, b)
        t, _ = ray_discs(pose[:2], pose[2] + b, people, jnp.full(people.shape[0], 0.25))
        return jnp.minimum(r, t)

    def ref(pose, bearings, people):
        n = len(bearings)
        b = np.zeros(1024, np.float32)
        b[:n] = bearings
        return np.asarray(f(jnp.asarray(pose, jnp.float32), b, jnp.asarray(people, jnp.float32)))[
            :n
        ].astype(np.float64)

    return ref


def _scene(world, **kw):
    return LiveWorld(world, start=START, route=ROUTE, people=2, seed=4, **kw)


def _within(scan, ref, tol=0.01):
    ok = scan.range_m > 0
    return np.mean(np.abs(scan.range_m[ok] - ref[ok]) < tol), ok


def _check_against_truth(emu, scans, cast, truth_path):
    lid = LidarConfig()
    truth = emu.log.truth
    assert len(truth) >= len(scans)
    # the robot stood at the start until the first scan request, then drove towards waypoint 0
    assert truth[0][1] == 0.0 and np.allclose(truth[0][2:], START, atol=1e-6)
    np.testing.assert_allclose([r[1] for r in truth], np.arange(len(truth)) * lid.period)
    moved = np.hypot(truth[len(scans) - 1][2] - START[0], truth[len(scans) - 1][3] - START[1])
    assert moved > 0.3
    for k, s in enumerate(scans):
        ref = cast(truth[k][2:], -s.angle_rad, emu.log.truth_people[k])
        frac, ok = _within(s, ref)
        assert ok.mean() > 0.9 and frac > 0.95, (k, ok.mean(), frac)
        assert (s.quality[ok] > 0).all()
        err = s.range_m[ok] - ref[ok]
        assert abs(np.median(err) - lid.range_bias) < 0.0015
    # the comparison can fail: the last scan against the first truth pose is far off
    last = scans[-1]
    frac_wrong, _ = _within(last, cast(truth[0][2:], -last.angle_rad, emu.log.truth_people[0]))
    assert frac_wrong < 0.6
    with open(truth_path, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["scan", "t", "x", "y", "theta"]
    got = np.array(rows[1:], float)
    np.testing.assert_allclose(got, np.array(truth, float)[: len(got)], atol=2e-6)
    assert len(got) >= len(scans)


def test_standard_scans_follow_the_moving_robot(world, cast, tmp_path):
    # the device was left scanning: those revolutions must neither move the robot nor be logged
    emu = RPLidarEmulator(
        seed=1,
        realtime=False,
        faults=Faults(stale_scan=True, stale_bytes=40),
        scene=_scene(world),
        truth_path=tmp_path / "truth.csv",
    )
    with emu:
        deadline = time.monotonic() + 10
        while emu.log.packets < 1000 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert emu.log.packets >= 1000 and not emu.log.truth
        with RPLidar(emu.port, timeout=3.0, motor="pwm") as d:
            scans = list(d.iter_scans(max_scans=12, timeout=3.0))
    assert emu.error is None
    assert [len(s) for s in scans] == [360] * 12
    _check_against_truth(emu, scans, cast, tmp_path / "truth.csv")


def test_express_scans_follow_the_moving_robot(world, cast, tmp_path):
    emu = RPLidarEmulator(
        seed=2, realtime=False, scene=_scene(world), truth_path=tmp_path / "truth.csv"
    )
    with emu:
        with RPLidar(emu.port, timeout=3.0, motor="pwm") as d:
            scans = list(d.iter_scans(max_scans=10, express=True, timeout=3.0))
    assert emu.error is None
    assert all(690 <= len(s) <= 750 for s in scans)
    _check_against_truth(emu, scans, cast, tmp_path / "truth.csv")


def test_robot_stops_at_the_end_and_people_walk_on(world):
    sc = LiveWorld(world, start=START, route=ROUTE[:1], people=2, seed=4)
    poses, ppl = [], []
    for _ in range(45):
        _, _, pose, p = sc.next_revolution()
        poses.append(pose)
        ppl.append(p)
    poses = np.array(poses)
    assert sc.route_done
    assert np.linalg.norm(poses[-1, :2] - ROUTE[0]) < sc.robot.waypoint_tolerance
    np.testing.assert_allclose(poses[-10:], poses[-1:].repeat(10, 0))
    assert np.linalg.norm(ppl[-1] - ppl[-10], axis=-1).min() > 0.1
    # the same seed gives the same run
    sc2 = LiveWorld(world, start=START, route=ROUTE[:1], people=2, seed=4)
    again = np.array([sc2.next_revolution()[2] for _ in range(45)])
    np.testing.assert_array_equal(again, poses)
    with pytest.raises(PlanningError, match="route waypoint 1 .*occupied") as e:
        LiveWorld(world, start=START, route=np.array([[7.5, 4.0], [9.0, 3.0]]), warm=False)
    assert e.value.reason == "goal_blocked"
    # a waypoint behind a wall is reached around it, every corner segment clear of the walls
    far = LiveWorld(world, start=START, route=np.array([[2.0, 2.0]]), warm=False)
    corners = np.concatenate([np.asarray(START)[None, :2], far.path])
    assert far.plan.planned_legs == 1 and far.path.shape[0] > 1
    np.testing.assert_array_equal(far.path[-1], [2.0, 2.0])
    for a, b in zip(corners[:-1], corners[1:], strict=True):
        assert segment_is_free(world, a, b, clearance=0.2 - world.resolution)[0]


def test_cli_emulate_world(world, tmp_path, monkeypatch, capsys):
    write_map(tmp_path / "world", world.data, world.resolution, world.origin)
    (tmp_path / "route.csv").write_text("x,y\n" + "\n".join(f"{x},{y}" for x, y in ROUTE) + "\n")
    handlers = {}
    monkeypatch.setattr(signal, "signal", lambda sig, h: handlers.__setitem__(sig, h))
    result = {}

    def client():
        port = None
        deadline = time.monotonic() + 60
        while port is None and time.monotonic() < deadline:
            out = capsys.readouterr().out
            if out.strip():
                port = out.splitlines()[0].strip()
            time.sleep(0.05)
        try:
            with RPLidar(port, timeout=3.0, motor="pwm") as d:
                result["scans"] = list(d.iter_scans(max_scans=6, timeout=3.0))
        finally:
            handlers[signal.SIGTERM](signal.SIGTERM, None)

    th = threading.Thread(target=client, daemon=True)
    th.start()
    args = ["lidar", "emulate", "--world", str(tmp_path / "world.yaml"), "--no-delay"]
    args += ["--start", *map(str, START), "--route", str(tmp_path / "route.csv")]
    args += ["--people", "2", "--seed", "4", "--truth", str(tmp_path / "t.csv")]
    args += ["--out", str(tmp_path / "out")]
    assert main(args) == 0
    th.join(10)
    assert len(result["scans"]) == 6
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["scans_served"] >= 6 and summary["people"] == 2
    assert (tmp_path / "out" / "world.png").stat().st_size > 0
    rows = (tmp_path / "t.csv").read_text().splitlines()
    assert rows[0] == "scan,t,x,y,theta" and len(rows) - 1 == summary["scans_served"]
    # the options that need a world are refused without one
    assert main(["lidar", "emulate", "--people", "2"]) == 2
    assert "need --world" in capsys.readouterr().err
