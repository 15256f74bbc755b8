"""Plain NumPy point-target GM-PHD filter (Vo & Ma 2006, Tables I-III), loops and lists.

An independent reference for ``jaxslam.tracking.gmphd``: same equations, written the obvious way
(float64, Python loops, variable-size lists). Kalman covariance in Joseph form, pruning by
``w > T``, merging heaviest-first with ``(m_i - m_j)^T P_i^-1 (m_i - m_j) <= U``, then the J_max
heaviest components.
"""

from __future__ import annotations

import numpy as np

__all__ = ["NumpyGMPHD"]


def _gauss(v, S):
    d = v.shape[0]
    Si = np.linalg.inv(S)
    return np.exp(-0.5 * v @ Si @ v) / np.sqrt((2 * np.pi) ** d * np.linalg.det(S))


class NumpyGMPHD:
    """Vo & Ma GM-PHD with a list of (w, m, P) components.

    Args:
        F, Q, H, R: linear-Gaussian model. ps, pd: survival and detection probabilities.
        kappa: clutter intensity (per m^2). births: list of (w, m, P). spawns: list of
            (w, F_s, d_s, Q_s). T, U, Jmax: prune threshold, merge threshold, cap.
    """

    def __init__(self, F, Q, H, R, ps, pd, kappa, births, spawns=(), T=1e-5, U=4.0, Jmax=100):
        self.F, self.Q, self.H, self.R = (np.asarray(a, float) for a in (F, Q, H, R))
        self.ps, self.pd, self.kappa = float(ps), float(pd), float(kappa)
        self.births = [(float(w), np.asarray(m, float), np.asarray(P, float)) for w, m, P in births]
        self.spawns = [
            (float(w), np.asarray(Fs, float), np.asarray(d, float), np.asarray(Qs, float))
            for w, Fs, d, Qs in spawns
        ]
        self.T, self.U, self.Jmax = T, U, Jmax
        self.comps: list[tuple[float, np.ndarray, np.ndarray]] = []

    def predict(self):
        F, Q = self.F, self.Q
        out = [(self.ps * w, F @ m, F @ P @ F.T + Q) for w, m, P in self.comps]
        out += [(w, m.copy(), P.copy()) for w, m, P in self.births]
        for ws, Fs, d, Qs in self.spawns:
            out += [(ws * w, Fs @ m + d, Fs @ P @ Fs.T + Qs) for w, m, P in self.comps]
        return out

    def update(self, pred, Z):
        H, R, pd = self.H, self.R, self.pd
        cand = [(w * (1 - pd), m, P) for w, m, P in pred]
        terms = []
        for w, m, P in pred:
            S = H @ P @ H.T + R
            K = P @ H.T @ np.linalg.inv(S)
            IKH = np.eye(len(m)) - K @ H
            terms.append((w, m, H @ m, S, K, IKH @ P @ IKH.T + K @ R @ K.T))
        for z in Z:
            num = [pd * w * _gauss(z - eta, S) for w, m, eta, S, K, Pu in terms]
            den = self.kappa + sum(num)
            for (_, m, eta, _, K, Pu), q in zip(terms, num, strict=True):
                cand.append((q / den, m + K @ (z - eta), Pu))
        return cand

    def prune_merge(self, cand):
        live = [c for c in cand if c[0] > self.T]
        out = []
        while live:
            j = int(np.argmax([c[0] for c in live]))
            mj = live[j][1]
            L = [c for c in live if (c[1] - mj) @ np.linalg.inv(c[2]) @ (c[1] - mj) <= self.U]
            rest = [c for c in live if (c[1] - mj) @ np.linalg.inv(c[2]) @ (c[1] - mj) > self.U]
            w = sum(c[0] for c in L)
            m = sum(c[0] * c[1] for c in L) / w
            P = sum(c[0] * (c[2] + np.outer(m - c[1], m - c[1])) for c in L) / w
            out.append((w, m, P))
            live = rest
        order = np.argsort(-np.array([c[0] for c in out]), kind="stable")[: self.Jmax]
        return [out[i] for i in order]

    def step(self, Z):
        """One scan with measurements Z (list or (M, d) array); returns the component list."""
        self.comps = self.prune_merge(self.update(self.predict(), np.asarray(Z, float)))
        return self.comps

    def estimates(self, threshold=0.5):
        """Vo & Ma Table III: round(w) copies of each mean with w > threshold."""
        out = []
        for w, m, _ in sorted(self.comps, key=lambda c: -c[0]):
            if w > threshold:
                out += [m] * max(int(np.round(w)), 1)
        return np.array(out).reshape(-1, self.F.shape[0])
