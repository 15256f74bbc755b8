"""Figures for the RPLIDAR capability: scans and the calibration report (host side)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxslam.plot import save_figure  # (importing jaxslam.plot selects Agg without a display)

__all__ = ["plot_scans", "plot_calibration", "plot_world"]


def plot_scans(
    arrays: dict[str, np.ndarray], path: str | Path, max_scans: int = 8, title: str = ""
) -> Path:
    """Points of up to ``max_scans`` scans (sensor frame, metres) and the points-per-scan count."""
    import matplotlib.pyplot as plt

    from jaxslam.io.rplidar import scans_to_padded

    pts, mask = scans_to_padded(arrays)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 5))
    S = pts.shape[0]
    for i in np.linspace(0, S - 1, min(S, max_scans)).astype(int) if S else []:
        p = pts[i][mask[i]]
        ax.scatter(p[:, 0], p[:, 1], s=2, label=f"scan {i}")
    ax.scatter([0], [0], marker="^", c="k")
    ax.set_aspect("equal")
    ax.set_xlabel("x forward [m]")
    ax.set_ylabel("y left [m]")
    import textwrap

    ax.set_title("\n".join(textwrap.wrap(title or "RPLIDAR scans (sensor frame)", 60)), fontsize=10)
    if S:
        ax.legend(fontsize=7, markerscale=4)
    counts = np.asarray(arrays["count"])
    ax2.plot(counts, ".-", label="points per revolution")
    ax2.set_xlabel("scan")
    ax2.set_ylabel("points per revolution")
    ax2.set_title(
        f"{S} revolutions, median {np.median(counts) if S else 0:.0f} points", fontsize=10
    )
    return save_figure(fig, path, dpi=110)


def plot_calibration(report, path: str | Path) -> Path:
    """Sensor vs reference (points in the plane) and the per-point distance/angle errors."""
    import matplotlib.pyplot as plt

    pts = report["points"]
    sd = np.asarray(pts["sensor_distance_mm"])
    rd = np.asarray(pts["reference_distance_mm"])
    fig, axs = plt.subplots(1, 3, figsize=(14, 4.5))
    lo, hi = float(min(rd.min(), sd.min())) - 5, float(max(rd.max(), sd.max())) + 5
    axs[0].plot([lo, hi], [lo, hi], "k--", lw=1, label="sensor = reference")
    fit = report["fit"]
    axs[0].plot(
        [lo, hi],
        [fit["bias_mm"] + fit["scale"] * lo, fit["bias_mm"] + fit["scale"] * hi],
        "b-",
        lw=1,
        label=f"fit: {fit['bias_mm']:.1f} mm + {fit['scale']:.4f} x ref",
    )
    axs[0].scatter(rd, sd, marker="x", c="r", label="points")
    axs[0].set_xlabel("reference distance [mm]")
    axs[0].set_ylabel("sensor distance [mm]")
    axs[0].legend(fontsize=8)
    axs[0].set_title("sensor vs reference")
    k = np.arange(sd.shape[0])
    axs[1].bar(k, np.asarray(pts["distance_error_mm"]))
    tol_d = report["tolerance"]["distance_mm"]
    for s in (-1, 1):
        axs[1].axhline(s * tol_d, color="r", ls="--")
    axs[1].set_xlabel("point")
    axs[1].set_ylabel("distance error [mm]")
    axs[1].set_title(f"bias {report['overall']['distance_bias_mm']:.2f} mm")
    axs[2].bar(k, np.asarray(pts["angle_error_deg"]))
    tol_a = report["tolerance"]["angle_deg"]
    for s in (-1, 1):
        axs[2].axhline(s * tol_a, color="r", ls="--")
    axs[2].set_xlabel("point")
    axs[2].set_ylabel("angle error [deg]")
    axs[2].set_title(f"bias {report['overall']['angle_bias_deg']:.3f} deg")
    return save_figure(fig, path, dpi=110)


def plot_sets(report, path: str | Path) -> Path:
    """Distance sets of one object moved between sets (calibration test 2)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    ang = np.asarray(report["points"]["sensor_angle_deg"])
    for name, vals in report["points"]["sets_mm"].items():
        ax.plot(ang, vals, "o-", label=name)
    ax.set_xlabel("sensor angle [deg]")
    ax.set_ylabel("distance [mm]")
    ax.legend()
    ax.set_title(
        "object moved between sets: steps "
        + ", ".join(f"{s:.1f}" for s in report["overall"]["mean_step_mm"])
        + " mm"
    )
    return save_figure(fig, path, dpi=110)


def plot_world(
    segments: np.ndarray, pose, arrays: dict[str, np.ndarray] | None, path: str | Path
) -> Path:
    """The emulator's world (segments, sensor pose) and optionally one scan in the world frame."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5))
    for k, (a, b) in enumerate(segments):
        ax.plot([a[0], b[0]], [a[1], b[1]], "k-", label="walls" if k == 0 else None)
    x, y, th = pose
    ax.plot([x], [y], "r^", label="sensor")
    if arrays is not None and len(arrays["count"]):
        from jaxslam.io.rplidar import scans_to_padded

        pts, mask = scans_to_padded(arrays)
        p = pts[0][mask[0]]
        c, s = np.cos(th), np.sin(th)
        ax.scatter(x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1], s=2, c="b",
                   label=f"first scan ({p.shape[0]} points)")  # fmt: skip
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=8, loc="best")
    ax.set_title("emulated world")
    return save_figure(fig, path, dpi=110)
