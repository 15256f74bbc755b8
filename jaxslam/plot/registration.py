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
    # the correction: how far the registration moved the source (median over its points)
    n = min(len(source_before), len(source_after))
    shift = float(
        np.median(
            np.linalg.norm(
                np.asarray(source_after)[:n, :2] - np.asarray(source_before)[:n, :2], axis=1
            )
        )
    )
    # the zoom row: a window 30x the correction (at least 1 m) around the source's median point
    half = max(1.0, 15.0 * shift)
    c = np.median(np.asarray(source_after)[:, :2], axis=0)
    fig, axes = plt.subplots(2, 2, figsize=(12, 11))
    for row, zoom in ((0, False), (1, True)):
        for ax, s, name, col in (
            (axes[row, 0], b, "before", "tab:red"),
            (axes[row, 1], a, "after", "tab:blue"),
        ):
            ax.scatter(
                t[:, 0], t[:, 1], s=0.6 if zoom else 0.3, c="0.5", label="target", rasterized=True
            )
            ax.scatter(s[:, 0], s[:, 1], s=0.6 if zoom else 0.3, c=col, label=f"source ({name})",
                       rasterized=True)  # fmt: skip
            ax.set_aspect("equal")
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
            if zoom:
                ax.set_xlim(c[0] - half, c[0] + half)
                ax.set_ylim(c[1] - half, c[1] + half)
                ax.set_title(f"{name}, zoom: {2 * half:.1f} m window", fontsize=10)
            else:
                ax.set_title(
                    f"{name} (median correction {shift:.3f} m)" if name == "after" else name,
                    fontsize=10,
                )
            ax.legend(loc="upper right", markerscale=10, fontsize=8)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path, dpi=110)


def plot_trajectory(
    est_xy: np.ndarray, path: str | Path, ref_xy: np.ndarray | None = None, title: str = ""
) -> Path:
    """Estimated trajectory (x, y in metres), optionally with a reference trajectory of the same
    length, whose error (ATE after the best rigid 2D alignment, and the end-point error) the title
    then names."""
    fig, ax = plt.subplots(figsize=(7, 7))
    est_xy = np.asarray(est_xy)
    if ref_xy is not None and len(ref_xy) == len(est_xy) and len(est_xy) > 1:
        from jaxslam.pipelines.slam_metrics import ate_se2

        ref_xy = np.asarray(ref_xy)
        err = (f"ATE {ate_se2(est_xy[:, :2], ref_xy[:, :2]):.3f} m (aligned), end point off by "
               f"{np.linalg.norm(est_xy[-1, :2] - ref_xy[-1, :2]):.2f} m over "
               f"{np.sum(np.linalg.norm(np.diff(ref_xy[:, :2], axis=0), axis=1)):.1f} m")  # fmt: skip
        title = f"{title}\n{err}" if title else err
    if ref_xy is not None:
        ax.plot(ref_xy[:, 0], ref_xy[:, 1], c="0.5", lw=1.5, label="reference")
    ax.plot(est_xy[:, 0], est_xy[:, 1], c="tab:blue", lw=1.0, label="ICP odometry")
    ax.plot(est_xy[:1, 0], est_xy[:1, 1], "ko", ms=4, label="start")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend()
    ax.set_title(title or "ICP odometry", fontsize=10)
    return save_figure(fig, path, dpi=110)
