"""Plain NumPy EKF-SLAM, the classic course algorithm (one run = a Python loop over steps).

Written independently of jaxslam's kernels, with the course's analytic Jacobians (to_frame /
from_frame / scan / inv_scan chain rule), so that it can serve both as the reference of the
equality test (same noise draws, float64, to 1e-9) and as the anchor of ``benchmarks/ekf_slam.py``.

Layout: slot k of the state holds landmark k (``x[3+2k : 5+2k]``), rows/columns of unmapped
landmarks stay zero; within a step the robot is moved, then every mapped landmark that is observed
updates the state in row order (gate ``z' Z^-1 z < gate``), then new landmarks are initialised
(the first unmapped observed one with ``init="one"``, or all of them).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "move",
    "to_frame",
    "from_frame",
    "scan",
    "inv_scan",
    "observe",
    "inv_observe",
    "run_ekf",
]


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def to_frame(F, p):
    """Point ``p`` (2,) expressed in frame ``F = [x, y, a]``; returns (pf, PF_f (2x3), PF_p (2x2))."""
    t, a = F[:2], F[2]
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    pf = R.T @ (p - t)
    px, py = p[0], p[1]
    x, y = t
    PF_f = np.array(
        [
            [-np.cos(a), -np.sin(a), np.cos(a) * (py - y) - np.sin(a) * (px - x)],
            [np.sin(a), -np.cos(a), -np.cos(a) * (px - x) - np.sin(a) * (py - y)],
        ]
    )
    return pf, PF_f, R.T


def from_frame(F, pf):
    """Point ``pf`` given in frame ``F`` expressed in the world; (pw, PW_f (2x3), PW_pf (2x2))."""
    t, a = F[:2], F[2]
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    pw = R @ pf + t
    px, py = pf
    PW_f = np.array(
        [[1.0, 0.0, -py * np.cos(a) - px * np.sin(a)], [0.0, 1.0, px * np.cos(a) - py * np.sin(a)]]
    )
    return pw, PW_f, R


def scan(p):
    """Range and bearing of a point in the sensor frame; (y, Y_p (2x2))."""
    px, py = p
    d = np.hypot(px, py)
    a = np.arctan2(py, px)
    Y_p = np.array([[px / d, py / d], [-py / d**2, px / d**2]])
    return np.array([d, a]), Y_p


def inv_scan(y):
    """Point in the sensor frame from range-bearing; (p, P_y (2x2))."""
    d, a = y
    p = np.array([d * np.cos(a), d * np.sin(a)])
    P_y = np.array([[np.cos(a), -d * np.sin(a)], [np.sin(a), d * np.cos(a)]])
    return p, P_y


def observe(r, p):
    """Range-bearing of world point ``p`` from robot ``r``: (y, Y_r (2x3), Y_p (2x2))."""
    pr, PR_r, PR_p = to_frame(r, p)
    y, Y_pr = scan(pr)
    return y, Y_pr @ PR_r, Y_pr @ PR_p


def inv_observe(r, y):
    """World point seen at range-bearing ``y`` from robot ``r``: (p, P_r (2x3), P_y (2x2))."""
    p_r, PR_y = inv_scan(y)
    p, P_r, P_pr = from_frame(r, p_r)
    return p, P_r, P_pr @ PR_y


def move(r, u, n):
    """Odometry motion ``u = [dx, da]`` with perturbation ``n``: (ro, RO_r (3x3), RO_n (3x2))."""
    a = r[2]
    dx = u[0] + n[0]
    da = u[1] + n[1]
    ao = _wrap(a + da)
    dp = np.array([dx, 0.0])
    to, TO_r, TO_dp = from_frame(r, dp)
    AO_a, AO_da = 1.0, 1.0
    RO_r = np.vstack([TO_r, [0.0, 0.0, AO_a]])
    RO_n = np.vstack([np.column_stack([TO_dp[:, 0], np.zeros(2)]), [0.0, AO_da]])
    return np.concatenate([to, [ao]]), RO_r, RO_n


def run_ekf(pose0, controls, z, mask, Q, S, *, gate=9.0, init="one", joseph=True, truth=None):
    """One EKF-SLAM run over T steps with N landmarks (row k of ``z[t]`` is landmark k).

    Args:
        pose0: (3,) initial pose (known exactly: zero initial covariance).
        controls: (T, 2) odometry [dx, da].
        z: (T, N, 2) range-bearing; mask: (T, N) observed.
        Q: (2, 2) control covariance; S: (2, 2) measurement covariance.

    Returns:
        dict with x (3+2N,), P, mapped (N,), nis (T,), n_assoc (T,), n_new (T,), nees (T,).
    """
    T, N = mask.shape
    n = 3 + 2 * N
    x = np.zeros(n)
    x[:3] = pose0
    P = np.zeros((n, n))
    mapped = np.zeros(N, bool)
    r = np.arange(3)
    out = {k: np.zeros(T) for k in ("nis", "n_assoc", "n_new", "nees")}
    for t in range(T):
        # prediction: robot motion
        x[r], R_r, R_n = move(x[r], controls[t], np.zeros(2))
        P[:3, 3:] = R_r @ P[:3, 3:]
        P[3:, :3] = P[:3, 3:].T
        Prr = R_r @ P[:3, :3] @ R_r.T + R_n @ Q @ R_n.T
        P[:3, :3] = 0.5 * (Prr + Prr.T)
        # correction: known landmarks, one after the other
        for k in np.flatnonzero(mask[t] & mapped):
            i = 3 + 2 * k
            rl = np.array([0, 1, 2, i, i + 1])
            e, E_r, E_l = observe(x[:3], x[i : i + 2])
            E_rl = np.hstack([E_r, E_l])
            HP = E_rl @ P[rl, :]  # (2, n)
            E = HP[:, rl] @ E_rl.T
            Z = S + E
            Z = 0.5 * (Z + Z.T)
            v = z[t, k] - e
            v[1] = _wrap(v[1])
            Zi = np.linalg.inv(Z)
            d2 = v @ Zi @ v
            if d2 < gate:
                K = HP.T @ Zi
                x += K @ v
                if joseph:
                    KHP = K @ HP
                    P = P - KHP - KHP.T + K @ Z @ K.T
                else:
                    P = P - K @ Z @ K.T
                out["nis"][t] += d2
                out["n_assoc"][t] += 1
        # landmark initialisation
        new = np.flatnonzero(mask[t] & ~mapped)
        if init == "one":
            new = new[:1]
        for k in new:
            i = 3 + 2 * k
            p, L_r, L_y = inv_observe(x[:3], z[t, k])
            x[i : i + 2] = p
            row = L_r @ P[:3, :]
            Pll = L_r @ P[:3, :3] @ L_r.T + L_y @ S @ L_y.T
            P[i : i + 2, :] = row
            P[:, i : i + 2] = row.T
            P[i : i + 2, i : i + 2] = 0.5 * (Pll + Pll.T)
            mapped[k] = True
            out["n_new"][t] += 1
        if truth is not None:
            e = x[:3] - truth[t]
            e[2] = _wrap(e[2])
            try:  # the pose covariance is singular at the first step (rank-2 odometry noise)
                L = np.linalg.cholesky(P[:3, :3])
                y = np.linalg.solve(L, e)
                out["nees"][t] = y @ y
            except np.linalg.LinAlgError:
                out["nees"][t] = np.nan
    out.update(x=x, P=P, mapped=mapped)
    return out
