"""``update`` and ``initialize`` return named results (UpdateResult / UpdateStats / InitResult)
whose fields hold what their names say, checked on a hand-built case."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxslam.ekf import (
    EkfConfig,
    EkfParams,
    InitResult,
    Measurements,
    UpdateResult,
    UpdateStats,
    init_state,
    initialize,
    update,
)


def test_update_and_initialize_name_their_results():
    cfg = EkfConfig(capacity=4, association="known")
    params = EkfParams.from_std(jnp.asarray([0.1, 0.1, 0.01]), jnp.asarray([0.1, 0.02]))
    st = init_state(jnp.zeros(3), 4)
    # landmark id 7 at (2, 0): measured exactly (range 2, bearing 0); id 9 unmapped; id 7 again
    # with a range 5 m off (rejected by the gate)
    z = jnp.asarray([[2.0, 0.0], [3.0, 0.5], [7.0, 0.0]])
    meas = Measurements(z, jnp.asarray([7, 9, 7], jnp.int32), jnp.asarray([True, True, True]))
    first = initialize(st, meas._replace(mask=jnp.asarray([True, False, False])),
                       jnp.asarray([True, False, False]), params, cfg)  # fmt: skip
    assert isinstance(first, InitResult)
    assert int(first.n_added) == 1 and int(first.n_overflow) == 0
    np.testing.assert_allclose(np.asarray(first.state.x[3:5]), [2.0, 0.0], atol=1e-6)
    res = update(first.state, meas, params, cfg)
    assert isinstance(res, UpdateResult) and isinstance(res.stats, UpdateStats)
    assert int(res.stats.n_associated) == 1  # the exact measurement
    assert int(res.stats.n_rejected) == 1  # the one 5 m off
    assert float(res.stats.nis) < 1e-10  # zero innovation
    # nll of a zero innovation: 0.5 * (log det Z + 2 log 2 pi), Z = H P H' + S; with the robot
    # pose known, the landmark initialised from one measurement has H P H' = S, so Z = 2 S
    S = np.diag([0.1**2, 0.02**2])
    expected = 0.5 * (np.log(np.linalg.det(2 * S)) + 2 * np.log(2 * np.pi))
    np.testing.assert_allclose(float(res.stats.nll), expected, rtol=1e-9)
    assert res.new.tolist() == [False, True, False]  # id 9 starts a landmark
    ini = initialize(res.state, meas, res.new, params, cfg)
    assert int(ini.n_added) == 1 and int(ini.state.mask.sum()) == 2
    state, new, stats = res  # still unpacks as the old 3-tuple
    assert state is res.state and stats is res.stats
