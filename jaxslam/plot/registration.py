"""Figures for registration and odometry (host side)."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from jaxslam.plot import save_figure

__all__ = ["plot_overlay", "plot_trajectory"]


def _thin(p: np.ndarray, n: int = 20000, seed: int = 0) -> np.ndarray:
    p = np.asarray(p)
    if len(p) <= n:
        return p
    return p[np.random.default_rng(seed).choice(len(p), n, replace=False)]


def plot_overlay(
    target: np.ndarray,
    source_before: np.ndarray,
    source_after: np.ndarray,
    path: str | Path,
    title: str = "",
) -> Path:
    """Top view (x, y) of the target (grey) with the source before (red) and after (blue)
    registration, both in the target frame (metres)."""
    t, b, a = _thin(target), _thin(source_before, seed=1), _thin(source_after, seed=2)
    fig, axes = plt.subplots(1, 2, figsize=(12, 6), sharex=True, sharey=True)
    for ax, s, name, col in ((axes[0], b, "before", "tab:red"), (axes[1], a, "after", "tab:blue")):
        ax.scatter(t[:, 0], t[:, 1], s=0.3, c="0.5", label="target", rasterized=True)
        ax.scatter(s[:, 0], s[:, 1], s=0.3, c=col, label=f"source ({name})", rasterized=True)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_title(name)
        ax.legend(loc="upper right", markerscale=10)
    axes[0].set_ylabel("y [m]")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path, dpi=110)


def plot_trajectory(
    est_xy: np.ndarray, path: str | Path, ref_xy: np.ndarray | None = None, title: str = ""
) -> Path:
    """Estimated trajectory (x, y in metres), optionally with a reference trajectory."""
    fig, ax = plt.subplots(figsize=(7, 7))
    if ref_xy is not None:
        ax.plot(ref_xy[:, 0], ref_xy[:, 1], c="0.5", lw=1.5, label="reference")
    ax.plot(est_xy[:, 0], est_xy[:, 1], c="tab:blue", lw=1.0, label="ICP odometry")
    ax.plot(est_xy[:1, 0], est_xy[:1, 1], "ko", ms=4, label="start")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend()
    if title:
        ax.set_title(title)
    return save_figure(fig, path, dpi=110)
