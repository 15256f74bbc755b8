"""Figures of loop-closure detection: PR and ROC curves, descriptors, loops on the trajectory."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxslam.plot import save_figure  # noqa: E402

__all__ = ["plot_pr", "plot_roc", "plot_descriptor", "plot_loops", "save"]


def save(fig, path: str | Path) -> Path:
    """Save a figure (150 dpi, tight bounding box) and close it."""
    return save_figure(fig, path, dpi=150, tight_layout=False, bbox_inches="tight")


def plot_pr(curves: dict, ax=None, title: str = "Precision-recall"):
    """Precision-recall curves, ``curves[label] = PRCurve`` (or ``(precision, recall, f1_max)``)."""
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(5, 4))
    for label, c in curves.items():
        p, r, f1 = (c.precision, c.recall, c.f1_max) if hasattr(c, "precision") else c
        ax.plot(r, p, label=f"{label} (F1max {f1:.2f})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    return fig if fig is not None else ax.figure


def plot_roc(curves: dict, ax=None, title: str = "ROC", logx: bool = True):
    """ROC curves, ``curves[label] = (fpr, tpr, detection_at_zero_fa)``."""
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(5, 4))
    for label, (fpr, tpr, d0) in curves.items():
        f = np.asarray(fpr)
        if logx:
            f = np.maximum(f, 1e-6)
        ax.plot(f, tpr, label=f"{label} (det@0FA {100 * d0:.1f} %)")
    if logx:
        ax.set_xscale("log")
        ax.set_xlim(1e-6, 1)
    ax.set_xlabel("false alarm rate")
    ax.set_ylabel("detection rate")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    return fig if fig is not None else ax.figure


def plot_descriptor(desc, ax=None, title: str = "Scan Context"):
    """One descriptor as an image (rings down, sectors across)."""
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(6, 2.5))
    ax.imshow(np.asarray(desc), aspect="auto", origin="lower", cmap="viridis")
    ax.set_xlabel("sector")
    ax.set_ylabel("ring")
    ax.set_title(title)
    return fig if fig is not None else ax.figure


def plot_loops(poses, query, match, accepted, correct=None, ax=None, title: str = "Detected loops"):
    """Trajectory with accepted loop pairs (green correct, red wrong when ``correct`` given)."""
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(5, 5))
    xy = np.asarray(poses)[:, :2]
    ax.plot(xy[:, 0], xy[:, 1], "-", color="0.6", lw=0.8, label="trajectory")
    q, m, a = np.asarray(query), np.asarray(match), np.asarray(accepted, bool)
    ok = np.ones_like(a) if correct is None else np.asarray(correct, bool)
    names = ("false loops", "true loops") if correct is not None else (None, "loops")
    for sel, col, name in (
        (a & ~ok, "tab:red", names[0]),
        (a & ok, "tab:green", names[1]),
    ):  # true on top
        for k, (i, j) in enumerate(zip(q[sel], m[sel], strict=True)):
            ax.plot(
                [xy[i, 0], xy[j, 0]],
                [xy[i, 1], xy[j, 1]],
                "-",
                color=col,
                lw=0.6 if col == "tab:red" else 1.2,
                label=f"{name} ({int(sel.sum())})" if k == 0 else None,
            )
    ax.legend(fontsize=8, loc="best")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    return fig if fig is not None else ax.figure
