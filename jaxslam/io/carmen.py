"""CARMEN laser logs (``FLASER`` lines; plain ``.log``/``.clf``, ``.gz`` or ``.bz2``), host side.

``FLASER n r1 .. rn x y theta odom_x odom_y odom_theta timestamp host logger_timestamp``.
Beam angles: a 180-degree field of view starting at -pi/2 (to the right), counter-clockwise. For
180/360 beams the spacing is pi/n (the last beam stops one step short of +pi/2), for 181/361 it is
pi/(n-1) (both ends included), as in the CARMEN and GMapping readers.

In the shared *corrected* logs the FLASER pose is the corrected trajectory (ground truth for tests).
In the *raw* Radish logs (``.clf.bz2``) both the laser pose and the odometry pose on the line are wheel
odometry, and ``timestamps`` are the ``ipc_timestamp`` field that the benchmark relations refer to.
"""

from __future__ import annotations

import bz2
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxslam.errors import DataFileNotFoundError, DataFormatError
from jaxslam.io._text import iter_lines, parse_floats

__all__ = ["CarmenLog", "read_carmen", "beam_angles", "scans_to_points", "laser_mount"]


@dataclass(frozen=True)
class CarmenLog:
    """Laser scans of one log.

    Attributes:
        ranges: (S, N) float64 ranges in metres, padded with 0 where a scan has fewer beams.
        num_beams: (S,) number of beams of each scan.
        angles: (N,) beam angles in radians of the most common beam count (laser frame).
        poses: (S, 3) ``[x, y, theta]`` of the laser at each scan (world frame).
        odom: (S, 3) the odometry pose written on the line.
        timestamps: (S,) seconds.
        path: source file.
    """

    ranges: np.ndarray
    num_beams: np.ndarray
    angles: np.ndarray
    poses: np.ndarray
    odom: np.ndarray
    timestamps: np.ndarray
    path: str

    def __len__(self) -> int:
        return self.ranges.shape[0]


def beam_angles(n: int, fov: float = np.pi) -> np.ndarray:
    """Beam angles (radians) of an ``n``-beam scan over ``fov`` starting at -fov/2."""
    step = fov / (n - 1) if n % 2 == 1 else fov / n
    return -fov / 2 + step * np.arange(n)


def _iter_log_lines(path: Path) -> Iterator[tuple[int, str]]:
    """Like :func:`iter_lines`, also for bzip2-compressed logs (``*.bz2``)."""
    if path.suffix != ".bz2":
        yield from iter_lines(path)
        return
    if not path.is_file():
        raise DataFileNotFoundError(path)
    with bz2.open(path, "rt", encoding="utf-8", errors="replace") as f:
        try:
            for i, raw in enumerate(f, start=1):
                s = raw.strip()
                if s and not s.startswith("#"):
                    yield i, s
        except (OSError, EOFError) as e:  # truncated or corrupt bzip2 stream
            raise DataFormatError(path, None, f"cannot read: {e}") from e


def read_carmen(path: str | Path, max_scans: int | None = None) -> CarmenLog:
    """Read the ``FLASER`` records of a CARMEN log (``.log``, ``.clf``, ``.gz``, ``.bz2``).

    Raises:
        DataFormatError: missing file, no FLASER line, a truncated/non-numeric/non-finite record,
            negative ranges, or scans of different beam counts.
    """
    path = Path(path)
    ranges, poses, odom, stamps = [], [], [], []
    n_ref = None
    for i, s in _iter_log_lines(path):
        if not s.startswith("FLASER"):
            continue
        toks = s.split()
        if len(toks) < 2:
            raise DataFormatError(path, i, "FLASER line without a beam count")
        try:
            n = int(toks[1])
        except ValueError:
            raise DataFormatError(path, i, f"beam count is not an integer: {toks[1]!r}") from None
        if n <= 1:
            raise DataFormatError(path, i, f"beam count must be > 1, got {n}")
        if len(toks) < 2 + n + 7:
            raise DataFormatError(
                path,
                i,
                f"FLASER with {n} beams needs {2 + n + 7} fields at least, found {len(toks)}",
            )
        if n_ref is None:
            n_ref = n
        elif n != n_ref:
            raise DataFormatError(path, i, f"beam count {n} differs from the first scan's {n_ref}")
        try:  # fast path; the validating parser names the bad field
            vals = np.asarray(toks[2 : 2 + n + 7], dtype=np.float64)
            if not np.all(np.isfinite(vals)):
                raise ValueError
        except ValueError:
            vals = np.asarray(parse_floats(toks[2 : 2 + n + 7], path, i, what="field"))
        r = vals[:n]
        if np.any(r < 0):
            raise DataFormatError(path, i, "negative range")
        ranges.append(r)
        poses.append(vals[n : n + 3])
        odom.append(vals[n + 3 : n + 6])
        stamps.append(vals[n + 6])
        if max_scans is not None and len(ranges) >= max_scans:
            break
    if not ranges:
        raise DataFormatError(path, None, "no FLASER records found")
    R = np.stack(ranges)
    return CarmenLog(
        ranges=R,
        num_beams=np.full(R.shape[0], R.shape[1], dtype=np.int32),
        angles=beam_angles(R.shape[1]),
        poses=np.asarray(poses, dtype=np.float64),
        odom=np.asarray(odom, dtype=np.float64),
        timestamps=np.asarray(stamps, dtype=np.float64),
        path=str(path),
    )


def scans_to_points(
    log: CarmenLog, max_range: float = 40.0, min_range: float = 0.05, mount=None
) -> tuple[np.ndarray, np.ndarray]:
    """Scans as padded 2D point sets in the laser frame, or with ``mount`` (the laser's pose
    ``[x, y, theta]`` in the robot frame, :func:`laser_mount`) in the robot frame.

    Returns:
        points: (S, N, 2) float64, metres (invalid beams are zeros).
        mask: (S, N) bool, True where min_range < range < max_range.
    """
    r = log.ranges
    mask = (r > min_range) & (r < max_range)
    a = log.angles if mount is None else log.angles + float(mount[2])
    c, s = np.cos(a), np.sin(a)
    pts = np.stack([r * c, r * s], axis=-1)
    if mount is not None:
        pts = pts + np.asarray(mount, np.float64)[:2]
    pts = np.where(mask[..., None], pts, 0.0)
    return pts, mask


def laser_mount(log: CarmenLog, tolerance: float = 1e-4) -> np.ndarray | None:
    """The laser's pose ``[x, y, theta]`` in the robot frame, from the FLASER lines' laser and
    odometry poses, when it is the same on every line (within ``tolerance``, m and rad): in a raw
    log both are wheel odometry, so their difference is the mounting (FR079's laser sits 4 cm
    behind the robot's centre). ``None`` when it varies (a corrected log's laser pose is the
    corrected trajectory, its odometry the wheels'). The Freiburg relations are motions of the
    robot frame."""
    from jaxslam.geometry import between_poses

    m = between_poses(log.odom, log.poses)
    mid = np.median(m, 0)
    dev = np.abs(m - mid)
    dev[:, 2] = np.abs(np.arctan2(np.sin(dev[:, 2]), np.cos(dev[:, 2])))
    return mid if np.all(dev <= tolerance) else None
