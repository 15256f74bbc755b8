"""Before/after figures of pose graphs (host side)."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from jaxslam.plot import save_figure

__all__ = ["plot_before_after"]


def _xy(p: np.ndarray) -> np.ndarray:
    """2D: x, y; 3D: projection on the plane of the two largest principal axes."""
    if p.shape[1] == 3:  # [x, y, theta]
        return p[:, :2]
    t = p[:, :3] - p[:, :3].mean(0)
    _, _, Vt = np.linalg.svd(t, full_matrices=False)
    return t @ Vt[:2].T


def plot_before_after(
    before: np.ndarray,
    after: np.ndarray,
    edge_i: np.ndarray | None = None,
    edge_j: np.ndarray | None = None,
    *,
    title: str = "",
    path: str | Path | None = None,
    dpi: int = 110,
):
    """Trajectory before and after optimisation, side by side (loop closures in light red).

    Args:
        before, after: (N, 3) ``[x, y, theta]`` or (N, 7) ``[x, y, z, qx, qy, qz, qw]`` poses
            (metres); 3D poses are drawn projected on their two principal axes.
        edge_i, edge_j: optional edge ends (row indices); non-consecutive ones are drawn.
        title: figure title.
        path: PNG to write (the figure is closed then).
        dpi: resolution of the PNG.

    Returns:
        The matplotlib figure (``None`` when written to ``path``).
    """
    fig, axes = plt.subplots(1, 2, figsize=(11, 5), sharex=True, sharey=True)
    xy_before = _xy(np.asarray(before, dtype=np.float64))
    xy_after = _xy(np.asarray(after, dtype=np.float64))
    moved = np.linalg.norm(xy_after - xy_before, axis=1)
    for ax, p, name in zip(axes, (before, after), ("initial", "optimised"), strict=True):
        xy = xy_before if p is before else xy_after
        if edge_i is not None and edge_j is not None:
            loop = np.abs(np.asarray(edge_i) - np.asarray(edge_j)) != 1
            seg = np.stack([xy[edge_i[loop]], xy[edge_j[loop]]], 1)
            if len(seg):
                from matplotlib.collections import LineCollection

                ax.add_collection(LineCollection(seg, colors=(0.9, 0.3, 0.3, 0.15), linewidths=0.5))
        if p is after:  # the initial trajectory under the optimised one: the change shows
            ax.plot(xy_before[:, 0], xy_before[:, 1], "-", lw=0.5, color="0.75", label="initial")
        ax.plot(xy[:, 0], xy[:, 1], "-", lw=0.7, color="tab:blue" if p is before else "tab:green",
                label=name)  # fmt: skip
        extra = (
            f"; poses moved by up to {moved.max():.2f} m (median {np.median(moved):.2f})"
            if p is after
            else ""
        )
        ax.set_title(name + (" (3D, principal-axes projection)" if np.shape(p)[1] == 7 else "") + extra,
                     fontsize=9)  # fmt: skip
        ax.set_aspect("equal", adjustable="box")  # shared limits: the box adapts, not the data
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.legend(fontsize=8, loc="best")
    if title:
        fig.suptitle(title)
    if path is not None:
        save_figure(fig, path, dpi=dpi)
        return None
    fig.tight_layout()
    return fig
