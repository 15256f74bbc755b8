"""EKF-SLAM figures: the classic map picture with 3-sigma ellipses, NEES curves, trajectories."""

from __future__ import annotations

from pathlib import Path

import matplotlib

from jaxslam.plot import save_figure  # (importing jaxslam.plot selects Agg without a display)

matplotlib.use(matplotlib.get_backend())
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402

__all__ = ["sigma_ellipse", "plot_slam_map", "plot_nees", "plot_trajectories"]


def sigma_ellipse(mean, cov, n_sigma: float = 3.0, **kw) -> Ellipse:
    """Matplotlib ellipse of the ``n_sigma`` contour of a 2D Gaussian."""
    cov = np.asarray(cov, dtype=float)
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    vals = np.clip(vals, 0.0, None)
    angle = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
    w, h = 2 * n_sigma * np.sqrt(vals[1]), 2 * n_sigma * np.sqrt(vals[0])
    return Ellipse(tuple(np.asarray(mean, float)), w, h, angle=angle, fill=False, **kw)


def _robot_triangle(ax, pose, color, size=0.25, label=None):
    x, y, a = pose
    pts = np.array([[size, 0], [-size / 2, size / 2], [-size / 2, -size / 2], [size, 0]])
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    p = pts @ R.T + [x, y]
    ax.plot(p[:, 0], p[:, 1], color=color, lw=1.5, label=label)


def plot_slam_map(
    path: str | Path,
    *,
    true_traj: np.ndarray,
    est_traj: np.ndarray,
    true_landmarks: np.ndarray,
    est_landmarks: np.ndarray,
    est_landmark_covs: np.ndarray,
    mask: np.ndarray,
    est_pose_cov: np.ndarray,
    title: str = "EKF-SLAM",
) -> Path:
    """The classic picture: true and estimated robot and landmarks, 3-sigma ellipses."""
    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    ax.plot(true_traj[:, 0], true_traj[:, 1], color="tab:blue", lw=1, label="true path")
    ax.plot(est_traj[:, 0], est_traj[:, 1], color="tab:red", lw=1, ls="--", label="estimated path")
    ax.scatter(
        true_landmarks[:, 0],
        true_landmarks[:, 1],
        marker="+",
        s=60,
        color="tab:blue",
        label="true landmarks",
    )
    lm = est_landmarks[mask]
    ax.scatter(lm[:, 0], lm[:, 1], marker=".", s=20, color="tab:red", label="estimated landmarks")
    for m, c in zip(lm, est_landmark_covs[mask], strict=True):
        ax.add_patch(sigma_ellipse(m, c, 3.0, color="tab:red", lw=0.8))
    _robot_triangle(ax, true_traj[-1], "tab:blue")
    _robot_triangle(ax, est_traj[-1], "tab:red")
    ax.add_patch(
        sigma_ellipse(est_traj[-1, :2], est_pose_cov[:2, :2], 3.0, color="tab:red", lw=1.2)
    )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title + " (ellipses: 3 sigma)")
    ax.legend(loc="center", fontsize=8)
    ax.grid(alpha=0.3)
    return save_figure(fig, path, dpi=120)


def plot_nees(
    path: str | Path,
    avg_nees: np.ndarray,
    band: tuple[float, float],
    n_runs: int,
    fraction: float,
    dof: int = 3,
) -> Path:
    """Average robot NEES per step with the 95 % chi-square band."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    t = np.arange(len(avg_nees))
    ax.plot(t, avg_nees, color="tab:red", lw=1, label=f"average NEES over {n_runs} runs")
    ax.axhspan(band[0], band[1], color="tab:green", alpha=0.2, label="95 % band")
    ax.axhline(dof, color="k", lw=0.8, ls=":")
    ax.set_xlabel("step")
    ax.set_ylabel("robot NEES (3 DoF)")
    ax.set_title(f"NEES consistency: {100 * fraction:.0f} % of steps inside the band")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return save_figure(fig, path, dpi=120)


def plot_trajectories(
    path: str | Path,
    trajectories: dict[str, np.ndarray],
    *,
    landmarks: dict | None = None,
    title: str = "",
) -> Path:
    """2D trajectories (name -> (N, >=2) array) and optional landmark sets (name -> (M, 2))."""
    fig, ax = plt.subplots(figsize=(7, 6))
    styles = ["-", "--", ":", "-."]
    # one colour per series over the trajectories and the landmark sets together (matplotlib's
    # line and scatter colour cycles are separate: a trajectory and a landmark set would share one)
    colours = iter(plt.rcParams["axes.prop_cycle"].by_key()["color"] * 3)
    for k, (name, tr) in enumerate(trajectories.items()):
        tr = np.asarray(tr)
        ax.plot(tr[:, 0], tr[:, 1], ls=styles[k % 4], lw=1, label=name, color=next(colours))
    markers = ["+", "x", "o", "."]
    for k, (name, lm) in enumerate((landmarks or {}).items()):
        lm = np.asarray(lm)
        if lm.size:
            ax.scatter(
                lm[:, 0], lm[:, 1], marker=markers[k % 4], s=25, label=name, color=next(colours)
            )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return save_figure(fig, path, dpi=120)
