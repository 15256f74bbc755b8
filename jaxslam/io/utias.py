"""UTIAS Multi-Robot Cooperative Localization and Mapping (MRCLAM) data, host side.

Leung, Halpern, Barfoot, Liu, "The UTIAS multi-robot cooperative localization and mapping
dataset", IJRR 30(8), 2011. Five iRobot Create robots in a 15 m x 8 m room, 15 barcoded cylindrical
landmarks, Vicon ground truth for robots and landmarks, range-bearing measurements from each robot's
monocular camera.

The expected folder is one ``MRCLAM_DatasetN`` of the 50 Hz resampled form (the output of UTIAS's
``sampleMRCLAMdataSet.m``): ``Barcodes.dat``, ``Landmark_Groundtruth.dat`` and, per robot,
``RobotN_{Odometry,Groundtruth,Measurement}.dat``:

- ``Odometry``: ``t [s]  v [m/s]  omega [rad/s]`` (commanded forward and angular velocity).
- ``Groundtruth``: ``t [s]  x [m]  y [m]  theta [rad]`` (Vicon, world frame).
- ``Measurement``: ``t [s]  barcode  range [m]  bearing [rad]`` (robot frame, counter-clockwise
  from the forward axis).
- ``Barcodes``: ``subject  barcode``; subjects 1-5 are the robots, 6-20 the landmarks.
- ``Landmark_Groundtruth``: ``subject  x [m]  y [m]  x_sd [m]  y_sd [m]``.

**Time column precision.** The shared copy prints every value with 5 significant digits, so from
t = 1000 s on the time column only has 0.1 s resolution (five consecutive 50 Hz rows share one
printed time). When the time column of the odometry / ground-truth file is exactly the 5-digit
rounding of a uniform grid, :func:`load_utias` replaces it by that grid (``time_regridded``), and
snaps measurement times to the grid; measurement times after 1000 s remain uncertain by up to
+-0.04 s (2 samples), which the printed data cannot resolve.

Functions:
    load_utias: read one robot's files -> :class:`UtiasRobot`.
    utias_sequence: fixed-shape, padded step sequence for a ``lax.scan`` filter ->
        :class:`UtiasSequence`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Bool, Float, Int

from jaxslam.errors import ConfigError, DataFormatError
from jaxslam.io._loaders import (
    DataFileNotFoundError,
    check_nondecreasing,
    freeze,
    pack,
    positive_int,
    require_file,
    row_error,
)
from jaxslam.io._text import read_table

__all__ = [
    "DataFileNotFoundError",
    "UtiasRobot",
    "UtiasSequence",
    "load_utias",
    "utias_sequence",
    "ROBOT_SUBJECTS",
]

#: Subject numbers of the five robots in ``Barcodes.dat``.
ROBOT_SUBJECTS = (1, 2, 3, 4, 5)


# --------------------------------------------------------------------------- helpers (host side)


def _check_integer_column(path: Path, col: np.ndarray, what: str) -> np.ndarray:
    bad = np.nonzero(col != np.round(col))[0]
    if bad.size:
        k = int(bad[0])
        raise row_error(path, k, f"{what} {col[k]!r} is not an integer")
    return np.round(col).astype(np.int64)


def _round_sig(x: np.ndarray, digits: int) -> np.ndarray:
    """Round to ``digits`` significant digits (as ``%.{digits}g`` prints)."""
    x = np.asarray(x, dtype=np.float64)
    mag = np.floor(np.log10(np.maximum(np.abs(x), 1e-300)))
    scale = 10.0 ** (digits - 1 - mag)
    return np.where(x == 0, 0.0, np.round(x * scale) / scale)


def _uniform_grid(t: np.ndarray) -> tuple[np.ndarray, float] | None:
    """The uniform grid whose 5-significant-digit printing is ``t``, or None if there is none.

    Rows agree when ``|t - grid| <= 1e-6 s`` or when ``t`` equals the grid rounded to 5
    significant digits (the shared MRCLAM copy's printing).
    """
    if t.size < 3:
        return None
    d = np.diff(t)
    pos = d[d > 0]
    if pos.size == 0:
        return None
    h = float(np.median(pos))
    # the first rows are printed at full 0.02 s resolution: refine h from the longest exact prefix
    grid = t[0] + h * np.arange(t.size)
    exact = np.abs(t - grid) <= 1e-6
    if not exact[:2].all():
        return None
    k = int(np.argmin(exact)) if not exact.all() else t.size
    if k > 1:
        h = (t[k - 1] - t[0]) / (k - 1)
        grid = t[0] + h * np.arange(t.size)
    tol = 1e-9 * np.maximum(np.abs(t), 1.0)
    ok = (np.abs(t - grid) <= 1e-6) | (np.abs(_round_sig(grid, 5) - t) <= tol)
    if not ok.all():
        return None
    return grid, h


# --------------------------------------------------------------------------------------- loader


@dataclass(frozen=True, eq=False)
class UtiasRobot:
    """One robot of one MRCLAM dataset (NumPy float64 arrays, world frame from Vicon).

    Attributes:
        odometry: (T, 3) ``[t [s], v [m/s], omega [rad/s]]`` commanded velocities, time sorted.
        groundtruth: (G, 4) ``[t [s], x [m], y [m], theta [rad]]`` Vicon pose, theta in (-pi, pi].
        measurements: (M, 4) ``[t [s], landmark_index, range [m], bearing [rad]]``, landmark
            measurements only (robot barcodes removed), ``landmark_index`` in ``0..L-1`` (as a
            float; subject 6..20 -> 0..14), bearing in the robot frame, counter-clockwise positive.
        landmarks: (L, 2) ground-truth ``[x, y]`` of the landmarks [m], row = landmark index.
        landmark_subjects: (L,) int64 subject number of each landmark index (6..20).
        landmark_barcodes: (L,) int64 barcode of each landmark index.
        robot: robot number 1..5.
        folder: the dataset folder.
        dropped_unknown_barcodes: measurements removed because their barcode maps to no landmark
            or robot subject.
        dropped_robot_measurements: measurements of other robots (barcodes of subjects 1-5),
            removed.
        time_regridded: whether the odometry/ground-truth times were repaired, i.e. replaced by
            the uniform grid that the file's 5-significant-digit time column rounds (see the
            module docstring); False when the file's times are exact.
        sample_period: the grid period [s] when ``time_regridded`` (0.02 for the 50 Hz form),
            else the median odometry time step.
    """

    odometry: Float[np.ndarray, "T 3"]
    groundtruth: Float[np.ndarray, "G 4"]
    measurements: Float[np.ndarray, "M 4"]
    landmarks: Float[np.ndarray, "L 2"]
    landmark_subjects: Int[np.ndarray, " L"]
    landmark_barcodes: Int[np.ndarray, " L"]
    robot: int
    folder: str
    dropped_unknown_barcodes: int
    dropped_robot_measurements: int
    time_regridded: bool
    sample_period: float

    @property
    def n_landmarks(self) -> int:
        """Number of landmarks (15 in MRCLAM)."""
        return int(self.landmarks.shape[0])


def _read_barcodes(path: Path) -> dict[int, int]:
    """``barcode -> subject`` from ``Barcodes.dat`` (validated)."""
    tab = read_table(require_file(path), 2)
    subj = _check_integer_column(path, tab[:, 0], "subject")
    code = _check_integer_column(path, tab[:, 1], "barcode")
    for arr, what in ((subj, "subject"), (code, "barcode")):
        seen: set[int] = set()
        for k, v in enumerate(arr.tolist()):
            if v in seen:
                raise row_error(path, k, f"{what} {v} appears twice")
            seen.add(v)
    return {int(c): int(s) for s, c in zip(subj, code, strict=True)}


def _read_landmarks(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Sorted landmark subjects (L,) and their ``[x, y]`` (L, 2) from ``Landmark_Groundtruth``."""
    tab = read_table(require_file(path), 5)
    subj = _check_integer_column(path, tab[:, 0], "subject")
    order = np.argsort(subj, kind="stable")
    s_sorted = subj[order]
    dup = np.nonzero(np.diff(s_sorted) == 0)[0]
    if dup.size:
        raise row_error(path, int(order[dup[0] + 1]), f"subject {int(s_sorted[dup[0]])} twice")
    robots = np.nonzero(np.isin(subj, ROBOT_SUBJECTS))[0]
    if robots.size:
        raise row_error(path, int(robots[0]), f"subject {int(subj[robots[0]])} is a robot")
    return s_sorted, tab[order, 1:3].copy()


def load_utias(folder: str | Path, robot: int = 1) -> UtiasRobot:
    """Read one robot of a 50 Hz resampled MRCLAM dataset.

    Args:
        folder: the ``MRCLAM_DatasetN`` folder (e.g. ``data_path("ekf", "utias_mrclam",
            "MRCLAM_Dataset1")``).
        robot: robot number, 1..5.

    Returns:
        The robot's odometry, Vicon ground truth and landmark measurements, and the landmark map.

    Raises:
        ConfigError: ``robot`` is not an integer in 1..5.
        DataFileNotFoundError: the folder or one of the files is absent (it is both a
            DataFormatError and a DataNotFoundError).
        DataFormatError: a malformed file (wrong column count, non-numeric or non-finite value,
            no rows, time going backwards, non-integer barcode/subject, non-positive range,
            duplicate subject/barcode); the message names the file and line.
    """
    if isinstance(robot, bool) or not isinstance(robot, int | np.integer) or not 1 <= robot <= 5:
        raise ConfigError(f"robot must be an integer in 1..5, got {robot!r}")
    robot = int(robot)
    folder = Path(folder)
    if not folder.is_dir():
        raise DataFileNotFoundError(folder, "dataset folder does not exist")
    f_odo = require_file(folder / f"Robot{robot}_Odometry.dat")
    f_gt = require_file(folder / f"Robot{robot}_Groundtruth.dat")
    f_meas = require_file(folder / f"Robot{robot}_Measurement.dat")

    code_to_subject = _read_barcodes(folder / "Barcodes.dat")
    lm_subjects, landmarks = _read_landmarks(folder / "Landmark_Groundtruth.dat")
    subject_to_code = {s: c for c, s in code_to_subject.items()}
    missing = [int(s) for s in lm_subjects if int(s) not in subject_to_code]
    if missing:
        raise DataFormatError(folder / "Barcodes.dat", None, f"no barcode for landmark {missing}")
    lm_codes = np.array([subject_to_code[int(s)] for s in lm_subjects], dtype=np.int64)

    odo = read_table(f_odo, 3, min_rows=2)
    gt = read_table(f_gt, 4, min_rows=2)
    meas = read_table(f_meas, 4)
    check_nondecreasing(f_odo, odo[:, 0])
    check_nondecreasing(f_gt, gt[:, 0])
    check_nondecreasing(f_meas, meas[:, 0])
    codes = _check_integer_column(f_meas, meas[:, 1], "barcode")
    bad = np.nonzero(meas[:, 2] <= 0)[0]
    if bad.size:
        raise row_error(f_meas, int(bad[0]), f"range {meas[bad[0], 2]!r} is not positive")

    # Repair the 5-significant-digit time column (see the module docstring).
    g_odo, g_gt = _uniform_grid(odo[:, 0]), _uniform_grid(gt[:, 0])
    regridded = (
        g_odo is not None
        and g_gt is not None
        and abs(g_odo[1] - g_gt[1]) <= 1e-9
        and abs(odo[0, 0] - gt[0, 0]) <= 1e-6
        and max(np.abs(g_odo[0] - odo[:, 0]).max(), np.abs(g_gt[0] - gt[:, 0]).max()) > 1e-6
    )
    if regridded:
        h = g_odo[1]
        odo[:, 0], gt[:, 0] = g_odo[0], g_gt[0]
        if meas.shape[0]:
            meas[:, 0] = odo[0, 0] + h * np.round((meas[:, 0] - odo[0, 0]) / h)
        period = float(h)
    else:
        d = np.diff(odo[:, 0])
        period = float(np.median(d[d > 0])) if (d > 0).any() else 0.0

    # barcode -> landmark index; robots and unknown barcodes removed.
    code_to_index = {int(c): i for i, c in enumerate(lm_codes)}
    robot_codes = {c for c, s in code_to_subject.items() if s in ROBOT_SUBJECTS}
    index = np.array([code_to_index.get(int(c), -1) for c in codes], dtype=np.int64)
    is_robot = np.array([int(c) in robot_codes for c in codes], dtype=bool)
    keep = index >= 0
    n_robot = int(is_robot.sum())
    n_unknown = int((~keep & ~is_robot).sum())
    out = np.column_stack([meas[keep, 0], index[keep].astype(np.float64), meas[keep, 2:4]])
    out = out.reshape(-1, 4)

    freeze(odo, gt, out, landmarks, lm_subjects, lm_codes)
    return UtiasRobot(
        odometry=odo,
        groundtruth=gt,
        measurements=out,
        landmarks=landmarks,
        landmark_subjects=lm_subjects,
        landmark_barcodes=lm_codes,
        robot=robot,
        folder=str(folder),
        dropped_unknown_barcodes=n_unknown,
        dropped_robot_measurements=n_robot,
        time_regridded=bool(regridded),
        sample_period=period,
    )


# ------------------------------------------------------------------------------------- sequence


@dataclass(frozen=True, eq=False)
class UtiasSequence:
    """Fixed-shape step sequence for a ``lax.scan`` EKF (NumPy arrays; T steps, K = max_obs).

    Step ``k`` covers the time interval ``(times[k] - controls[k, 2], times[k]]``: predict with the
    constant ``(v, omega)`` of ``controls[k]`` over ``dt = controls[k, 2]``, then update with the
    measurements taken in that interval (``mask[k]``).

    Attributes:
        controls: (T, 3) ``[v [m/s], omega [rad/s], dt [s]]``.
        z: (T, K, 2) ``[range [m], bearing [rad]]`` in the robot frame; 0 where masked.
        ids: (T, K) int32 true landmark index (data association oracle); -1 where masked.
        mask: (T, K) bool, which slots hold a measurement.
        overflow: (T,) int32 number of measurements of the step that did not fit in K slots (they
            are left out; non-zero only when K is smaller than the step's measurement count).
        times: (T,) end time of each step [s].
        truth: (T, 3) Vicon ``[x [m], y [m], theta [rad]]`` at ``times`` (linear interpolation,
            theta interpolated unwrapped, then wrapped to [-pi, pi)).
        initial_pose: (3,) Vicon pose at the start of step 0.
        start_time: start of step 0 [s].
        landmarks: (L, 2) ground-truth landmark ``[x, y]`` [m] (row = landmark index).
        decimate: odometry rows merged per step.
    """

    controls: Float[np.ndarray, "T 3"]
    z: Float[np.ndarray, "T K 2"]
    ids: Int[np.ndarray, "T K"]
    mask: Bool[np.ndarray, "T K"]
    overflow: Int[np.ndarray, " T"]
    times: Float[np.ndarray, " T"]
    truth: Float[np.ndarray, "T 3"]
    initial_pose: Float[np.ndarray, " 3"]
    start_time: float
    landmarks: Float[np.ndarray, "L 2"]
    decimate: int

    def __len__(self) -> int:
        return int(self.times.shape[0])

    @property
    def max_obs(self) -> int:
        """Measurement slots per step."""
        return int(self.mask.shape[1])


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _interp_pose(gt: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Ground-truth pose at times ``t`` (linear; heading unwrapped before interpolation)."""
    tg = gt[:, 0]
    th = np.unwrap(gt[:, 3])
    return np.column_stack(
        [np.interp(t, tg, gt[:, 1]), np.interp(t, tg, gt[:, 2]), _wrap(np.interp(t, tg, th))]
    )


def utias_sequence(
    data: UtiasRobot,
    *,
    max_obs: int = 8,
    t_start: float | None = None,
    t_end: float | None = None,
    decimate: int = 1,
) -> UtiasSequence:
    """Turn one robot's data into padded, fixed-shape EKF steps.

    The odometry rows with ``t_start <= t <= t_end`` are taken in order; step ``k`` merges rows
    ``k*decimate .. k*decimate + decimate - 1``: it spans from the first of them to the row after
    the last, with ``dt`` the summed row intervals and ``(v, omega)`` the dt-weighted mean (the plain
    mean on the uniform 50 Hz grid). ``n_rows - 1`` intervals give ``(n_rows - 1) // decimate``
    steps (a partial tail group is left out). A measurement belongs to the step whose interval
    ``(start, end]`` holds its time (1e-6 s tolerance); one at the very first start time belongs
    to no step.

    Args:
        data: from :func:`load_utias`.
        max_obs: measurement slots per step (K). MRCLAM Dataset 1 robots 1 and 2 have at most 6
            landmark measurements in one 50 Hz step (8 counting robot sightings).
        t_start: first odometry time to use [s] (None: the first row).
        t_end: last odometry time to use [s] (None: the last row).
        decimate: odometry rows merged into one step (1 = 50 Hz steps).

    Returns:
        The step sequence; measurements that do not fit in ``max_obs`` slots are counted in
        ``overflow`` (never silently lost).

    Raises:
        ConfigError: non-positive ``max_obs``/``decimate``, an empty or inverted time window, or a
            window with fewer than ``decimate + 1`` odometry rows.
    """
    max_obs = positive_int("max_obs", max_obs)
    decimate = positive_int("decimate", decimate)
    odo = data.odometry
    t = odo[:, 0]
    lo = -math.inf if t_start is None else float(t_start)
    hi = math.inf if t_end is None else float(t_end)
    if not lo < hi:
        raise ConfigError(f"need t_start < t_end, got {t_start!r} >= {t_end!r}")
    rows = np.nonzero((t >= lo - 1e-9) & (t <= hi + 1e-9))[0]
    n_steps = (rows.size - 1) // decimate if rows.size else 0
    if n_steps < 1:
        raise ConfigError(
            f"the window [{t_start}, {t_end}] holds {rows.size} odometry rows; "
            f"need at least {decimate + 1} for one step"
        )
    rows = rows[: n_steps * decimate + 1]
    tr = t[rows]
    dt_rows = np.diff(tr)  # interval r: (tr[r], tr[r+1]] with the velocities of row r
    v = odo[rows[:-1], 1].reshape(n_steps, decimate)
    w = odo[rows[:-1], 2].reshape(n_steps, decimate)
    dtr = dt_rows.reshape(n_steps, decimate)
    dt = dtr.sum(axis=1)
    wts = np.where(dt[:, None] > 0, dtr / np.where(dt > 0, dt, 1.0)[:, None], 1.0 / decimate)
    controls = np.column_stack([(v * wts).sum(1), (w * wts).sum(1), dt])
    starts = tr[:-1:decimate]
    ends = tr[decimate::decimate]

    m = data.measurements
    eps = 1e-6
    inside = (m[:, 0] > starts[0] + eps) & (m[:, 0] <= ends[-1] + eps)
    m = m[inside]
    step = np.searchsorted(ends, m[:, 0] - eps, side="left")
    order = np.argsort(step, kind="stable")
    m, step = m[order], step[order]
    slot, fits, overflow = pack(step, n_steps, max_obs)

    z = np.zeros((n_steps, max_obs, 2))
    ids = np.full((n_steps, max_obs), -1, dtype=np.int32)
    mask = np.zeros((n_steps, max_obs), dtype=bool)
    s, k = step[fits], slot[fits]
    z[s, k] = m[fits, 2:4]
    ids[s, k] = m[fits, 1].astype(np.int32)
    mask[s, k] = True

    truth = _interp_pose(data.groundtruth, ends)
    init = _interp_pose(data.groundtruth, starts[:1])[0]
    freeze(controls, z, ids, mask, overflow, ends, truth, init)
    return UtiasSequence(
        controls=controls,
        z=z,
        ids=ids,
        mask=mask,
        overflow=overflow,
        times=ends,
        truth=truth,
        initial_pose=init,
        start_time=float(starts[0]),
        landmarks=data.landmarks,
        decimate=decimate,
    )
