"""Gaussian pieces shared by the estimators (EKF-SLAM, GM-PHD, ...).

All functions are pure, jit/vmap/grad-safe and follow the dtype of their inputs.
"""

from jaxslam.filters.gaussian import (
    chi2_gate,
    gaussian_logpdf,
    joseph_update,
    kalman_gain,
    mahalanobis2,
    symmetrize,
)

__all__ = [
    "chi2_gate",
    "gaussian_logpdf",
    "joseph_update",
    "kalman_gain",
    "mahalanobis2",
    "symmetrize",
]
