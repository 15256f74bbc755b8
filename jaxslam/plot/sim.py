"""Figures of simulated worlds: occupancy maps with people, a robot's route and trajectory; the 3D
street grid seen from above."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxslam.plot import save_figure  # (importing jaxslam.plot selects Agg without a display)

__all__ = ["plot_grid_world", "plot_street_world"]


def plot_grid_world(
    world_map,
    path: str | Path,
    *,
    people=None,
    tracks: np.ndarray | None = None,
    route: np.ndarray | None = None,
    trajectory: np.ndarray | None = None,
    start=None,
    title: str = "",
) -> Path:
    """The occupancy map (metres; row 0 = smallest y), people discs (and their ``tracks``
    ``(T, P, 2)``), a ``route`` of waypoints, a ``trajectory`` ``(T, >=2)`` and a ``start`` pose."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    d = np.asarray(world_map.data)
    img = np.full(d.shape, 0.5)
    img[d == 0] = 1.0
    img[d == 100] = 0.0
    h, w = d.shape
    ox, oy, yaw = world_map.origin
    r = world_map.resolution
    fig, ax = plt.subplots(figsize=(8, 8 * h / max(w, 1) + 0.6))
    # yaw != 0 is drawn unrotated around the origin (map frame)
    ax.imshow(img, cmap="gray", origin="lower", vmin=0, vmax=1,
              extent=(ox, ox + w * r, oy, oy + h * r))  # fmt: skip
    if tracks is not None and np.size(tracks):
        for i in range(tracks.shape[1]):
            ax.plot(tracks[:, i, 0], tracks[:, i, 1], "-", lw=0.8, color="tab:orange")
    if people is not None:
        for p, rad in zip(np.asarray(people.position), np.asarray(people.radius), strict=True):
            ax.add_patch(Circle(tuple(p), rad, color="tab:orange", alpha=0.8))
    if route is not None and len(route):
        ax.plot(route[:, 0], route[:, 1], "x--", color="tab:blue", label="route")
    if trajectory is not None and len(trajectory):
        ax.plot(trajectory[:, 0], trajectory[:, 1], "-", color="tab:green", label="truth")
    if start is not None:
        x, y, th = (float(v) for v in start)
        ax.annotate("", (x + 0.5 * np.cos(th), y + 0.5 * np.sin(th)), (x, y),
                    arrowprops={"arrowstyle": "->", "color": "tab:red"})  # fmt: skip
        ax.plot([x], [y], "o", color="tab:red", label="start")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"world {w} x {h} cells at {r} m")
    if route is not None or trajectory is not None or start is not None:
        ax.legend(fontsize=8, loc="upper right")
    return save_figure(fig, path, dpi=110)


def plot_street_world(world, poses: np.ndarray, path: str | Path, *, title: str = "") -> Path:
    """Top view of a :class:`~jaxslam.sim.lidar3d.BoxWorld` (boxes coloured by height) with the
    route ``poses`` (S, 4, 4) and its start."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    lo, hi = np.asarray(world.lower), np.asarray(world.upper)
    fig, ax = plt.subplots(figsize=(8, 8))
    cmap = plt.get_cmap("viridis")
    top = max(float(hi[:, 2].max()), 1.0)
    for a, b in sorted(zip(lo, hi, strict=True), key=lambda ab: ab[1][2]):
        ax.add_patch(Rectangle(a[:2], *(b - a)[:2], color=cmap(b[2] / top), alpha=0.8, lw=0))
    ax.plot(poses[:, 0, 3], poses[:, 1, 3], "-", color="tab:red", lw=1.2, label="route")
    ax.plot(poses[:1, 0, 3], poses[:1, 1, 3], "o", color="tab:red", label="start")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, top))
    fig.colorbar(sm, ax=ax, shrink=0.7, label="box height [m]")
    ax.set_aspect("equal")
    ax.autoscale()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(title or f"{len(lo)} boxes")
    return save_figure(fig, path, dpi=110)
