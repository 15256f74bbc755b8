"""Victoria Park (Guivant & Nebot, ACFR, Sydney 2001) tree detections, host side.

A utility car with a SICK laser drives ~26 min through a park; the landmarks are tree trunks.
Guivant & Nebot, "Optimization of the simultaneous localization and map-building algorithm for
real-time implementation", IEEE T-RA 17(3), 2001.

:func:`load_victoria` reads the ASCII export of ``kykleung/RFS-SLAM`` (``rfs_slam_ascii/``):

- ``measurements.dat``: ``t [s]  range [m]  bearing [rad]  diameter [m]``: the trees that
  ``detectTreesI16.m`` extracted from each laser scan (several rows share one scan time). The file's
  bearing is the laser's, ``0..pi`` with ``pi/2`` straight ahead (beam ``k`` at ``(k-1)/2`` degrees
  of the 361-beam scan, counter-clockwise from the car's right); it is converted here to the usual
  robot-frame bearing ``laser - pi/2``: 0 = straight ahead, counter-clockwise (left) positive,
  matching the ``atan2(dy, dx) - phi + pi/2`` observation model of the ACFR code.
- ``inputs.dat``: ``t [s]  speed [m/s]  steering [rad]`` at 40 Hz; the speed is that of the rear-left
  wheel encoder, the steering the front-wheel angle (positive left).
- ``gps.dat``: ``t [s]  x [m]  y [m]``, local metric GPS; rough ground truth only (dropouts, jumps).

All three share one time base (rebased to the first laser time + 0.852 s).

Functions:
    load_victoria: read the three files -> :class:`VictoriaPark`.
    victoria_sequence: time-ordered, padded step sequence for a ``lax.scan`` filter ->
        :class:`VictoriaSequence`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from jaxtyping import Bool, Float, Int

from jaxslam.errors import ConfigError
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
    "VictoriaCar",
    "VictoriaPark",
    "VictoriaSequence",
    "load_victoria",
    "victoria_sequence",
    "MAX_DETECTIONS_PER_SCAN",
]

#: Most tree detections in one scan of the shared ``measurements.dat`` (any range); 14 within 30 m.
MAX_DETECTIONS_PER_SCAN = 18


@dataclass(frozen=True)
class VictoriaCar:
    """Geometry of the ACFR utility car (``acfr_raw/info.txt``, "CAR parameters", see car.bmp).

    Attributes:
        L: distance between the rear and the front axle [m].
        H: lateral offset of the rear-left wheel encoder from the car's centreline [m]; the encoder
            speed ``v_e`` gives the rear-axle-centre speed ``v_c = v_e / (1 - tan(steering) H / L)``.
        a: forward offset of the laser ahead of the front axle [m]; the laser sits ``L + a`` =
            3.78 m ahead of the rear axle centre (the ``a = 3.78`` of the ACFR EKF code).
        b: lateral offset of the laser from the centreline [m], to the left (``SOURCES.md``; the
            ACFR model ``x' = x + dt (v_c cos(phi) - v_c/L tan(steering) (a sin(phi) + b cos(phi)))``
            uses ``b`` with this sign).
    """

    L: float = 2.83
    H: float = 0.76
    a: float = 0.95
    b: float = 0.5

    def __post_init__(self):
        for name in ("L", "H", "a", "b"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"VictoriaCar.{name} must be a finite number, got {v!r}")
        if self.L <= 0:
            raise ConfigError(f"VictoriaCar.L must be positive, got {self.L!r}")

    @property
    def laser_forward(self) -> float:
        """Forward offset of the laser from the rear axle centre, ``L + a`` [m]."""
        return self.L + self.a

    @property
    def laser_left(self) -> float:
        """Lateral (left) offset of the laser from the centreline, ``b`` [m]."""
        return self.b


@dataclass(frozen=True, eq=False)
class VictoriaPark:
    """The Victoria Park run (NumPy float64 arrays, one time base in seconds).

    Attributes:
        inputs: (N, 3) ``[t [s], speed [m/s], steering [rad]]`` (rear-left encoder speed, front
            wheel angle, counter-clockwise positive), strictly increasing times (40 Hz).
        meas: (M, 4) ``[t [s], range [m], bearing [rad], diameter [m]]`` tree detections; bearing
            in the car frame, 0 straight ahead, counter-clockwise positive, in ``(-pi/2, pi/2)``;
            rows of one scan share ``t``.
        gps: (G, 3) ``[t [s], x [m], y [m]]`` local GPS (rough; dropouts and jumps).
        scan_times: (S,) the distinct detection times (scans with at least one tree).
        car: the car geometry.
        folder: the folder the files were read from.
    """

    inputs: Float[np.ndarray, "N 3"]
    meas: Float[np.ndarray, "M 4"]
    gps: Float[np.ndarray, "G 3"]
    scan_times: Float[np.ndarray, " S"]
    car: VictoriaCar
    folder: str


def _resolve_folder(folder: Path) -> Path:
    if (folder / "rfs_slam_ascii").is_dir():
        return folder / "rfs_slam_ascii"
    if not folder.is_dir():
        raise DataFileNotFoundError(folder, "dataset folder does not exist")
    return folder


def load_victoria(folder: str | Path, car: VictoriaCar | None = None) -> VictoriaPark:
    """Read Victoria Park's tree detections, car inputs and GPS.

    Args:
        folder: the ``rfs_slam_ascii`` folder, or its parent ``victoria_park`` (e.g.
            ``data_path("ekf", "victoria_park")``).
        car: car geometry to attach (default: the constants of ``info.txt``).

    Returns:
        The run, with the bearing converted to the car frame (``laser - pi/2``).

    Raises:
        DataFileNotFoundError: the folder or a file is absent (both a DataFormatError and a
            DataNotFoundError).
        DataFormatError: a malformed file (wrong column count, non-numeric or non-finite value, no
            rows, time going backwards (inputs: not strictly increasing), non-positive range,
            laser bearing outside ``[0, pi]``, negative diameter); the message names file and line.
    """
    root = _resolve_folder(Path(folder))
    f_meas = require_file(root / "measurements.dat")
    f_inp = require_file(root / "inputs.dat")
    f_gps = require_file(root / "gps.dat")

    meas = read_table(f_meas, 4)
    check_nondecreasing(f_meas, meas[:, 0])
    for col, ok, what in (
        (1, meas[:, 1] > 0, "range is not positive"),
        (2, (meas[:, 2] >= 0) & (meas[:, 2] <= np.pi), "laser bearing is outside [0, pi]"),
        (3, meas[:, 3] >= 0, "diameter is negative"),
    ):
        bad = np.nonzero(~ok)[0]
        if bad.size:
            raise row_error(f_meas, int(bad[0]), f"{what}: {meas[bad[0], col]!r}")
    meas[:, 2] -= np.pi / 2

    inputs = read_table(f_inp, 3)
    check_nondecreasing(f_inp, inputs[:, 0], strict=True)
    gps = read_table(f_gps, 3)
    check_nondecreasing(f_gps, gps[:, 0])

    scan_times = np.unique(meas[:, 0])
    freeze(meas, inputs, gps, scan_times)
    return VictoriaPark(
        inputs=inputs,
        meas=meas,
        gps=gps,
        scan_times=scan_times,
        car=VictoriaCar() if car is None else car,
        folder=str(root),
    )


@dataclass(frozen=True, eq=False)
class VictoriaSequence:
    """Time-ordered, fixed-shape step sequence for a ``lax.scan`` filter (T steps, K = max_obs).

    ``times`` is the sorted union of the input times and the scan times. Step ``k`` predicts
    over ``dt = controls[k, 2] = times[k] - times[k-1]`` (0 for step 0) with the input in force
    over that interval (the latest input row at or before ``times[k-1]``; the first row before it
    starts), then updates with the trees detected at ``times[k]`` (none at pure input steps).

    Attributes:
        controls: (T, 3) ``[speed [m/s], steering [rad], dt [s]]``; speed is the rear-left encoder
            speed (see :class:`VictoriaCar` for the conversion to the axle centre).
        z: (T, K, 2) ``[range [m], bearing [rad]]`` car-frame detections (bearing: 0 ahead,
            counter-clockwise positive); 0 where masked.
        diameter: (T, K) tree diameter [m]; 0 where masked.
        mask: (T, K) bool, which slots hold a detection.
        overflow: (T,) int32 detections within ``max_range`` that did not fit in K slots (left out).
        has_scan: (T,) bool, a laser scan with at least one tree (of any range) is at this step.
        times: (T,) step end times [s].
        gps: (G, 3) ``[t, x, y]`` GPS rows with ``t <= times[-1]`` (rough ground truth).
        dropped_range: detections left out because their range exceeds ``max_range``.
        max_range: the range limit used [m].
        car: the car geometry.
    """

    controls: Float[np.ndarray, "T 3"]
    z: Float[np.ndarray, "T K 2"]
    diameter: Float[np.ndarray, "T K"]
    mask: Bool[np.ndarray, "T K"]
    overflow: Int[np.ndarray, " T"]
    has_scan: Bool[np.ndarray, " T"]
    times: Float[np.ndarray, " T"]
    gps: Float[np.ndarray, "G 3"]
    dropped_range: int
    max_range: float
    car: VictoriaCar = field(default_factory=VictoriaCar)

    def __len__(self) -> int:
        return int(self.times.shape[0])

    @property
    def max_obs(self) -> int:
        """Detection slots per step."""
        return int(self.mask.shape[1])


def victoria_sequence(
    data: VictoriaPark,
    *,
    max_obs: int = MAX_DETECTIONS_PER_SCAN,
    max_range: float = 30.0,
    t_end: float | None = None,
) -> VictoriaSequence:
    """Merge the inputs and the scans into time-ordered, padded EKF steps.

    Args:
        data: from :func:`load_victoria`.
        max_obs: detection slots per step (K). The default, 18, is the most trees in one scan of
            the shared data, so nothing overflows at any ``max_range``; 14 suffices for 30 m.
        max_range: detections farther than this [m] are left out (counted in ``dropped_range``).
        t_end: last time to include [s] (None: everything).

    Returns:
        The step sequence; detections that do not fit in ``max_obs`` are counted in ``overflow``.

    Raises:
        ConfigError: non-positive ``max_obs`` or ``max_range``, or a ``t_end`` before the first
            event.
    """
    max_obs = positive_int("max_obs", max_obs)
    if isinstance(max_range, bool) or not isinstance(max_range, int | float | np.floating):
        raise ConfigError(f"max_range must be a number, got {max_range!r}")
    if not max_range > 0:
        raise ConfigError(f"max_range must be positive, got {max_range!r}")
    hi = math.inf if t_end is None else float(t_end)

    t_in = data.inputs[:, 0]
    times = np.union1d(t_in, data.scan_times)
    times = times[times <= hi]
    if times.size == 0:
        raise ConfigError(f"t_end={t_end!r} is before the first input/scan time {t_in[0]!r}")
    n = times.size

    prev = np.concatenate([times[:1], times[:-1]])
    row = np.clip(np.searchsorted(t_in, prev, side="right") - 1, 0, t_in.size - 1)
    controls = np.column_stack([data.inputs[row, 1], data.inputs[row, 2], times - prev])

    m = data.meas[data.meas[:, 0] <= hi]
    has_scan = np.zeros(n, dtype=bool)
    has_scan[np.searchsorted(times, np.unique(m[:, 0]))] = True
    near = m[:, 1] <= max_range
    dropped = int((~near).sum())
    m = m[near]
    step = np.searchsorted(times, m[:, 0])  # exact: every scan time is in ``times``
    slot, fits, overflow = pack(step, n, max_obs)

    z = np.zeros((n, max_obs, 2))
    diam = np.zeros((n, max_obs))
    mask = np.zeros((n, max_obs), dtype=bool)
    s, k = step[fits], slot[fits]
    z[s, k] = m[fits, 1:3]
    diam[s, k] = m[fits, 3]
    mask[s, k] = True

    gps = data.gps[data.gps[:, 0] <= times[-1]]
    freeze(controls, z, diam, mask, overflow, has_scan, times)
    return VictoriaSequence(
        controls=controls,
        z=z,
        diameter=diam,
        mask=mask,
        overflow=overflow,
        has_scan=has_scan,
        times=times,
        gps=gps,
        dropped_range=dropped,
        max_range=float(max_range),
        car=data.car,
    )
