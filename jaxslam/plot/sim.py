"""Figures of simulated occupancy worlds: the map, people, a robot's route and trajectory."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxslam.plot import save_figure  # (importing jaxslam.plot selects Agg without a display)

__all__ = ["plot_grid_world"]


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
