"""The 2D LiDAR simulator: ray casting against analytic references, people, worlds, the robot."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from jaxslam.errors import ConfigError, DataFormatError
from jaxslam.io.mapserver import FREE, OCCUPIED, OccupancyMap, read_map, write_map
from jaxslam.io.rplidar_emulator import World, default_world
from jaxslam.io.rplidar_emulator import raycast as segment_raycast
from jaxslam.sim.gridworld import (
    generate_people,
    generate_world,
    no_people,
    read_people,
    read_route,
    write_people,
)
from jaxslam.sim.laser import (
    LidarConfig,
    RobotConfig,
    check_route,
    grid_world,
    laser_scan,
    people_arrays,
    people_step,
    ray_discs,
    raycast,
    robot_init,
    robot_step,
    rplidar_a1_config,
    simulate,
)

RES = 0.05
# one compiled scan per (dtype, shape, config), shared by the tests
scan_jit = jax.jit(laser_scan, static_argnames=("config", "max_steps"))


def _box_map() -> OccupancyMap:
    """The emulator's segment world (8 x 6 m room, two boxes, a pillar) rasterised on cells whose
    edges lie on the segments: the grid ray caster must then agree with the segment caster."""
    x0, y0 = -0.5, -0.5
    W, H = int(round(9.0 / RES)), int(round(7.0 / RES))
    cx = x0 + (np.arange(W) + 0.5) * RES
    cy = y0 + (np.arange(H) + 0.5) * RES
    X, Y = np.meshgrid(cx, cy)
    occ = (X < 0) | (X > 8) | (Y < 0) | (Y > 6)
    for a, b, c, d in [(5.0, 3.5, 6.0, 4.2), (1.0, 4.2, 1.6, 4.8), (4.6, 1.0, 4.8, 1.2)]:
        occ |= (X > a) & (X < c) & (Y > b) & (Y < d)
    return OccupancyMap(np.where(occ, OCCUPIED, FREE).astype(np.int8), RES, (x0, y0, 0.0))


@pytest.fixture(scope="module")
def box():
    return _box_map()


POSES = np.array([[3.0, 2.5, 0.3], [0.7, 0.9, -2.0], [7.1, 5.3, 1.1], [2.33, 3.71, 2.9]])
BEARINGS = np.linspace(-np.pi, np.pi, 721)[:-1] + 1e-3


@pytest.fixture(scope="module")
def cast64():
    return jax.jit(raycast)


def _reference(pose):
    return segment_raycast(World(default_world().segments, tuple(pose), max_range=np.inf), BEARINGS)


def test_raycast_equals_segment_reference_and_vmap(box, cast64):
    w = grid_world(box, dtype=np.float64)
    got = np.stack([np.asarray(cast64(w, jnp.asarray(p), jnp.asarray(BEARINGS))) for p in POSES])
    ref = np.stack([_reference(p) for p in POSES])
    err = np.abs(got - ref)
    assert np.isfinite(got).all()
    assert err.max() < RES  # within one cell everywhere (corners hit edge-on included)
    assert np.mean(err < 1e-9) > 0.99  # and exact for the cell geometry almost everywhere
    many = jax.jit(jax.vmap(raycast, in_axes=(None, 0, None)))(
        w, jnp.asarray(POSES), jnp.asarray(BEARINGS)
    )
    np.testing.assert_allclose(np.asarray(many), got, rtol=0, atol=1e-12)
    # a shifted pose is a different answer (the comparison can fail)
    shifted = np.asarray(cast64(w, jnp.asarray(POSES[0] + [0.1, 0, 0]), jnp.asarray(BEARINGS)))
    assert np.abs(shifted - ref[0]).max() > 0.05


def test_raycast_float32_and_rotated_origin(box):
    w32 = grid_world(box, dtype=np.float32)
    got = jax.jit(raycast)(
        w32, jnp.asarray(POSES[0], jnp.float32), jnp.asarray(BEARINGS, jnp.float32)
    )
    assert got.dtype == jnp.float32
    ref = _reference(POSES[0])
    assert np.abs(np.asarray(got, np.float64) - ref).max() < RES
    assert np.median(np.abs(np.asarray(got, np.float64) - ref)) < 1e-4
    # the same world with the image rotated by 90 deg and the origin moved to match
    rot = OccupancyMap(np.rot90(box.data, -1).copy(), RES, (-0.5, 6.5, -np.pi / 2))
    wr = grid_world(rot, dtype=np.float32)
    got_r = jax.jit(raycast)(
        wr, jnp.asarray(POSES[0], jnp.float32), jnp.asarray(BEARINGS, jnp.float32)
    )
    assert np.abs(np.asarray(got_r, np.float64) - ref).max() < RES
    assert np.median(np.abs(np.asarray(got_r, np.float64) - ref)) < 1e-4


def test_ray_discs_against_quadratic_roots():
    rng = np.random.default_rng(0)
    o = np.array([0.3, -0.2])
    ang = rng.uniform(-np.pi, np.pi, 200)
    cen = rng.uniform(-4, 4, (5, 2))
    rad = rng.uniform(0.2, 0.4, 5)
    t, k = ray_discs(jnp.asarray(o), jnp.asarray(ang), jnp.asarray(cen), jnp.asarray(rad))
    ref_t = np.full(200, np.inf)
    ref_k = np.full(200, -1)
    for i, a in enumerate(ang):
        d = np.array([np.cos(a), np.sin(a)])
        for j in range(5):
            oc = o - cen[j]
            roots = np.roots([1.0, 2 * d @ oc, oc @ oc - rad[j] ** 2])
            roots = roots[np.isreal(roots)].real
            roots = roots[roots >= 0]
            if roots.size and roots.min() < ref_t[i]:
                ref_t[i], ref_k[i] = roots.min(), j
    np.testing.assert_array_equal(np.asarray(k), ref_k)
    fin = np.isfinite(ref_t)
    assert fin.sum() > 10
    np.testing.assert_allclose(np.asarray(t)[fin], ref_t[fin], atol=1e-9)


NOISY = LidarConfig(range_sigma=0.004, range_bias=0.001, angle_sigma=0.003, dropout=0.1)


def test_people_occlude_the_background(box):
    w = grid_world(box, dtype=np.float64)
    pose = jnp.asarray([3.0, 2.5, 0.0])
    person = no_people()._replace(
        position=np.array([[5.0, 2.5]]), velocity=np.zeros((1, 2)), radius=np.array([0.25]),
        speed=np.zeros(1), waypoints=np.zeros((1, 1, 2)), n_waypoints=np.zeros(1, np.int32),
        target=np.zeros(1, np.int32),
    )  # fmt: skip
    b = jnp.asarray(BEARINGS)
    away = person._replace(position=np.array([[50.0, 50.0]]))  # same shapes: one compilation
    key = jax.random.PRNGKey(0)
    alone = scan_jit(key, w, people_arrays(away, np.float64), pose, NOISY, b)
    crowd = scan_jit(key, w, people_arrays(person, np.float64), pose, NOISY, b)
    # analytic: a beam at angle a hits the disc at 2 cos a - sqrt(0.25^2 - 4 sin^2 a)
    a = np.asarray(crowd.beam_angle)
    s = 2.0 * np.sin(a)
    hit = (np.abs(s) < 0.25) & (np.cos(a) > 0)
    assert hit.sum() > 10
    ref = 2.0 * np.cos(a[hit]) - np.sqrt(0.0625 - s[hit] ** 2)
    np.testing.assert_allclose(np.asarray(crowd.true_range)[hit], ref, atol=1e-9)
    assert (np.asarray(crowd.person)[hit] == 0).all()
    assert (np.asarray(crowd.person)[~hit] == -1).all()
    np.testing.assert_array_equal(np.asarray(crowd.range)[~hit], np.asarray(alone.range)[~hit])
    assert (np.asarray(alone.true_range)[hit] > 4.9).all()  # the wall at x = 8 behind the person
    assert (np.asarray(crowd.true_range)[hit] < 2.0).all()


def test_generated_worlds_connected_closed_deterministic(tmp_path):
    maps = [generate_world(s) for s in range(6)]
    for m in maps:
        occ = m.data == OCCUPIED
        assert occ[0].all() and occ[-1].all() and occ[:, 0].all() and occ[:, -1].all()
        lab, n = ndimage.label(m.data == FREE)
        assert n == 1
        # rooms: the walls split the free space into several regions when the doors are closed
        # (a door is a gap <= 1 m in a wall: closing by a 1.1 m structuring element shuts them)
        closed = ndimage.binary_closing(occ, np.ones((23, 23)), border_value=1)
        assert ndimage.label(~closed)[1] >= 3
    again = generate_world(3)
    np.testing.assert_array_equal(again.data, maps[3].data)
    assert not np.array_equal(maps[0].data, maps[1].data)
    write_map(tmp_path / "w", maps[2].data, maps[2].resolution, maps[2].origin)
    back = read_map(tmp_path / "w.yaml")
    np.testing.assert_array_equal(back.data, maps[2].data)
    with pytest.raises(ConfigError):
        generate_world(0, width=2.0)


def test_people_io_and_walkers_stay_free(tmp_path):
    m = generate_world(1)
    ppl = generate_people(m, 4, seed=5, waypoint_walkers=1)
    write_people(tmp_path / "people.json", ppl)
    back = read_people(tmp_path / "people.json")
    for a, b in zip(ppl, back, strict=True):
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float))
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(DataFormatError):
        read_people(tmp_path / "bad.json")
    w = grid_world(m, dtype=np.float64)
    step = jax.jit(lambda p: people_step(w, p, 0.02))
    p = people_arrays(ppl, np.float64)
    start = np.asarray(p.position)
    clear = []
    seen_wp = set()
    for _ in range(600):
        p = step(p)
        gx = np.floor(np.asarray(p.position) / m.resolution).astype(int)
        clear.append(np.asarray(w.clearance)[gx[:, 1], gx[:, 0]])
        seen_wp.add(int(p.target[0]))
    clear = np.array(clear)
    assert clear.min() >= 0.25 - m.resolution  # never inside a wall (disc radius 0.25)
    assert (np.linalg.norm(np.asarray(p.position) - start, axis=-1) > 0.3).all()
    assert len(seen_wp) >= 2  # the waypoint walker moved on to other waypoints


ROUTE = np.array([[5.0, 1.5], [5.0, 2.8], [2.0, 2.8], [2.0, 1.5]])


@pytest.fixture(scope="module")
def sim64(box):
    w = grid_world(box, dtype=np.float64)
    run = jax.jit(simulate, static_argnames=("n_scans", "lidar", "robot"))
    ppl = people_arrays(generate_people(box, 2, seed=1, avoid=ROUTE), np.float64)
    out = run(
        jax.random.PRNGKey(0), w, jnp.asarray([2.0, 1.5, 0.0]), jnp.asarray(ROUTE),
        jnp.asarray(4), ppl, n_scans=160, lidar=LidarConfig(), robot=RobotConfig(),
    )  # fmt: skip
    return run, w, ppl, out


def test_robot_drives_the_route(box, sim64):
    _, _, _, out = sim64
    pose = np.asarray(out.pose)
    cfg, lid = RobotConfig(), LidarConfig()
    check_route(box, [2.0, 1.5, 0.0], ROUTE)
    # reaches every waypoint, in order, and stops at the last one
    wp = np.asarray(out.waypoint)
    assert wp[-1] == 4 and bool(out.done[-1]) and (np.diff(wp) >= 0).all()
    for i, target in enumerate(ROUTE):
        first = np.argmax(wp > i)
        assert np.linalg.norm(pose[first, :2] - target) < cfg.waypoint_tolerance + 0.01
    assert np.linalg.norm(pose[-1, :2] - ROUTE[-1]) < cfg.waypoint_tolerance
    np.testing.assert_allclose(pose[-5:], pose[-1:].repeat(5, 0))  # standing
    # speed and turn-rate limits per revolution
    step = np.linalg.norm(np.diff(pose[:, :2], axis=0), axis=1)
    turn = np.abs((np.diff(pose[:, 2]) + np.pi) % (2 * np.pi) - np.pi)
    assert step.max() <= cfg.max_speed * lid.period + 1e-9
    assert turn.max() <= cfg.max_turn_rate * lid.period + 1e-9
    # straight segments: every pose lies near the polyline start -> waypoints
    pts = np.concatenate([[[2.0, 1.5]], ROUTE])
    a, b = pts[:-1], pts[1:]
    t = np.clip(
        np.einsum("tkd,kd->tk", pose[:, None, :2] - a, b - a) / ((b - a) ** 2).sum(-1), 0, 1
    )
    off = np.linalg.norm(pose[:, None, :2] - (a + t[..., None] * (b - a)), axis=-1).min(1)
    assert off.max() < cfg.waypoint_tolerance + 0.01
    # odometry: drifts away from the truth (noisy), but stays within a plausible bound
    odo_err = np.linalg.norm(np.asarray(out.odometry)[:, :2] - pose[:, :2], axis=1)
    assert 1e-4 < odo_err[-1] < 0.5
    np.testing.assert_allclose(np.asarray(out.time)[1], lid.period)


def test_scans_of_the_run_match_the_caster_at_the_truth(sim64, cast64):
    _, w, _, out = sim64
    scans = out.scans
    k = 40
    ref = np.asarray(cast64(w, out.pose[k], scans.angle[k]))
    valid = np.asarray(scans.valid[k]) & (np.asarray(scans.person[k]) < 0)
    err = np.asarray(scans.range[k])[valid] - ref[valid]
    assert valid.mean() > 0.8
    assert abs(np.median(err) - LidarConfig().range_bias) < 0.002
    # people were seen and their tracks move
    assert (np.asarray(scans.person) >= 0).any()
    assert (
        np.linalg.norm(np.asarray(out.people_position[-1] - out.people_position[0]), axis=-1).min()
        > 0.3
    )


def test_float32_robot_and_scan_follow_float64(box, sim64):
    _, w64, _, out64 = sim64

    def drive(start, route):
        def body(st, k):
            st, _ = robot_step(
                k, st, route, jnp.asarray(4), LidarConfig().period / 10, RobotConfig()
            )
            return st, st.pose

        return jax.lax.scan(body, robot_init(start), jax.random.split(jax.random.PRNGKey(0), 1600))[
            1
        ]

    f = jax.jit(drive)
    p32 = f(jnp.asarray([2.0, 1.5, 0.0], jnp.float32), jnp.asarray(ROUTE, jnp.float32))
    p64 = f(jnp.asarray([2.0, 1.5, 0.0]), jnp.asarray(ROUTE))
    assert p32.dtype == jnp.float32 and p64.dtype == jnp.float64
    # the scan loop takes the pose at the start of each revolution (every 10th control step)
    np.testing.assert_allclose(np.asarray(p64)[9::10][:159], np.asarray(out64.pose)[1:], atol=1e-9)
    np.testing.assert_allclose(np.asarray(p32), np.asarray(p64), atol=2e-3)


def test_noise_statistics_match_the_config(box):
    w = grid_world(box, dtype=np.float64)
    cfg = NOISY
    none = people_arrays(no_people()._replace(
        position=np.array([[50.0, 50.0]]), velocity=np.zeros((1, 2)), radius=np.array([0.25]),
        speed=np.zeros(1), waypoints=np.zeros((1, 1, 2)), n_waypoints=np.zeros(1, np.int32),
        target=np.zeros(1, np.int32)), np.float64)  # fmt: skip
    pose = jnp.asarray([6.5, 3.0, 0.0])
    bb = (BEARINGS + np.pi) % (2 * np.pi) - np.pi
    b = jnp.asarray(bb * (0.5 / np.pi))  # 720 beams within +-0.5 rad: all on the wall x = 8
    scans = [scan_jit(jax.random.PRNGKey(k), w, none, pose, cfg, b) for k in range(6)]
    v = np.concatenate([np.asarray(s.valid) for s in scans])
    n = v.size
    # dropout: binomial, 5 sigma
    assert abs((1 - v.mean()) - cfg.dropout) < 5 * np.sqrt(cfg.dropout * 0.9 / n)
    rng_ = np.concatenate([np.asarray(s.range) for s in scans])
    true = np.concatenate([np.asarray(s.true_range) for s in scans])
    e = rng_[v] - true[v]
    m = e.size
    assert abs(e.mean() - cfg.range_bias) < 5 * cfg.range_sigma / np.sqrt(m)
    assert abs(e.std(ddof=1) / cfg.range_sigma - 1) < 5 / np.sqrt(2 * m)
    # angle jitter, recovered from the geometry of the flat wall: r cos(actual) = 1.5
    rep = np.tile(np.asarray(b), 6)
    actual = np.sign(rep) * np.arccos(np.clip(1.5 / true, -1, 1))
    keep = np.abs(rep) > 0.1  # away from 0, where the sign is ambiguous
    j = actual[keep] - rep[keep]
    assert abs(j.std(ddof=1) / cfg.angle_sigma - 1) < 0.1
    q = np.concatenate([np.asarray(s.quality) for s in scans])
    assert (q[~v] == 0).all() and (rng_[~v] == 0).all()
    assert abs(q[v].mean() - cfg.quality_mean) < 0.5 and q[v].min() >= 1 and q[v].max() <= 63
    # too near (< 0.15 m) is sent as 0, as the device does
    near = scan_jit(jax.random.PRNGKey(9), w, none, jnp.asarray([7.9, 3.0, 0.0]), cfg, b)
    assert (np.asarray(near.range) == 0).all() and (np.asarray(near.quality) == 0).all()
    # out of range: a 12 m cap in a 28 m x 36 m hall (the box's cell count at 0.2 m: same shapes,
    # no new compilation)
    h, w_ = box.data.shape
    hall = OccupancyMap(
        np.pad(np.zeros((h - 2, w_ - 2), np.int8), 1, constant_values=OCCUPIED), 0.2, (0, 0, 0)
    )
    far = scan_jit(jax.random.PRNGKey(0), grid_world(hall, dtype=np.float64), none,
                   jnp.asarray([1.0, 4.0, 0.0]), cfg, b)  # fmt: skip
    beyond = np.asarray(far.true_range) > cfg.max_range
    assert 100 < beyond.sum() < beyond.size
    assert (np.asarray(far.range)[beyond] == 0).all() and (
        np.asarray(far.quality)[beyond] == 0
    ).all()
    assert np.asarray(far.valid)[~beyond].mean() > 0.8


def test_calibration_fit_and_fallback(data_file, monkeypatch, tmp_path):
    from jaxslam.io.rplidar import read_calibration_csv

    path = data_file("rplidar", "calibration_test1.csv")
    cols = read_calibration_csv(path)
    ed = cols["sensor_distance_mm"] - cols["reference_distance_mm"]
    ea = cols["sensor_angle_deg"] - cols["reference_angle_deg"]
    cfg = rplidar_a1_config(path)
    assert cfg.range_sigma == pytest.approx(ed.std(ddof=1) / 1000)
    assert cfg.range_bias == pytest.approx(ed.mean() / 1000)
    assert cfg.angle_sigma == pytest.approx(np.deg2rad(ea.std(ddof=1)))
    assert cfg.quality_mean == pytest.approx(cols["sensor_quality"].mean())
    # the documented fallback is the table's fit
    d = LidarConfig()
    for f in ("range_sigma", "range_bias", "angle_sigma", "quality_mean", "quality_std"):
        assert getattr(d, f) == pytest.approx(getattr(cfg, f), rel=1e-4)
    monkeypatch.setenv("JAXSLAM_DATA", str(tmp_path))
    assert rplidar_a1_config() == LidarConfig()
    assert rplidar_a1_config(dropout=0.0).dropout == 0.0


def test_route_io_and_checks(tmp_path, box):
    p = tmp_path / "r.csv"
    p.write_text("x,y\n1.0,2.0\n3.5,2.0\n")
    np.testing.assert_array_equal(read_route(p), [[1.0, 2.0], [3.5, 2.0]])
    p.write_text("a,b\n1,2\n")
    with pytest.raises(DataFormatError):
        read_route(p)
    with pytest.raises(ConfigError, match="leaves the free space"):
        check_route(box, [3.0, 3.0, 0.0], np.array([[5.5, 3.85]]))  # into the box
