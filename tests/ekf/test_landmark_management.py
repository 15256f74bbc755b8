"""Tentative landmarks (``EkfConfig.tentative_steps``): spurious one-off detections are removed and
their slots reused, real landmarks stay, and with nothing to remove the filter is unchanged."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam.ekf import EkfConfig, EkfParams, Measurements, init_state, run
from jaxslam.errors import ConfigError
from jaxslam.sim.worlds import CloisterScenario, simulate

SC = CloisterScenario()
PARAMS = EkfParams.from_std(SC.q, SC.s)
SPURIOUS_EVERY = 5  # one spurious detection (a fresh id, never seen again) every 5 steps


@pytest.fixture(scope="module")
def data():
    sim = jax.tree.map(np.asarray, simulate(jax.random.PRNGKey(5), SC))
    T, K = sim.mask.shape
    rng = np.random.default_rng(0)
    z = np.concatenate([sim.z, np.zeros((T, 1, 2))], 1)
    ids = np.concatenate([sim.ids, np.full((T, 1), -1)], 1).astype(np.int32)
    mask = np.concatenate([sim.mask, np.zeros((T, 1), bool)], 1)
    steps = np.arange(0, T, SPURIOUS_EVERY)
    z[steps, K] = np.stack(
        [rng.uniform(1.0, 4.0, steps.size), rng.uniform(-0.5, 0.5, steps.size)], 1
    )
    ids[steps, K] = 1000 + steps
    mask[steps, K] = True
    return sim, Measurements(jnp.asarray(z), jnp.asarray(ids), jnp.asarray(mask))


def _run(sim, meas, cfg):
    st0 = init_state(jnp.asarray(SC.start), cfg.capacity)
    return run(st0, jnp.asarray(sim.controls), meas, PARAMS, cfg, jnp.asarray(sim.truth))


# 40 slots: 36 real landmarks + 4 (one compiled program per configuration below, three in all)
BASE = EkfConfig(capacity=40, association="known", init="all")
MANAGED = dataclasses.replace(BASE, tentative_steps=10)


def test_spurious_landmarks_are_removed_and_real_ones_stay(data):
    sim, meas = data
    st, info = _run(sim, meas, MANAGED)
    ids = set(np.asarray(st.ids)[np.asarray(st.mask)].tolist())
    T = sim.mask.shape[0]
    spurious = np.asarray(meas.ids)[:, -1]
    recent = {int(i) for i in spurious[T - 10 :] if i >= 1000}  # not yet 10 steps old
    assert {i for i in ids if i >= 1000} == recent  # every older spurious one was removed
    seen = np.asarray(sim.mask).sum(0)  # sightings of each true landmark over the run
    assert {i for i in range(36) if seen[i] >= 5} <= ids  # real landmarks stay
    n_old = int((spurious[: T - 10] >= 1000).sum())
    assert int(info.n_removed.sum()) >= n_old
    assert int(st.n) == len(ids) == int(np.asarray(st.mask).sum())
    # a freed slot is clean: zero mean and zero rows/columns of P
    free = ~np.asarray(st.mask)
    P, x = np.asarray(st.P), np.asarray(st.x)
    sel = np.concatenate([np.zeros(3, bool), np.repeat(free, 2)])
    assert np.all(x[sel] == 0.0) and np.all(P[sel] == 0.0) and np.all(P[:, sel] == 0.0)
    # without management the same run keeps the spurious ones until the map is full
    st0, info0 = _run(sim, meas, BASE)
    assert (
        int(np.sum(np.asarray(st0.ids)[np.asarray(st0.mask)] >= 1000)) == 4
    )  # 36 real + 4 spurious
    assert int(np.asarray(st0.mask).sum()) == BASE.capacity and int(info0.n_overflow.sum()) > 0


def test_freed_slots_keep_capacity_for_real_landmarks(data):
    sim, meas = data
    _, info_off = _run(sim, meas, BASE)
    st_on, info_on = _run(sim, meas, MANAGED)
    assert (
        int(info_off.n_overflow.sum()) > 0
    )  # the spurious ones fill the map and real ones are refused
    mapped = set(np.asarray(st_on.ids)[np.asarray(st_on.mask)].tolist())
    assert set(range(36)) - mapped <= {i for i in range(36) if np.asarray(sim.mask)[:, i].sum() < 2}


def test_nothing_removed_means_the_same_filter(data):
    sim, meas = data
    a = _run(sim, meas, BASE)
    b = _run(
        sim, meas, dataclasses.replace(MANAGED, min_sightings=1)
    )  # every landmark confirmed at once
    np.testing.assert_array_equal(np.asarray(a[0].x), np.asarray(b[0].x))
    np.testing.assert_array_equal(np.asarray(a[0].P), np.asarray(b[0].P))
    assert int(b[1].n_removed.sum()) == 0
    with pytest.raises(ConfigError, match="tentative_steps needs"):
        EkfConfig(association="indexed", tentative_steps=5)
    with pytest.raises(ConfigError):
        EkfConfig(tentative_steps=-1)
