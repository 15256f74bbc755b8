"""jaxslam: differentiable estimators for laser and LiDAR robotics in JAX.

Subpackages are imported lazily (``jaxslam.ekf``, ``jaxslam.posegraph``, ...) so that
``import jaxslam`` stays fast. Nothing here changes global JAX configuration (x64 is the user's
choice: every kernel follows the dtype of its inputs).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_SUBPACKAGES = (
    "data",
    "errors",
    "geometry",
    "ekf",
    "registration",
    "place",
    "posegraph",
    "tracking",
    "mapping",
    "pipelines",
    "sim",
    "io",
    "plot",
    "cli",
)

__all__ = ["__version__", *_SUBPACKAGES]


def __getattr__(name: str):
    if name in _SUBPACKAGES:
        return importlib.import_module(f"jaxslam.{name}")
    raise AttributeError(f"module 'jaxslam' has no attribute {name!r}")
