"""The robot loop's figure: map, trajectories, planned path and people on one page (``jaxslam demo``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxslam.io.atomic import atomic_path


def _extent(m):
    h, w = m.data.shape
    ox, oy, _ = m.origin
    return (ox, ox + w * m.resolution, oy, oy + h * m.resolution)


def plot_robot_demo(result, path: str | Path) -> Path:
    """Left: the true world (grey) under the SLAM map's occupied cells (blue), the true and the
    SLAM trajectories, the tour's waypoints, the path planned on the SLAM map from the last pose to
    the goal, the walkers' true tracks and the tracker's estimates. Right, top: OSPA per scan;
    bottom: visible walkers and estimated people per scan."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = result
    m = r.metrics
    fig = plt.figure(figsize=(13, 6.5))
    ax = fig.add_axes([0.04, 0.08, 0.56, 0.84])
    d = np.asarray(r.world.data)
    img = np.where(d == 100, 0.55, np.where(d == 0, 1.0, 0.8))
    ax.imshow(img, cmap="gray", origin="lower", vmin=0, vmax=1, extent=_extent(r.world))
    s = np.asarray(r.slam_map.data)
    occ = np.ma.masked_where(s != 100, np.ones(s.shape))
    ax.imshow(occ, cmap="winter", origin="lower", alpha=0.85, extent=_extent(r.slam_map),
              interpolation="nearest")  # fmt: skip
    tp = r.true_poses
    ax.plot(tp[:, 0], tp[:, 1], "k--", lw=1.2, label="true trajectory")
    ax.plot(r.slam.poses[:, 0], r.slam.poses[:, 1], "-", color="tab:blue", lw=1.5,
            label=f"SLAM trajectory (ATE {m['ate_m']:.3f} m)")  # fmt: skip
    ax.plot(*r.start[:2], "k^", ms=9, label="start")
    ax.plot(r.waypoints[:, 0], r.waypoints[:, 1], "ks", ms=6, mfc="none", label="tour waypoints")
    ax.plot(r.path.points[:, 0], r.path.points[:, 1], "-", color="tab:green", lw=2.5,
            label=f"planned on the SLAM map ({m['path_length_m']:.1f} m)")  # fmt: skip
    ax.plot(*r.goal, "*", color="tab:green", ms=14)
    for i in range(r.people_tracks.shape[1]):
        ax.plot(r.people_tracks[:, i, 0], r.people_tracks[:, i, 1], "-", color="tab:orange", lw=0.8,
                label="walkers (truth)" if i == 0 else None)  # fmt: skip
    est = r.estimates[..., :2][r.estimate_mask]
    if est.size:
        ax.plot(est[::2, 0], est[::2, 1], ".", color="tab:red", ms=2.5, label="tracked people")
    ax.set_xlim(*_extent(r.world)[:2])
    ax.set_ylim(*_extent(r.world)[2:])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.85)
    ax.set_title(f"seed {m['seed']}: map IoU {m['map_iou']:.3f}, {m['scans']} scans, "
                 f"{m['people']} walkers")  # fmt: skip
    t = np.asarray(r.slam.scan_index) * m["scan_period_s"]
    a1 = fig.add_axes([0.67, 0.56, 0.30, 0.36])
    a1.plot(t, r.ospa, color="tab:red", lw=1)
    a1.set_ylabel(f"OSPA (m, p={m['ospa_order']:g}, c={m['ospa_cutoff_m']:g})")
    a1.set_title(f"people: mean OSPA {m['ospa_m']:.3f} m")
    a1.set_ylim(0, m["ospa_cutoff_m"] * 1.05)
    a2 = fig.add_axes([0.67, 0.08, 0.30, 0.36])
    vis = r.visible[np.asarray(r.slam.scan_index)].sum(1)
    a2.step(t, vis, where="post", color="k", label="walkers in line of sight")
    a2.step(t, r.estimate_mask.sum(1), where="post", color="tab:red", label="estimated")
    a2.set_xlabel("time (s)")
    a2.set_ylabel("people")
    a2.legend(fontsize=7)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path
