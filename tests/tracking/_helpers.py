"""Helpers shared by the tracking tests."""

from __future__ import annotations

import jax
import numpy as np

from jaxslam.sim.tracking import simulate_measurements

# compiled once per configuration: eager dispatch of the simulator's vmapped ops (Poisson draws,
# argsort) costs about twice its compilation
simulate = jax.jit(simulate_measurements, static_argnames="config")


def run_steps(step, params, config, Z, Zmask, n=None):
    """Loop the jitted step over scans; returns (list of mixtures, list of infos)."""
    from jaxslam.tracking import gmphd

    s = gmphd.init(params, config)
    mixes, infos = [], []
    for k in range(Z.shape[0] if n is None else n):
        s, info = step(s, Z[k], Zmask[k], params, config=config)
        mixes.append(s)
        infos.append(info)
    return mixes, infos


def np_sets(Z, Zmask):
    return [np.asarray(Z[k])[np.asarray(Zmask[k])] for k in range(Z.shape[0])]
