"""Matplotlib figures, host side (one module per capability). Uses the Agg backend when no display."""

from __future__ import annotations

import os

import matplotlib

if not os.environ.get("DISPLAY") and not os.environ.get("MPLBACKEND"):
    matplotlib.use("Agg")
