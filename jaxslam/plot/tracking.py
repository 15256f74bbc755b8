"""Figures for multi-target tracking: tracks over measurements, OSPA and cardinality curves."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from jaxslam.plot import save_figure  # (importing jaxslam.plot selects Agg without a display)

__all__ = ["plot_tracks", "plot_metrics"]


def plot_tracks(path, Z, Zmask, truth, truth_mask, estimates, estimate_mask, title="", region=None):
    """Measurements (grey), true tracks (lines) and estimates (crosses) over all scans.

    Args:
        path: PNG file to write. Z (T, M, 2), Zmask (T, M): measurements (m). truth (T, N, >=2),
            truth_mask (T, N). estimates (T, E, >=2), estimate_mask (T, E).
    """
    Z, Zmask, truth, truth_mask = (np.asarray(a) for a in (Z, Zmask, truth, truth_mask))
    est, em = np.asarray(estimates), np.asarray(estimate_mask)
    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    zz = Z[Zmask]
    ax.scatter(zz[:, 0], zz[:, 1], s=1.5, c="0.75", label="measurements")
    for i in range(truth.shape[1]):
        a = truth_mask[:, i]
        ax.plot(truth[a, i, 0], truth[a, i, 1], "-", lw=2, label=f"truth {i}")
    ee = est[em]
    ax.scatter(ee[:, 0], ee[:, 1], marker="x", s=12, c="k", lw=0.8, label="estimates")
    if region is not None:
        ax.set_xlim(region[0], region[1])
        ax.set_ylim(region[2], region[3])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="box")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=7, markerscale=2)
    return save_figure(fig, path, dpi=110)


def plot_metrics(path, curves: dict, n_true=None, title="", ospa_label="OSPA (m)"):
    """OSPA and cardinality per scan for several filters.

    Args:
        path: PNG file. curves: name -> (ospa (T,), cardinality (T,)) (means over runs).
        n_true: (T,) true number of targets.
    """
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.0, 6.0), sharex=True)
    for name, (o, c) in curves.items():
        k = np.arange(1, len(o) + 1)
        a1.plot(k, np.asarray(o), label=name)
        a2.plot(k, np.asarray(c), label=name)
    if n_true is not None:
        a2.plot(np.arange(1, len(n_true) + 1), np.asarray(n_true), "k--", label="truth")
    a1.set_ylabel(ospa_label)
    a2.set_ylabel("cardinality")
    a2.set_xlabel("scan k")
    a1.set_title(title)
    a1.legend(fontsize=8)
    a2.legend(fontsize=8)
    return save_figure(fig, path, dpi=110)
