"""EKF-SLAM Monte Carlo in NumPy with the runs batched along a leading axis.

The anchor a NumPy user would write for a Monte Carlo instead of looping over runs: the same
course algorithm as :mod:`benchmarks.baselines.ekf_numpy` (odometry prediction, sequential gated
updates in landmark order, each relinearised at the current mean, then initialisation), but every
array carries a leading runs axis ``R`` and each operation acts on all runs at once (broadcasting
and stacked ``matmul``). Gating is a mask: a rejected update gets a zero gain, so no run leaves the
batch. The covariance update is the rank-2 one: ``P + (HP)^T C (HP)`` with the 2x2 core
``C = A Z A - 2 A`` (Joseph form, expanded exactly; ``A = Z^-1`` if accepted else 0) or
``C = -A Z A`` (classic), added in place by one stacked ``matmul`` (measured 3-4x faster here than
the same update as broadcast outer products ``s_0 s_0^T + s_1 s_1^T``, and than ``einsum``).

Written independently of jaxslam's kernels (course Jacobians written out by hand), so that the
equality test compares two implementations.
"""

from __future__ import annotations

import numpy as np

__all__ = ["run_ekf_batched", "run_ekf_batched_chunks"]


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _observe(r, p):
    """Range-bearing of world points ``p`` (R, 2) from robots ``r`` (R, 3): e (R, 2), H (R, 2, 5)."""
    c, s = np.cos(r[:, 2]), np.sin(r[:, 2])
    dx, dy = p[:, 0] - r[:, 0], p[:, 1] - r[:, 1]
    px, py = c * dx + s * dy, -s * dx + c * dy  # to_frame
    d2 = px * px + py * py
    d = np.sqrt(d2)
    e = np.stack([d, np.arctan2(py, px)], axis=1)
    # Y_p = d(range, bearing)/d(p in robot frame); PF_f, PF_p from to_frame; H = Y_p [PF_f, PF_p]
    Y = np.empty((r.shape[0], 2, 2))
    Y[:, 0, 0], Y[:, 0, 1] = px / d, py / d
    Y[:, 1, 0], Y[:, 1, 1] = -py / d2, px / d2
    F = np.empty((r.shape[0], 2, 5))
    F[:, 0, 0], F[:, 0, 1], F[:, 0, 2] = -c, -s, c * dy - s * dx
    F[:, 1, 0], F[:, 1, 1], F[:, 1, 2] = s, -c, -c * dx - s * dy
    F[:, 0, 3], F[:, 0, 4] = c, s
    F[:, 1, 3], F[:, 1, 4] = -s, c
    return e, Y @ F


def _inv_observe(r, y):
    """World point seen at range-bearing ``y`` (R, 2) from ``r`` (R, 3): p (R, 2), L_r (R, 2, 3), L_y (R, 2, 2)."""
    c, s = np.cos(r[:, 2]), np.sin(r[:, 2])
    d, b = y[:, 0], y[:, 1]
    cb, sb = np.cos(b), np.sin(b)
    px, py = d * cb, d * sb  # inv_scan
    p = np.stack([r[:, 0] + c * px - s * py, r[:, 1] + s * px + c * py], axis=1)
    R_ = r.shape[0]
    L_r = np.zeros((R_, 2, 3))
    L_r[:, 0, 0] = 1.0
    L_r[:, 1, 1] = 1.0
    L_r[:, 0, 2] = -py * c - px * s
    L_r[:, 1, 2] = px * c - py * s
    Rot = np.empty((R_, 2, 2))
    Rot[:, 0, 0], Rot[:, 0, 1], Rot[:, 1, 0], Rot[:, 1, 1] = c, -s, s, c
    P_y = np.empty((R_, 2, 2))
    P_y[:, 0, 0], P_y[:, 0, 1], P_y[:, 1, 0], P_y[:, 1, 1] = cb, -d * sb, sb, d * cb
    return p, L_r, Rot @ P_y


def run_ekf_batched(
    pose0, controls, z, mask, Q, S, *, gate=9.0, init="one", joseph=True, truth=None
):
    """R EKF-SLAM runs of T steps with N landmarks at once (row k of ``z[:, t]`` is landmark k).

    Args:
        pose0: (3,) initial pose, the same for every run (known exactly: zero initial covariance).
        controls: (R, T, 2) odometry [dx, da]; z: (R, T, N, 2) range-bearing; mask: (R, T, N).
        Q: (2, 2) control covariance; S: (2, 2) measurement covariance.
        truth: optional (R, T, 3) true poses, for the robot NEES per step.

    Returns:
        dict with x (R, n), P (R, n, n), mapped (R, N), and nis, n_assoc, n_new, nees (R, T).
    """
    controls, z, mask = np.asarray(controls, float), np.asarray(z, float), np.asarray(mask, bool)
    R_, T, N = mask.shape
    n = 3 + 2 * N
    x = np.zeros((R_, n))
    x[:, :3] = pose0
    P = np.zeros((R_, n, n))
    mapped = np.zeros((R_, N), bool)
    out = {k: np.zeros((R_, T)) for k in ("nis", "n_assoc", "n_new", "nees")}
    runs = np.arange(R_)
    zero2 = np.zeros((R_, 2, 2))
    for t in range(T):
        # prediction: odometry motion, robot rows/columns of P
        a = x[:, 2]
        c, s = np.cos(a), np.sin(a)
        dx, da = controls[:, t, 0], controls[:, t, 1]
        F = np.zeros((R_, 3, 3))
        F[:, 0, 0] = F[:, 1, 1] = F[:, 2, 2] = 1.0
        F[:, 0, 2], F[:, 1, 2] = -dx * s, dx * c
        G = np.zeros((R_, 3, 2))
        G[:, 0, 0], G[:, 1, 0], G[:, 2, 1] = c, s, 1.0
        x[:, 0] += dx * c
        x[:, 1] += dx * s
        x[:, 2] = _wrap(a + da)
        P[:, :3, 3:] = F @ P[:, :3, 3:]
        P[:, 3:, :3] = P[:, :3, 3:].transpose(0, 2, 1)
        Prr = F @ P[:, :3, :3] @ F.transpose(0, 2, 1) + G @ Q @ G.transpose(0, 2, 1)
        P[:, :3, :3] = 0.5 * (Prr + Prr.transpose(0, 2, 1))
        # correction: mapped landmarks in row order, every run at once
        for k in range(N):
            ok = mask[:, t, k] & mapped[:, k]
            if not ok.any():
                continue
            i = 3 + 2 * k
            rl = [0, 1, 2, i, i + 1]
            e, H = _observe(x[:, :3], x[:, i : i + 2])
            HP = H @ P[:, rl, :]  # (R, 2, n): H touches 5 rows of P
            Z = S + HP[:, :, rl] @ H.transpose(0, 2, 1)
            Z = 0.5 * (Z + Z.transpose(0, 2, 1))
            v = z[:, t, k] - e
            v[:, 1] = _wrap(v[:, 1])
            det = Z[:, 0, 0] * Z[:, 1, 1] - Z[:, 0, 1] * Z[:, 1, 0]
            Zi = np.empty_like(Z)
            Zi[:, 0, 0], Zi[:, 1, 1] = Z[:, 1, 1] / det, Z[:, 0, 0] / det
            Zi[:, 0, 1], Zi[:, 1, 0] = -Z[:, 0, 1] / det, -Z[:, 1, 0] / det
            d2 = np.einsum("ri,rij,rj->r", v, Zi, v)
            acc = ok & (d2 < gate)
            A = np.where(acc[:, None, None], Zi, zero2)
            AZA = A @ Z @ A
            C = AZA - 2.0 * A if joseph else -AZA
            x += np.einsum("ri,rij,rjn->rn", v, A, HP)
            P += HP.transpose(0, 2, 1) @ (C @ HP)  # in place: one pass over the covariances
            out["nis"][:, t] += np.where(acc, d2, 0.0)
            out["n_assoc"][:, t] += acc
        # landmark initialisation: per landmark slot, in all runs where it is new
        cand = mask[:, t] & ~mapped
        if init == "one":
            cand &= np.cumsum(cand, axis=1) == 1
        for k in np.flatnonzero(cand.any(axis=0)):
            rs = runs[cand[:, k]]
            i = 3 + 2 * k
            p, L_r, L_y = _inv_observe(x[rs, :3], z[rs, t, k])
            x[rs, i : i + 2] = p
            row = L_r @ P[rs, :3, :]  # (r, 2, n)
            Pll = L_r @ P[rs, :3, :3] @ L_r.transpose(0, 2, 1) + L_y @ S @ L_y.transpose(0, 2, 1)
            P[rs, i : i + 2, :] = row
            P[rs, :, i : i + 2] = row.transpose(0, 2, 1)
            P[rs, i : i + 2, i : i + 2] = 0.5 * (Pll + Pll.transpose(0, 2, 1))
            mapped[rs, k] = True
            out["n_new"][rs, t] += 1
        if truth is not None:
            e = x[:, :3] - truth[:, t]
            e[:, 2] = _wrap(e[:, 2])
            out["nees"][:, t] = _nees(P[:, :3, :3], e)
    out.update(x=x, P=P, mapped=mapped)
    return out


def _nees(Prr, e):
    try:
        L = np.linalg.cholesky(Prr)
    except np.linalg.LinAlgError:  # some pose covariance singular (the first step): run by run
        res = np.full(e.shape[0], np.nan)
        for r in range(e.shape[0]):
            try:
                y = np.linalg.solve(np.linalg.cholesky(Prr[r]), e[r])
                res[r] = y @ y
            except np.linalg.LinAlgError:
                pass
        return res
    y = np.linalg.solve(L, e[:, :, None])[:, :, 0]
    return np.sum(y * y, axis=1)


def run_ekf_batched_chunks(pose0, controls, z, mask, Q, S, *, batch_size=32, **kw):
    """:func:`run_ekf_batched` over chunks of ``batch_size`` runs (the batch that keeps the
    covariances in cache); returns the concatenated per-run arrays."""
    R_ = mask.shape[0]
    truth = kw.pop("truth", None)
    outs = [
        run_ekf_batched(
            pose0,
            controls[a : a + batch_size],
            z[a : a + batch_size],
            mask[a : a + batch_size],
            Q,
            S,
            truth=None if truth is None else truth[a : a + batch_size],
            **kw,
        )
        for a in range(0, R_, batch_size)
    ]
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
