"""Wheel odometry simulated from reference poses: the evaluation protocol of the corrected logs.

The corrected CARMEN logs carry the reference poses in their odometry fields too, so "wheel
odometry" there is the answer. :func:`noisy_odometry` makes an odometry that a SLAM front end can
use as a prior without being handed the result: the reference's increments between consecutive
scans, in the robot frame, each corrupted by independent random-walk noise (the noise model of the
simulated robot, :class:`jaxslam.sim.laser.RobotConfig`, per scan instead of per control step),
then integrated from the first reference pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxslam.errors import ConfigError

__all__ = ["OdometryNoise", "noisy_odometry"]


@dataclass(frozen=True)
class OdometryNoise:
    """Random-walk odometry noise per increment of ``d`` metres and ``a`` radians.

    Attributes:
        slip_sigma: translation noise, m per sqrt(m), along and across the heading (each axis
            ``slip_sigma * sqrt(d)``).
        turn_sigma: heading noise, rad per sqrt(rad) turned.
        drift_sigma: heading noise, rad per sqrt(m) driven. The heading's variance per increment is
            ``turn_sigma**2 * |a| + drift_sigma**2 * d``.
    """

    slip_sigma: float = 0.05
    turn_sigma: float = 0.05
    drift_sigma: float = 0.02

    def __post_init__(self) -> None:
        vals = (self.slip_sigma, self.turn_sigma, self.drift_sigma)
        if not all(np.isfinite(v) and v >= 0 for v in vals):
            raise ConfigError(f"OdometryNoise: sigmas must be finite and >= 0, got {vals}")


def noisy_odometry(poses, noise: OdometryNoise = OdometryNoise(), seed: int = 0) -> np.ndarray:
    """Odometry poses (S, 3) ``[x, y, theta]`` from reference poses (S, 3) with ``noise``.

    Increment k (from pose k to k+1, in the frame of pose k) gets independent zero-mean Gaussian
    noise; the noisy increments are integrated from ``poses[0]``. With zero noise the result
    equals ``poses`` (angles wrapped to (-pi, pi]). Deterministic for a given ``seed``.
    """
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 1:
        raise ConfigError(f"noisy_odometry: poses must be (S, 3) with S >= 1, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ConfigError("noisy_odometry: poses contain non-finite values")
    c, s = np.cos(p[:-1, 2]), np.sin(p[:-1, 2])
    d = p[1:, :2] - p[:-1, :2]
    dx = c * d[:, 0] + s * d[:, 1]
    dy = -s * d[:, 0] + c * d[:, 1]
    da = np.angle(np.exp(1j * (p[1:, 2] - p[:-1, 2])))
    dist = np.hypot(dx, dy)
    n = np.random.default_rng(seed).normal(size=(len(dx), 3))
    st = noise.slip_sigma * np.sqrt(dist)
    sa = np.sqrt(noise.turn_sigma**2 * np.abs(da) + noise.drift_sigma**2 * dist)
    dx, dy, da = dx + st * n[:, 0], dy + st * n[:, 1], da + sa * n[:, 2]
    # integrate: heading first (a cumulative sum), then each increment rotated by the heading it
    # starts from
    th = p[0, 2] + np.concatenate([[0.0], np.cumsum(da)])
    ch, sh = np.cos(th[:-1]), np.sin(th[:-1])
    steps = np.stack([ch * dx - sh * dy, sh * dx + ch * dy], -1)
    xy = p[0, :2] + np.concatenate([np.zeros((1, 2)), np.cumsum(steps, 0)])
    return np.column_stack([xy, np.angle(np.exp(1j * th))])
