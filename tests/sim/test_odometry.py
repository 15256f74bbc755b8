"""Simulated wheel odometry from reference poses (the corrected logs' protocol)."""

from __future__ import annotations

import numpy as np
import pytest

from jaxslam.errors import ConfigError
from jaxslam.sim.odometry import OdometryNoise, noisy_odometry


def _increments(p):
    """Robot-frame increments between consecutive poses (a NumPy reference, written apart)."""
    out = []
    for a, b in zip(p[:-1], p[1:], strict=True):
        c, s = np.cos(a[2]), np.sin(a[2])
        d = b[:2] - a[:2]
        out.append(
            [c * d[0] + s * d[1], -s * d[0] + c * d[1], np.angle(np.exp(1j * (b[2] - a[2])))]
        )
    return np.array(out)


def _arc(n=2001, d=0.25, a=0.1):
    """A constant-curvature path: each step d metres forward, then a turn of a radians."""
    p = np.zeros((n, 3))
    p[0] = [1.0, -2.0, 3.0]
    for k in range(n - 1):
        x, y, t = p[k]
        p[k + 1] = [x + d * np.cos(t), y + d * np.sin(t), np.angle(np.exp(1j * (t + a)))]
    return p


def test_zero_noise_is_the_reference():
    p = _arc(300)
    out = noisy_odometry(p, OdometryNoise(0.0, 0.0, 0.0), seed=3)
    np.testing.assert_allclose(out, p, atol=1e-9)


def test_increment_errors_have_the_stated_spread_and_are_independent():
    d, a = 0.25, 0.1
    p = _arc(4001, d, a)
    noise = OdometryNoise(slip_sigma=0.04, turn_sigma=0.03, drift_sigma=0.01)
    out = noisy_odometry(p, noise, seed=11)
    err = _increments(out) - _increments(p)
    err[:, 2] = np.angle(np.exp(1j * err[:, 2]))
    expected = np.array(
        [
            noise.slip_sigma * np.sqrt(d),
            noise.slip_sigma * np.sqrt(d),
            np.sqrt(noise.turn_sigma**2 * a + noise.drift_sigma**2 * d),
        ]
    )
    z = err / expected
    # 4,000 samples: the standard deviation of a sample std is ~1.1 %
    np.testing.assert_allclose(z.std(0), 1.0, atol=0.05)
    np.testing.assert_allclose(z.mean(0), 0.0, atol=0.06)
    for k in range(3):  # no correlation between consecutive increments, nor across axes
        assert abs(np.corrcoef(z[:-1, k], z[1:, k])[0, 1]) < 0.06
    assert abs(np.corrcoef(z[:, 0], z[:, 2])[0, 1]) < 0.06
    # and the integrated pose drifts (a random walk), unlike the increments
    assert np.hypot(*(out[-1, :2] - p[-1, :2])) > 0.5


def test_seeded_and_validated():
    p = _arc(50)
    np.testing.assert_array_equal(noisy_odometry(p, seed=1), noisy_odometry(p, seed=1))
    assert not np.allclose(noisy_odometry(p, seed=1), noisy_odometry(p, seed=2))
    with pytest.raises(ConfigError, match="sigmas"):
        OdometryNoise(slip_sigma=-0.1)
    with pytest.raises(ConfigError, match=r"\(S, 3\)"):
        noisy_odometry(p[:, :2])
    bad = p.copy()
    bad[4, 1] = np.nan
    with pytest.raises(ConfigError, match="non-finite"):
        noisy_odometry(bad)
