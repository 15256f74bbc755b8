"""EKF-SLAM on real data: UTIAS MRCLAM (Vicon ground truth) and Victoria Park (GPS)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jaxslam.pipelines.ekf_datasets import align_2d, ate_rmse, run_utias, run_victoria


def _rmse_against(r, truth_index):
    return float(
        np.sqrt(np.mean(np.sum((r.landmark_estimates - r.landmark_truth[truth_index]) ** 2, -1)))
    )


# measured: ATE 0.36 / 1.03 m; assigned landmark RMSE 0.281 / 1.566 m (labelled 2.22 / 2.67 m)
@pytest.mark.parametrize("robot, max_ate, max_assigned", [(1, 0.6, 0.4), (2, 1.3, 2.0)])
def test_utias_filter_beats_dead_reckoning(data_file, robot, max_ate, max_assigned):
    folder = data_file("ekf", "utias_mrclam", "MRCLAM_Dataset1")
    r = run_utias(folder, robot)
    assert r.steps == 74999 and r.landmarks == 15
    assert r.ate_m < max_ate
    assert r.odometry_ate_m > 4 * r.ate_m, (r.ate_m, r.odometry_ate_m)
    assert r.ate_aligned_m < 0.3
    assert r.landmark_rmse_aligned_m < 0.4
    # the labelled figure, recomputed from the map; the optimal assignment is exactly the swap of
    # subjects 11 and 17 (landmark indices 5 and 11) that UtiasResult documents
    ids = r.landmark_ids
    assert len(ids) == 15 and r.landmark_rmse_m == pytest.approx(_rmse_against(r, ids), rel=1e-12)
    swapped = np.where(ids == 5, 11, np.where(ids == 11, 5, ids))
    assert r.landmark_rmse_assigned_m == pytest.approx(_rmse_against(r, swapped), rel=1e-12)
    assert r.landmark_rmse_assigned_m < max_assigned
    assert r.landmark_rmse_m > r.landmark_rmse_assigned_m + 1.0  # the swap dominates the label
    assert np.isfinite(r.estimate).all()
    assert r.n_assoc > 0.9 * (r.n_assoc + r.n_rejected)


def test_victoria_park_unknown_association_prefix(data_file):
    """The first 120 s (the whole run is in the CLI and the closing note)."""
    r = run_victoria(data_file("ekf", "victoria_park"), t_end=120.0, capacity=150, chunk=4000)
    assert r.overflow == 0
    assert 20 <= r.landmarks <= 150
    assert np.isfinite(r.estimate).all()
    assert r.rmse_gps_m < 3.0, r.rmse_gps_m
    assert r.rmse_gps_m < r.odometry_rmse_gps_m


def test_align_and_ate_against_a_known_transform():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(50, 2)) * 10
    th = 0.7
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    est = (ref - [3.0, -1.0]) @ R  # est = R^T (ref - t)
    R2, t2 = align_2d(est, ref)
    np.testing.assert_allclose(est @ R2.T + t2, ref, atol=1e-10)
    assert ate_rmse(est, ref, align=True) < 1e-10
    assert ate_rmse(est, ref) > 1.0


def test_chunked_run_equals_one_scan(data_file):
    from jaxslam.ekf import EkfConfig, EkfParams, Measurements, init_state, run
    from jaxslam.io.utias import load_utias, utias_sequence
    from jaxslam.pipelines.ekf_datasets import run_chunked

    d = load_utias(data_file("ekf", "utias_mrclam", "MRCLAM_Dataset1"), 1)
    seq = utias_sequence(d, max_obs=8, t_end=300.0)
    cfg = EkfConfig(
        capacity=15, motion="unicycle", association="known", init="all", sparse_steps=True
    )
    p = EkfParams.from_std((0.2, 0.4), (0.2, 0.1))
    st0 = init_state(seq.initial_pose, 15)
    meas = Measurements(seq.z, seq.ids.astype(np.int32), seq.mask)
    a, ia = run_chunked(st0, seq.controls, meas, p, cfg, chunk=4000)
    b, ib = run(st0, seq.controls, meas, p, cfg)
    np.testing.assert_allclose(np.asarray(a.x), np.asarray(b.x), atol=1e-9)
    np.testing.assert_allclose(ia.pose, np.asarray(ib.pose), atol=1e-9)
    assert jax.numpy.asarray(a.x).shape == (33,)
