"""Helpers shared by the tracking tests."""

from __future__ import annotations

import numpy as np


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
