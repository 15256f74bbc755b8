"""People tracking against a known map: background separation equals a NumPy reference and the
simulator's own person-hit flags; births are scipy's connected components; map visibility agrees
with a sampled segment check; on a generated world with 4 walkers who occlude each other, the
ET-GM-PHD with variable pD beats the point GM-PHD on the same points (OSPA, cardinality)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from jaxslam.errors import ConfigError
from jaxslam.io.mapserver import FREE, OCCUPIED, OccupancyMap
from jaxslam.sim.gridworld import segment_is_free, world_to_cell
from jaxslam.sim.laser import grid_world
from jaxslam.tracking import people as pt

SEED, N_PEOPLE, N_SCANS = 0, 4, 80


@pytest.fixture(scope="module")
def scenario():
    """One simulated run (4 walkers, robot standing) shared by every test here."""
    return pt.simulate_people(SEED, N_PEOPLE, N_SCANS)


@pytest.fixture(scope="module")
def evaluation(scenario):
    return pt.evaluate_people(scenario=scenario)


def _numpy_dynamic(m: OccupancyMap, r, a, valid, pose, tol):
    """Reference: end point -> cell; dynamic iff free and the nearest occupied cell centre
    (k-d tree over the occupied cells) is more than ``tol`` cells away."""
    d = np.asarray(m.data)
    occ = np.argwhere(d == OCCUPIED)  # (row, col)
    tree = cKDTree(occ)
    ang = pose[2] + a.astype(np.float64)
    xy = pose[:2] + r[:, None].astype(np.float64) * np.stack([np.cos(ang), np.sin(ang)], -1)
    cell = world_to_cell(m, xy)
    H, W = d.shape
    inside = (cell[:, 0] >= 0) & (cell[:, 0] < W) & (cell[:, 1] >= 0) & (cell[:, 1] < H)
    cc = np.clip(cell, 0, [W - 1, H - 1])
    free = d[cc[:, 1], cc[:, 0]] == FREE
    dist, _ = tree.query(np.stack([cc[:, 1], cc[:, 0]], -1))
    return valid & inside & free & (dist > tol)


def test_background_equals_numpy_and_simulator_flags(scenario):
    m, sim = scenario.occupancy_map, scenario.simulation
    bg = pt.background(m, 2.0)
    sc = sim.scans
    f = jax.jit(jax.vmap(pt.dynamic_beams, (None, 0, 0, 0, 0)))
    dyn, _ = f(bg, sc.range, sc.angle, sc.valid, sim.pose)
    dyn = np.asarray(dyn)
    ref = np.stack(
        [
            _numpy_dynamic(
                m, np.asarray(sc.range[k]), np.asarray(sc.angle[k]), np.asarray(sc.valid[k]),
                np.asarray(sim.pose[k], np.float64), 2.0,
            )
            for k in range(N_SCANS)
        ]
    )  # fmt: skip
    # float32 end points on a cell border may fall either side
    assert (dyn != ref).sum() <= 0.001 * dyn.size, (dyn != ref).sum()
    # the simulator says which beams hit a person: per-beam and per-scan agreement
    hits = (np.asarray(sc.person) >= 0) & np.asarray(sc.valid)
    assert hits.sum() > 1000
    assert (dyn != hits).sum() <= 0.005 * hits.sum(), (dyn != hits).sum()
    assert np.abs(dyn.sum(1) - hits.sum(1)).max() <= 3
    # a 2 cm / 0.2 deg pose error: the 2-cell tolerance keeps wall hits static, no tolerance
    # calls many of them dynamic (measured 0.01 vs ~150 per scan)
    rng = np.random.default_rng(0)
    noise = np.c_[rng.normal(0, 0.02, (N_SCANS, 2)), rng.normal(0, np.deg2rad(0.2), N_SCANS)]
    noisy = jnp.asarray(np.asarray(sim.pose, np.float64) + noise, jnp.float32)
    false = {}
    for tol in (0.0, 2.0):
        d, _ = f(pt.background(m, tol), sc.range, sc.angle, sc.valid, noisy)
        false[tol] = (np.asarray(d) & ~hits).sum() / N_SCANS
    assert false[2.0] < 0.2 and false[0.0] > 20.0, false


def test_wall_hit_static_person_hit_dynamic():
    """A box room: a beam ending on the wall (also with a 1-cell pose error) is static, one ending
    in the open is dynamic, one ending next to the wall (within tolerance) is static."""
    d = np.full((40, 60), FREE, np.int8)
    d[:2], d[-2:], d[:, :2], d[:, -2:] = OCCUPIED, OCCUPIED, OCCUPIED, OCCUPIED
    m = OccupancyMap(d, 0.05, (0.0, 0.0, 0.0))  # 3 m x 2 m, inner wall faces at 0.1 and 2.9 m
    bg = pt.background(m, 2.0)
    pose = jnp.asarray([1.0, 1.0, 0.0])
    # beams along +x: wall face at x = 2.9 m -> range 1.9; 1.95 (1 cell inside the wall),
    # 1.86 (0.8 cell in front: pose error), 1.0 (a person at x = 2 in free space), 0 invalid
    r = jnp.asarray([1.9, 1.95, 1.86, 1.0, 0.0])
    valid = jnp.asarray([True, True, True, True, False])
    beams = jax.jit(pt.dynamic_beams)
    dyn, xy = beams(bg, r, jnp.zeros(5), valid, pose)
    np.testing.assert_array_equal(np.asarray(dyn), [False, False, False, True, False])
    np.testing.assert_allclose(np.asarray(xy[3]), [2.0, 1.0], atol=1e-6)
    # with no tolerance the beam 0.8 cell in front of the wall is dynamic (and a hit exactly on
    # the wall face may round to the free cell before it): the tolerance matters
    dyn0, _ = beams(pt.background(m, 0.0), r, jnp.zeros(5), valid, pose)
    assert bool(dyn0[2]) and not bool(dyn0[1])
    with pytest.raises(ConfigError):
        pt.background(m, -1.0)


def test_scan_points_jit_vmap_equal_loop(scenario):
    m, sim = scenario.occupancy_map, scenario.simulation
    bg = pt.background(m)
    sc = sim.scans
    idx = np.asarray([5, 40])
    f = jax.jit(jax.vmap(lambda r, a, v, q: pt.scan_points(bg, r, a, v, q, 64)))
    Zb, Mb, Db = f(sc.range[idx], sc.angle[idx], sc.valid[idx], sim.pose[idx])
    one = jax.jit(pt.scan_points, static_argnums=5)
    for i, k in enumerate(idx):
        r, a, v = (np.asarray(x[k]) for x in (sc.range, sc.angle, sc.valid))
        pose = np.asarray(sim.pose[k], np.float64)
        Z, Mk, Dk = one(bg, sc.range[k], sc.angle[k], sc.valid[k], sim.pose[k], 64)
        np.testing.assert_array_equal(np.asarray(Mb[i]), np.asarray(Mk))
        np.testing.assert_allclose(np.asarray(Zb[i]), np.asarray(Z), atol=1e-5)
        assert int(Db[i]) == int(Dk) == 0
        # the points are the dynamic end points (NumPy reference) moved pi r / 4 further along
        # their beam, in beam order
        dyn = _numpy_dynamic(m, r, a, v, pose, 2.0)
        n = int(dyn.sum())
        assert int(np.asarray(Mk).sum()) == n > 0
        ang = pose[2] + a[dyn]
        want = pose[:2] + (r[dyn] + 0.25 * np.pi / 4)[:, None] * np.stack(
            [np.cos(ang), np.sin(ang)], -1
        )
        np.testing.assert_allclose(np.asarray(Z)[:n], want, atol=1e-4)
    # capacity: 3 slots keep the first 3 dynamic points and count the rest
    Z3, M3, D3 = one(bg, sc.range[5], sc.angle[5], sc.valid[5], sim.pose[5], 3)
    assert int(M3.sum()) == 3 and int(D3) == int(Mb[0].sum()) - 3


def test_birth_clusters_equal_scipy_components():
    rng = np.random.default_rng(3)
    centres = np.asarray([[0.0, 0.0], [2.0, 1.0], [4.0, -1.0]])
    pts = np.concatenate(
        [c + rng.normal(0, 0.05, (n, 2)) for c, n in zip(centres, [7, 4, 1], strict=True)]
    )
    M = 16
    Z = np.zeros((M, 2))
    Z[: len(pts)] = pts
    mask = np.arange(M) < len(pts)
    cent, ok = jax.jit(pt.birth_clusters, static_argnums=(2, 3, 4))(
        jnp.asarray(Z), jnp.asarray(mask), 0.35, 4, 2
    )
    adj = np.linalg.norm(pts[:, None] - pts[None], axis=-1) <= 0.35
    n, lab = connected_components(adj, directed=False)
    sizes = np.bincount(lab)
    ref = {tuple(np.round(pts[lab == k].mean(0), 4)) for k in range(n) if sizes[k] >= 2}
    got = {tuple(np.round(c, 4)) for c in np.asarray(cent)[np.asarray(ok)]}
    assert len(ref) == 2 and got == ref


def test_map_visibility_against_sampled_segments(scenario):
    m, sim = scenario.occupancy_map, scenario.simulation
    world = grid_world(m)
    sensor = np.asarray(sim.pose[0, :2], np.float64)
    rng = np.random.default_rng(0)
    H, W = m.data.shape
    q = rng.uniform([0.3, 0.3], [W * m.resolution - 0.3, H * m.resolution - 0.3], (200, 2))
    vis = np.asarray(
        jax.jit(pt.map_visibility, static_argnums=(3, 4))(
            world, jnp.asarray(sensor, jnp.float32), jnp.asarray(q, jnp.float32), 0.25, 12.0
        )
    )
    zero = np.zeros(m.data.shape)  # clearance 0: only the free cells matter
    ref = []
    for p in q:
        u = p - sensor
        near = sensor + u * max(np.linalg.norm(u) - 0.25 - 0.03, 0.0) / np.linalg.norm(u)
        ref.append(segment_is_free(m, sensor, near, 0.0, zero)[0])
    ref = np.asarray(ref)
    assert 0.1 < vis.mean() < 0.95  # pillars and walls hide some points
    assert (vis != ref).mean() <= 0.03, (vis != ref).mean()


def test_extended_tracker_beats_point_filter(evaluation):
    ev = evaluation
    print(ev.summary())
    # the scenario has what the filters are compared on: walkers hidden for a while
    assert ev.hidden_person_scans >= 20 and ev.dropped_points == 0
    assert ev.ospa_order == 1.0 and ev.ospa_cutoff == 1.0 and ev.seed == SEED
    e, p = ev.mean_ospa("extended"), ev.mean_ospa("point")
    assert e < 0.6 * p, (e, p)
    # measured 0.174 m and 0.39 people (float32, this machine); bounds with margin
    assert e < 0.3, e
    assert ev.mean_cardinality_error("extended") < 0.65
    # the point filter sees each beam as a target and over-counts
    assert np.mean(ev.point_count) > N_PEOPLE
    assert ev.mean_cardinality_error("point") > 2.0 * ev.mean_cardinality_error("extended")
    # the variable pD keeps hidden people: fewer cardinality errors than a constant pD
    assert ev.mean_cardinality_error("extended") < ev.mean_cardinality_error("constant_pd")
    assert ev.extended_ospa.shape == (N_SCANS,) and np.isfinite(ev.extended_ospa).all()
    assert "ET-GM-PHD" in ev.summary()


def test_bad_configuration_raises():
    with pytest.raises(ConfigError):
        pt.TrackerConfig(max_births=0)
    with pytest.raises(ConfigError):
        pt.simulate_people(0, 0, 10)
