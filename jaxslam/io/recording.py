"""RPLIDAR recordings on disk: ``scans.npz`` as ``jaxslam lidar record`` writes it and ``jaxslam
lidar replay`` reads it.

The file holds the padded arrays of :func:`jaxslam.io.rplidar.scans_to_arrays` (``angle_rad``,
``range_m``, ``quality`` (scans, points), ``count`` (scans,)) and the recording's counters. It is
read with ``allow_pickle=False``: loading a recording never runs code from the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxslam.errors import DataFileNotFoundError, DataFormatError
from jaxslam.io.atomic import atomic_path

__all__ = ["write_recording", "read_recording"]

_NEEDED = ("angle_rad", "range_m", "quality", "count", "dropped_packets", "dropped_bytes")


def write_recording(path, arrays: dict, stats: dict, lost, express: bool) -> Path:
    """Write ``arrays`` (of ``scans_to_arrays``) and the counters ``stats`` to ``path`` (.npz),
    atomically (a reader never sees a half-written file); ``lost`` (scans,) per-scan lost nodes."""
    path = Path(path)
    with atomic_path(path) as tmp:
        np.savez_compressed(
            tmp,
            **arrays,
            dropped_packets=stats.get("dropped_packets", 0),
            dropped_bytes=stats.get("dropped_bytes", 0),
            overflow_nodes=stats.get("overflow_nodes", 0),
            rejected_nodes=stats.get("rejected", 0),
            lost=np.asarray(lost, np.int64),
            express=express,
        )
    return path


def read_recording(path) -> dict:
    """The arrays of a recording (``path``: the ``.npz`` or the folder holding ``scans.npz``).

    Raises:
        DataFileNotFoundError: no such file.
        DataFormatError: not a readable ``.npz``, pickled objects inside, a missing array, or
            shapes that do not agree (``angle_rad`` / ``range_m`` (scans, points), ``count``
            (scans,) within 0..points).
    """
    p = Path(path)
    if p.is_dir():  # the folder of `lidar record`
        p = p / "scans.npz"
    if not p.is_file():
        raise DataFileNotFoundError(p, "recording does not exist")
    try:
        with np.load(p, allow_pickle=False) as z:
            arr = {k: z[k] for k in z.files}
    except ValueError as e:
        if "pickle" in str(e):
            raise DataFormatError(
                p, None, "holds pickled Python objects, which are never loaded (not a recording)"
            ) from e
        raise DataFormatError(p, None, f"not a readable .npz: {e}") from e
    except Exception as e:  # noqa: BLE001 - any unreadable file
        raise DataFormatError(p, None, f"not a readable .npz: {e}") from e
    miss = [k for k in _NEEDED if k not in arr]
    if miss:
        raise DataFormatError(p, None, f"recording lacks {', '.join(miss)}")
    S, N = arr["range_m"].shape if arr["range_m"].ndim == 2 else (None, None)
    if S is None or arr["angle_rad"].shape != (S, N) or arr["count"].shape != (S,):
        raise DataFormatError(
            p, None, "angle_rad/range_m must be (scans, points) and count (scans,)"
        )
    if (arr["count"] < 0).any() or (arr["count"] > N).any():
        raise DataFormatError(p, None, f"count must be within 0..{N}")
    return arr
