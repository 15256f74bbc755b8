"""EKF-SLAM on the real datasets: UTIAS MRCLAM (known association, unicycle odometry) and
Victoria Park (unknown association, Ackermann car model), with their accuracy figures.

Host-side orchestration: loading (``jaxslam.io``), a chunked ``lax.scan`` run of the jitted filter
(so that a progress bar can follow long runs; the chunks carry the state, results are identical
to one scan), and metrics against Vicon / GPS.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.ekf.filter import Measurements, run
from jaxslam.ekf.models import AckermannGeometry, ackermann_motion, unicycle_motion
from jaxslam.ekf.state import EkfConfig, EkfParams, EkfState, init_state

__all__ = [
    "run_chunked",
    "dead_reckoning",
    "ate_rmse",
    "align_2d",
    "UtiasResult",
    "run_utias",
    "VictoriaResult",
    "run_victoria",
    "UTIAS_NOISE",
    "VICTORIA_NOISE",
]

#: Default noise standard deviations for UTIAS: q on (v [m/s], omega [rad/s]) per 50 Hz step,
#: s on (range [m], bearing [rad]). Chosen on robot 1 from a small grid (see the closing notes).
UTIAS_NOISE = ((0.2, 0.4), (0.2, 0.1))
#: Victoria Park: q on (speed [m/s], steering [rad]), s on (range [m], bearing [rad]).
VICTORIA_NOISE = ((0.5, 0.05), (0.5, 0.03))


def run_chunked(
    state: EkfState,
    controls: np.ndarray,
    meas: Measurements,
    params: EkfParams,
    config: EkfConfig,
    truth: np.ndarray | None = None,
    *,
    chunk: int = 5000,
    callback: Callable[[int, int], None] | None = None,
):
    """:func:`~jaxslam.ekf.filter.run` over consecutive chunks of ``chunk`` steps.

    The last chunk is padded with idle steps (zero speed, ``dt = 0``, no measurement) for the
    motion models that take a ``dt`` (they then leave the state unchanged), so one compilation
    serves the whole run; for the "odometry" model the remainder is its own compilation.
    The chunk program is compiled ahead of the first chunk, so that a progress bar can show the
    compilation as its own step: ``callback(steps_done, steps_total)`` is called once when it is
    compiled (``steps_done = 0``) and after each chunk.

    Returns:
        (final state, StepInfo stacked over the real steps as NumPy arrays).
    """
    T = controls.shape[0]
    infos = []
    pad_ok = config.motion in ("unicycle", "ackermann")
    compiled = {}  # chunk length -> AOT-compiled run (one entry unless the remainder is unpadded)
    for start in range(0, T, chunk):
        stop = min(start + chunk, T)
        sl = slice(start, stop)
        c, z, ids, m = controls[sl], meas.z[sl], meas.ids[sl], meas.mask[sl]
        tr = None if truth is None else truth[sl]
        n = stop - start
        if pad_ok and n < chunk and T > chunk:
            pad = chunk - n
            c = np.concatenate([c, np.zeros((pad,) + c.shape[1:], c.dtype)])
            z = np.concatenate([z, np.zeros((pad,) + z.shape[1:], z.dtype)])
            ids = np.concatenate([ids, np.full((pad,) + ids.shape[1:], -1, ids.dtype)])
            m = np.concatenate([m, np.zeros((pad,) + m.shape[1:], bool)])
            if tr is not None:
                tr = np.concatenate([tr, np.repeat(tr[-1:], pad, axis=0)])
        args = (
            state,
            jnp.asarray(c),
            Measurements(jnp.asarray(z), jnp.asarray(ids), jnp.asarray(m)),
            params,
        )
        tr = None if tr is None else jnp.asarray(tr)
        if len(c) not in compiled:
            compiled[len(c)] = run.lower(*args, config=config, truth=tr).compile()
            if start == 0 and callback is not None:
                callback(0, T)
        state, info = compiled[len(c)](*args, truth=tr)
        infos.append(jax.tree.map(lambda a, n=n: np.asarray(a)[:n], info))
        if callback is not None:
            callback(stop, T)
    info = jax.tree.map(lambda *a: np.concatenate(a), *infos)
    return state, info


@jax.jit
def _dead_reckoning(controls, pose0):
    def body(p, u):
        p = unicycle_motion(p, u, jnp.zeros(2, p.dtype))
        return p, p

    return jax.lax.scan(body, pose0, controls)[1]


def dead_reckoning(controls: np.ndarray, pose0: np.ndarray) -> np.ndarray:
    """Odometry-only trajectory (unicycle model, no correction): the baseline the filter must beat."""
    return np.asarray(_dead_reckoning(jnp.asarray(controls), jnp.asarray(pose0)))


def align_2d(est: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid 2D alignment (Kabsch/Umeyama without scale) of ``est`` (N,2) onto ``ref`` (N,2).

    Returns (R (2,2), t (2,)) with ``ref ~ est @ R.T + t``.
    """
    mu_e, mu_r = est.mean(0), ref.mean(0)
    U, _, Vt = np.linalg.svd((est - mu_e).T @ (ref - mu_r))
    D = np.diag([1.0, np.sign(np.linalg.det(U @ Vt))])
    R = (U @ D @ Vt).T
    return R, mu_r - mu_e @ R.T


def ate_rmse(est: np.ndarray, ref: np.ndarray, align: bool = False) -> float:
    """Absolute trajectory error (RMSE of positions, metres), optionally after rigid alignment."""
    est, ref = np.asarray(est)[:, :2], np.asarray(ref)[:, :2]
    if align:
        R, t = align_2d(est, ref)
        est = est @ R.T + t
    return float(np.sqrt(np.mean(np.sum((est - ref) ** 2, axis=-1))))


def _assigned_rmse(est: np.ndarray, ref: np.ndarray) -> float:
    """RMSE of ``est`` (N,2) against ``ref`` (M,2) under the optimal one-to-one assignment."""
    from scipy.optimize import linear_sum_assignment

    cost = np.sum((est[:, None, :] - ref[None, :, :]) ** 2, axis=-1)
    r, c = linear_sum_assignment(cost)
    return float(np.sqrt(cost[r, c].mean()))


@dataclass(frozen=True)
class UtiasResult:
    """EKF-SLAM on one UTIAS robot. Positions in the Vicon world frame (the start pose is known).

    Attributes:
        ate_m: ATE of the filter against Vicon (world frame, no alignment).
        ate_aligned_m: the same after a rigid 2D alignment.
        odometry_ate_m: ATE of dead reckoning with the same odometry (world frame).
        landmark_rmse_m: RMSE of the mapped landmarks against ``Landmark_Groundtruth.dat``, each
            landmark compared with the ground truth of its own barcode.
        landmark_rmse_assigned_m: the same under the optimal one-to-one assignment of estimated to
            true landmarks. In the shared copy of dataset 1 the measurements of subjects 11 and 17
            fit each other's Vicon position (robot 1: 545 of 546 and 230 of 230 measurements), so
            the labelled figure is dominated by that swap; both are reported.
        landmark_rmse_aligned_m: assigned RMSE after moving the map by the rigid transform that
            aligns the estimated trajectory with Vicon (removes a common drift of the map frame).
        The remaining fields hold the trajectories and maps for plotting.
    """

    robot: int
    steps: int
    landmarks: int
    ate_m: float
    ate_aligned_m: float
    odometry_ate_m: float
    landmark_rmse_m: float
    landmark_rmse_assigned_m: float
    landmark_rmse_aligned_m: float
    n_assoc: int
    n_rejected: int
    estimate: np.ndarray
    odometry: np.ndarray
    truth: np.ndarray
    landmark_estimates: np.ndarray
    landmark_ids: np.ndarray
    landmark_truth: np.ndarray
    final_state: EkfState


def run_utias(
    folder,
    robot: int = 1,
    *,
    q=UTIAS_NOISE[0],
    s=UTIAS_NOISE[1],
    decimate: int = 1,
    t_end: float | None = None,
    gate: float = 9.0,
    callback: Callable[[int], None] | None = None,
    chunk: int = 25000,
    linearization: str = "standard",
) -> UtiasResult:
    """Known-association EKF-SLAM on UTIAS MRCLAM robot ``robot`` (barcodes name landmarks);
    ``linearization`` as :class:`~jaxslam.ekf.EkfConfig` (``"fej"``: first-estimates Jacobians)."""
    from jaxslam.io.utias import load_utias, utias_sequence

    data = load_utias(folder, robot=robot)
    seq = utias_sequence(data, max_obs=8, decimate=decimate, t_end=t_end)
    L = data.landmarks.shape[0]
    config = EkfConfig(capacity=L, motion="unicycle", association="known", init="all", gate=gate, sparse_steps=True,
                       linearization=linearization)  # fmt: skip
    params = EkfParams.from_std(q, s)
    st0 = init_state(jnp.asarray(seq.initial_pose), L)
    st, info = run_chunked(
        st0,
        seq.controls,
        Measurements(seq.z, seq.ids.astype(np.int32), seq.mask),
        params,
        config,
        seq.truth,
        chunk=chunk,
        callback=callback,
    )
    odo = dead_reckoning(seq.controls, seq.initial_pose)
    mask = np.asarray(st.mask)
    ids = np.asarray(st.ids)[mask]
    lm = np.asarray(st.x[3:]).reshape(L, 2)[mask]
    lm_rmse = (
        float(np.sqrt(np.mean(np.sum((lm - data.landmarks[ids]) ** 2, -1))))
        if mask.any()
        else float("nan")
    )
    lm_rmse_assigned = _assigned_rmse(lm, data.landmarks) if mask.any() else float("nan")
    R, t = align_2d(np.asarray(info.pose)[:, :2], seq.truth[:, :2])
    lm_rmse_aligned = _assigned_rmse(lm @ R.T + t, data.landmarks) if mask.any() else float("nan")
    return UtiasResult(
        robot=robot,
        steps=int(seq.controls.shape[0]),
        landmarks=int(mask.sum()),
        ate_m=ate_rmse(info.pose, seq.truth),
        ate_aligned_m=ate_rmse(info.pose, seq.truth, align=True),
        odometry_ate_m=ate_rmse(odo, seq.truth),
        landmark_rmse_m=lm_rmse,
        landmark_rmse_assigned_m=lm_rmse_assigned,
        landmark_rmse_aligned_m=lm_rmse_aligned,
        n_assoc=int(info.n_assoc.sum()),
        n_rejected=int(info.n_rejected.sum()),
        estimate=np.asarray(info.pose),
        odometry=odo,
        truth=np.asarray(seq.truth),
        landmark_estimates=lm,
        landmark_ids=ids,
        landmark_truth=np.asarray(data.landmarks),
        final_state=st,
    )


@dataclass(frozen=True)
class VictoriaResult:
    """EKF-SLAM on Victoria Park (unknown association).

    Attributes:
        rmse_gps_m: RMSE of the laser trajectory against the GPS fixes after rigid alignment
            (the filter's frame starts at the origin; GPS is a rough reference with drop-outs).
        odometry_rmse_gps_m: the same for dead reckoning with the car model.
        landmarks: landmarks in the final map; overflow: new landmarks refused by capacity;
            removed: tentative landmarks removed (``tentative_steps``).
        estimate_aligned, odometry_aligned, landmarks_aligned: (N, 2) positions moved into the GPS
            frame by the alignments that the two RMSE figures use.
    """

    steps: int
    landmarks: int
    overflow: int
    n_assoc: int
    n_rejected: int
    rmse_gps_m: float
    odometry_rmse_gps_m: float
    duration_s: float
    estimate: np.ndarray
    odometry: np.ndarray
    times: np.ndarray
    gps: np.ndarray
    landmark_estimates: np.ndarray
    final_state: EkfState
    estimate_aligned: np.ndarray
    odometry_aligned: np.ndarray
    landmarks_aligned: np.ndarray
    removed: int = 0


def _interp_xy(times, xy, t):
    return np.stack([np.interp(t, times, xy[:, 0]), np.interp(t, times, xy[:, 1])], axis=-1)


def run_victoria(
    folder,
    *,
    q=VICTORIA_NOISE[0],
    s=VICTORIA_NOISE[1],
    capacity: int = 400,
    max_range: float = 30.0,
    t_end: float | None = None,
    gate: float = 9.0,
    new_landmark_threshold: float = 30.0,
    callback: Callable[[int], None] | None = None,
    chunk: int = 5000,
    linearization: str = "standard",
    tentative_steps: int = 0,
    min_sightings: int = 2,
) -> VictoriaResult:
    """Unknown-association (gated nearest neighbour) EKF-SLAM on the Victoria Park tree detections;
    ``linearization``, ``tentative_steps`` and ``min_sightings`` as :class:`~jaxslam.ekf.EkfConfig`
    (landmark management: a detection not seen again is removed and its slot reused)."""
    from jaxslam.io.victoria import load_victoria, victoria_sequence

    data = load_victoria(folder)
    seq = victoria_sequence(data, max_obs=14, max_range=max_range, t_end=t_end)
    car = seq.car
    geom = AckermannGeometry(L=car.L, H=car.H, a=car.laser_forward, b=car.laser_left)
    config = EkfConfig(
        capacity=capacity,
        motion="ackermann",
        association="nn",
        init="all",
        gate=gate,
        new_landmark_threshold=new_landmark_threshold,
        sparse_steps=True,
        geometry=geom,
        linearization=linearization,
        tentative_steps=tentative_steps,
        min_sightings=min_sightings,
    )
    params = EkfParams.from_std(q, s)
    st0 = init_state(jnp.zeros(3), capacity)
    ids = np.full(seq.mask.shape, -1, np.int32)
    st, info = run_chunked(
        st0,
        seq.controls,
        Measurements(seq.z, ids, seq.mask),
        params,
        config,
        chunk=chunk,
        callback=callback,
    )
    odo = np.asarray(_car_dead_reckoning(jnp.asarray(seq.controls), geom))
    gps = np.asarray(seq.gps)
    est = np.asarray(info.pose)
    est_at_gps = _interp_xy(seq.times, est, gps[:, 0])
    odo_at_gps = _interp_xy(seq.times, odo, gps[:, 0])
    R_e, t_e = align_2d(est_at_gps, gps[:, 1:3])
    R_o, t_o = align_2d(odo_at_gps, gps[:, 1:3])
    mask = np.asarray(st.mask)
    lms = np.asarray(st.x[3:]).reshape(capacity, 2)[mask]
    return VictoriaResult(
        steps=int(seq.controls.shape[0]),
        landmarks=int(mask.sum()),
        overflow=int(info.n_overflow.sum()),
        removed=int(info.n_removed.sum()),
        n_assoc=int(info.n_assoc.sum()),
        n_rejected=int(info.n_rejected.sum()),
        rmse_gps_m=ate_rmse(est_at_gps @ R_e.T + t_e, gps[:, 1:3]),
        odometry_rmse_gps_m=ate_rmse(odo_at_gps @ R_o.T + t_o, gps[:, 1:3]),
        duration_s=float(seq.times[-1] - seq.times[0]),
        estimate=est,
        odometry=odo,
        times=np.asarray(seq.times),
        gps=gps,
        landmark_estimates=lms,
        final_state=st,
        estimate_aligned=est[:, :2] @ R_e.T + t_e,
        odometry_aligned=odo[:, :2] @ R_o.T + t_o,
        landmarks_aligned=lms @ R_e.T + t_e,
    )


@functools.partial(jax.jit, static_argnames=("geom",))
def _car_dead_reckoning(controls, geom: AckermannGeometry):
    """Car-model dead reckoning from the origin (jitted once per geometry)."""

    def body(p, u):
        p = ackermann_motion(p, u, jnp.zeros(2, p.dtype), geom)
        return p, p

    return jax.lax.scan(body, jnp.zeros(3, controls.dtype), controls)[1]
