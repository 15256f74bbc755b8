"""Figures of a 3D SLAM run: the height map with the trajectories and the accepted loop edges."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxslam.plot import save_figure  # (importing jaxslam.plot selects Agg without a display)

__all__ = ["plot_slam3d"]


def plot_slam3d(res, path: str | Path, *, reference: np.ndarray | None = None) -> Path:
    """Height map of ``res`` (a :class:`~jaxslam.pipelines.slam3d.Slam3DResult`) above its ground,
    the optimised and front-end trajectories, the ``reference`` (S, 4, 4) if given (in the run's
    frame: its first pose at the origin), and the loop edges (red)."""
    import matplotlib.pyplot as plt

    h = res.heightmap
    H, W = h.top.shape
    r, (ox, oy) = h.resolution, h.origin
    fig, ax = plt.subplots(figsize=(9, 8))
    im = ax.imshow(
        h.top - h.ground,
        origin="lower",
        cmap="viridis",
        extent=(ox, ox + W * r, oy, oy + H * r),
        vmin=0,
        vmax=float(np.nanpercentile(h.top - h.ground, 99)),
    )
    fig.colorbar(im, ax=ax, shrink=0.7, label="height above ground [m]")
    if reference is not None:
        ref = np.linalg.inv(reference[0]) @ reference
        ax.plot(ref[:, 0, 3], ref[:, 1, 3], "-", color="white", lw=2.0, label="reference")
    fe = res.frontend_poses
    ax.plot(fe[:, 0, 3], fe[:, 1, 3], "--", color="tab:orange", lw=1.0, label="odometry")
    ax.plot(res.poses[:, 0, 3], res.poses[:, 1, 3], "-", color="tab:red", lw=1.0, label="SLAM")
    kp = res.keyframe_poses
    for c, q in res.loop_edges:
        ax.plot([kp[c, 0, 3], kp[q, 0, 3]], [kp[c, 1, 3], kp[q, 1, 3]], "r-", lw=0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(f"{len(res.loop_edges)} accepted loop edges (red), {len(kp)} keyframes")
    return save_figure(fig, path, dpi=110)
