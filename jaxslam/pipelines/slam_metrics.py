"""Trajectory metrics of 2D SLAM, host side (NumPy): the Freiburg relations error and ATE.

Relations error (Kuemmerle et al. 2009): per relation ``e = delta*^-1 (x(t1)^-1 x(t2))``; the
statistics are mean and standard deviation of ``|translation(e)|`` (metres) and ``|angle(e)|``
(degrees). A pose at a stamp is the trajectory pose with the nearest stamp when it is closer than
``tolerance`` (the benchmark's 0.1 s); otherwise it is interpolated between the two bracketing poses
(linear in x, y and in the wrapped angle), and relations outside the trajectory's span are skipped.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jaxslam.errors import ConfigError
from jaxslam.geometry import between_poses, compose_poses

__all__ = [
    "loop_precision",
    "RelationsError", "poses_at_stamps", "relations_error", "align_se2", "ate_se2", "compose_poses",
    "between_poses", "speed_summary",
]  # fmt: skip


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class RelationsError(NamedTuple):
    """Statistics of the relations error.

    Attributes:
        translation_mean, translation_std: metres.
        rotation_mean, rotation_std: degrees.
        used: number of relations whose both stamps fall in the trajectory's span.
        translation, rotation: (used,) per-relation errors (metres, degrees).
    """

    translation_mean: float
    translation_std: float
    rotation_mean: float
    rotation_std: float
    used: int
    translation: np.ndarray
    rotation: np.ndarray

    def summary(self) -> dict:
        return {
            "relations_trans_m": self.translation_mean,
            "relations_trans_std_m": self.translation_std,
            "relations_rot_deg": self.rotation_mean,
            "relations_rot_std_deg": self.rotation_std,
            "relations_used": self.used,
        }


def poses_at_stamps(
    stamps: np.ndarray, poses: np.ndarray, query: np.ndarray, tolerance: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """Poses of a trajectory at query stamps.

    Args:
        stamps: (S,) seconds (sorted here; ties keep log order); poses: (S, 3) ``[x, y, theta]``.
        query: (Q,) seconds.
        tolerance: the nearest pose is used when within this many seconds.

    Returns:
        (Q, 3) poses and a (Q,) bool mask of the stamps inside the trajectory's span.
    """
    stamps = np.asarray(stamps, np.float64)
    poses = np.asarray(poses, np.float64)
    q = np.asarray(query, np.float64)
    if stamps.ndim != 1 or poses.shape != (stamps.shape[0], 3) or stamps.shape[0] < 1:
        raise ConfigError(
            f"stamps (S,) and poses (S, 3) expected, got {stamps.shape}, {poses.shape}"
        )
    order = np.argsort(stamps, kind="stable")  # some logs repeat or reorder stamps
    stamps, poses = stamps[order], poses[order]
    hi = np.clip(np.searchsorted(stamps, q), 1, max(len(stamps) - 1, 1))
    lo = hi - 1
    if len(stamps) == 1:
        lo = hi = np.zeros_like(hi)
    d_lo, d_hi = np.abs(q - stamps[lo]), np.abs(stamps[hi] - q)
    near = np.where(d_lo <= d_hi, lo, hi)
    out = poses[near].copy()
    span = max(len(stamps) - 1, 1)
    dt = stamps[hi] - stamps[lo]
    w = np.clip(np.where(dt > 0, (q - stamps[lo]) / np.where(dt > 0, dt, 1.0), 0.0), 0.0, 1.0)
    interp = np.concatenate(
        [
            poses[lo, :2] + w[:, None] * (poses[hi, :2] - poses[lo, :2]),
            _wrap(poses[lo, 2] + w * _wrap(poses[hi, 2] - poses[lo, 2]))[:, None],
        ],
        -1,
    )
    far = np.minimum(d_lo, d_hi) > tolerance
    out[far] = interp[far]
    inside = (q >= stamps[0] - tolerance) & (q <= stamps[min(span, len(stamps) - 1)] + tolerance)
    return out, inside


def relations_error(
    stamps: np.ndarray, poses: np.ndarray, t1, t2, delta, tolerance: float = 0.1
) -> RelationsError:
    """Freiburg benchmark error of a trajectory ``(stamps, poses)`` on relations ``(t1, t2, delta)``.

    Raises:
        ConfigError: no relation falls inside the trajectory's span.
    """
    p1, in1 = poses_at_stamps(stamps, poses, t1, tolerance)
    p2, in2 = poses_at_stamps(stamps, poses, t2, tolerance)
    ok = in1 & in2
    if not ok.any():
        raise ConfigError("no relation falls inside the trajectory's time span")
    est = between_poses(p1[ok], p2[ok])
    e = between_poses(np.asarray(delta, np.float64)[ok], est)  # delta^-1 * (x1^-1 x2)
    tr = np.hypot(e[:, 0], e[:, 1])
    rot = np.degrees(np.abs(_wrap(e[:, 2])))
    return RelationsError(
        float(tr.mean()),
        float(tr.std()),
        float(rot.mean()),
        float(rot.std()),
        int(ok.sum()),
        tr,
        rot,
    )


def align_se2(est_xy: np.ndarray, ref_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation R and translation t with ``R est + t ~ ref`` (Umeyama, no scale)."""
    me, mr = est_xy.mean(0), ref_xy.mean(0)
    H = (est_xy - me).T @ (ref_xy - mr)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, mr - R @ me


def ate_se2(est_xy: np.ndarray, ref_xy: np.ndarray) -> float:
    """Absolute trajectory error (RMSE, metres) after the best SE(2) alignment."""
    est_xy, ref_xy = np.asarray(est_xy, np.float64), np.asarray(ref_xy, np.float64)
    R, t = align_se2(est_xy, ref_xy)
    return float(np.sqrt(np.mean(np.sum((est_xy @ R.T + t - ref_xy) ** 2, axis=1))))


def loop_precision(
    keyframes, loop_edges, loop_measurements, reference, distance: float = 3.0,
    trans: float = 0.3, rot_deg: float = 3.0,
) -> dict:  # fmt: skip
    """Precision of accepted loops against reference poses (S, 3) of the scans.

    ``keyframes`` (K,) scan index of each keyframe; ``loop_edges`` (L, 2) keyframe pairs
    (candidate, query); ``loop_measurements`` (L, 3) the query's verified pose in the candidate's
    frame. ``loops_precision``: the fraction whose two scans lie within ``distance`` of each other
    by the reference (the place-recognition criterion); ``loops_pose_precision``: the fraction
    whose verified relative pose is within ``trans`` metres and ``rot_deg`` degrees of the
    reference's (what a pose-graph edge needs). None without loops.
    """
    ref = np.asarray(reference, np.float64)
    edges = np.asarray(loop_edges, int).reshape(-1, 2)
    if edges.shape[0] == 0:
        return {"loops_precision": None, "loops_pose_precision": None}
    a, b = np.asarray(keyframes)[edges[:, 0]], np.asarray(keyframes)[edges[:, 1]]
    near = np.hypot(*(ref[a, :2] - ref[b, :2]).T) < distance
    err = between_poses(between_poses(ref[a], ref[b]), np.asarray(loop_measurements))
    good = (np.hypot(err[:, 0], err[:, 1]) < trans) & (np.abs(np.degrees(err[:, 2])) < rot_deg)
    return {"loops_precision": float(near.mean()), "loops_pose_precision": float(good.mean())}


def speed_summary(scans: int, time_s: float, compile_s: float, duration_s: float) -> dict:
    """The run-speed keys of a SLAM summary: real-time factor with and without the compile time,
    scans per second (None where a time is zero)."""
    return {
        "realtime_factor": duration_s / time_s if time_s > 0 else None,
        "realtime_factor_excluding_compile": (
            duration_s / (time_s - compile_s) if time_s > compile_s else None
        ),
        "scans_per_s": scans / time_s if time_s > 0 else None,
    }
