"""Matplotlib figures, host side (one module per capability). Uses the Agg backend when no display."""

from __future__ import annotations

import os

import matplotlib

if not os.environ.get("DISPLAY") and not os.environ.get("MPLBACKEND"):
    matplotlib.use("Agg")


def save_figure(fig, path, dpi: int = 110, *, tight_layout: bool = True, bbox_inches=None):
    """Lay out (optionally), write ``fig`` to ``path`` and close it; returns the path."""
    from pathlib import Path

    import matplotlib.pyplot as plt

    from jaxslam.io.atomic import atomic_path

    if tight_layout:
        fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches=bbox_inches)
    plt.close(fig)
    return path
