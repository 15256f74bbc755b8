"""Ground-truth relations of the Freiburg SLAM benchmark (Kuemmerle et al. 2009), host side.

One relation per line: ``t1 t2 x y z roll pitch yaw``, the rigid motion from the robot pose at stamp
``t1`` to the pose at ``t2`` expressed in the ``t1`` frame (metres, radians). The 2D files have
z = roll = pitch = 0; only ``x y yaw`` are kept.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxslam.errors import DataFormatError
from jaxslam.io._text import read_table

__all__ = ["Relations", "read_relations"]


@dataclass(frozen=True)
class Relations:
    """Relations of one log.

    Attributes:
        t1, t2: (R,) stamps in seconds (the raw log's FLASER ``ipc_timestamp``).
        delta: (R, 3) ``[x, y, yaw]`` of the pose at ``t2`` in the frame of the pose at ``t1``.
        path: source file.
    """

    t1: np.ndarray
    t2: np.ndarray
    delta: np.ndarray
    path: str

    def __len__(self) -> int:
        return self.t1.shape[0]


def read_relations(path: str | Path) -> Relations:
    """Read a ``.relations`` file.

    Raises:
        DataFormatError: missing file, a line without 8 numbers, a non-finite value, or a non-zero
            z / roll / pitch (a 3D relation, which this 2D evaluator cannot use).
    """
    t = read_table(path, 8)
    bad = np.flatnonzero(np.any(np.abs(t[:, 4:7]) > 1e-9, axis=1))
    if bad.size:
        raise DataFormatError(path, None, f"relation {bad[0] + 1} has non-zero z/roll/pitch (3D)")
    return Relations(t1=t[:, 0], t2=t[:, 1], delta=t[:, [2, 3, 7]].copy(), path=str(path))
