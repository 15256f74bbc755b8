"""Multi-target tracking scenarios: true tracks, detections, extended returns, clutter, a 2D laser.

Every simulator is a pure function of a PRNG key with static shapes, so a Monte Carlo is
``jax.vmap(simulate)(keys)``. Measurement sets are padded to a fixed capacity with a mask;
measurements over capacity are counted in ``n_dropped``, not silently lost.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam._types import Array, Bool, Float, Int, Key
from jaxslam.errors import ConfigError
from jaxslam.sim.laser import ray_discs
from jaxslam.tracking.gmphd import PHDParams, cv_model

__all__ = [
    "Scenario",
    "MeasurementConfig",
    "vo_ma_truth",
    "simulate_measurements",
    "LaserConfig",
    "laser_truth",
    "laser_params",
    "simulate_laser",
    "VO_MA_REGION",
]

VO_MA_REGION = (-1000.0, 1000.0, -1000.0, 1000.0)


class Scenario(NamedTuple):
    """A simulated run.

    Attributes:
        truth: (T, N, 4) true states [px, py, vx, vy] (m, m/s); truth_mask: (T, N) alive targets.
        Z: (T, M, 2) measurements (m); Zmask: (T, M) real ones.
        source: (T, M) index of the target that produced each measurement, -1 for clutter.
        n_dropped: (T,) measurements that did not fit in M (or in the per-target capacity).
    """

    truth: Float[Array, "T N 4"]
    truth_mask: Bool[Array, "T N"]
    Z: Float[Array, "T M 2"]
    Zmask: Bool[Array, "T M"]
    source: Int[Array, "T M"]
    n_dropped: Int[Array, " T"]


@dataclass(frozen=True)
class MeasurementConfig:
    """Static shape of a simulated measurement set.

    Attributes:
        max_measurements: M, capacity per scan.
        region: (xmin, xmax, ymin, ymax) of the uniform clutter (m).
        extended: True: each detected target gives Poisson(meas_rate) returns; False: one.
        max_per_target: capacity of returns per target per scan (extended only).
    """

    max_measurements: int = 80
    region: tuple[float, float, float, float] = VO_MA_REGION
    extended: bool = False
    max_per_target: int = 24

    def __post_init__(self):
        if self.max_measurements < 1 or self.max_per_target < 1:
            raise ConfigError("max_measurements and max_per_target must be >= 1")
        x0, x1, y0, y1 = self.region
        if not (x1 > x0 and y1 > y0):
            raise ConfigError(f"region must have xmax > xmin and ymax > ymin, got {self.region}")


def vo_ma_truth(
    n_steps: int = 100, dtype=jnp.float32
) -> tuple[Float[Array, "T 3 4"], Bool[Array, "T 3"]]:
    """True tracks of the Vo & Ma (2006) style example (deterministic, T = 1 s).

    Target 1 starts at (250, 250) m and target 2 at (-250, -250) m at k = 1; they cross at
    k = 56. Target 3 is spawned from target 1 at k = 66. All live to the end.

    Returns:
        (truth (T, 3, 4), alive mask (T, 3)); row t is scan k = t + 1.
    """
    k = jnp.arange(n_steps, dtype=dtype)  # k - 1
    a, b = 2.5, 2.5 + 500.0 / 55.0
    t1 = jnp.stack([250 + a * k, 250 - b * k, jnp.full_like(k, a), jnp.full_like(k, -b)], -1)
    t2 = jnp.stack([-250 + b * k, -250 - a * k, jnp.full_like(k, b), jnp.full_like(k, -a)], -1)
    ks = jnp.maximum(k - 65.0, 0.0)
    p0 = t1[min(65, n_steps - 1)]
    v3 = jnp.asarray([-12.0, -4.0], dtype)
    t3 = jnp.concatenate(
        [p0[None, :2] + ks[:, None] * v3[None], jnp.broadcast_to(v3, (n_steps, 2))], -1
    )
    truth = jnp.stack([t1, t2, t3], axis=1)
    alive = jnp.stack([k >= 0, k >= 0, k >= 65], axis=1)
    return truth, alive


def _compact(z, valid, src, M):
    order = jnp.argsort(~valid, stable=True)[:M]
    return (
        z[order],
        valid[order],
        jnp.where(valid[order], src[order], -1),
        jnp.sum(valid) - jnp.sum(valid[order]),
    )


def _scan_measurements(key, x, alive, model: PHDParams, config: MeasurementConfig):
    dtype = model.R.dtype
    N = x.shape[0]
    M = config.max_measurements
    kd, kn, kc, kp, kr = jax.random.split(key, 5)
    L = jnp.linalg.cholesky(model.R)
    det = alive & jax.random.bernoulli(kd, model.p_detect, (N,))
    hx = x @ model.H.T
    over = jnp.asarray(0, jnp.int32)
    if config.extended:
        G = config.max_per_target
        cnt = jax.random.poisson(kp, model.meas_rate, (N,))
        over = jnp.sum(jnp.where(det, jnp.maximum(cnt - G, 0), 0)).astype(jnp.int32)
        e = jax.random.normal(kn, (N, G, 2), dtype) @ L.T
        zt = (hx[:, None, :] + e).reshape(N * G, 2)
        vt = (det[:, None] & (jnp.arange(G)[None, :] < cnt[:, None])).reshape(N * G)
        st = jnp.repeat(jnp.arange(N), G)
    else:
        zt = hx + jax.random.normal(kn, (N, 2), dtype) @ L.T
        vt = det
        st = jnp.arange(N)
    x0, x1, y0, y1 = config.region
    nc = jax.random.poisson(kr, model.clutter_rate, ())
    u = jax.random.uniform(kc, (M, 2), dtype)
    zc = jnp.stack([x0 + (x1 - x0) * u[:, 0], y0 + (y1 - y0) * u[:, 1]], -1)
    vc = jnp.arange(M) < nc
    over = over + jnp.maximum(nc - M, 0).astype(jnp.int32)
    z = jnp.concatenate([zt, zc])
    v = jnp.concatenate([vt, vc])
    s = jnp.concatenate([st, jnp.full((M,), -1)])
    Z, Zm, src, dropped = _compact(z, v, s, M)
    return Z, Zm, src.astype(jnp.int32), (dropped + over).astype(jnp.int32)


# jitted: run eagerly, the vmapped draws (Poisson loops, argsort) dispatch op by op and cost more
# than their compilation
@functools.partial(jax.jit, static_argnames="config")
def simulate_measurements(
    key: Key,
    truth: Float[Array, "T N 4"],
    truth_mask: Bool[Array, "T N"],
    model: PHDParams,
    config: MeasurementConfig = MeasurementConfig(),
) -> Scenario:
    """Detections (prob. ``model.p_detect``), Gaussian noise ``model.R``, Poisson clutter.

    Point targets give one return each when detected; extended targets (``config.extended``) give
    Poisson(``model.meas_rate``) returns around ``H x``. Clutter: Poisson(``model.clutter_rate``)
    uniform over ``config.region``.
    """
    T = truth.shape[0]
    keys = jax.random.split(key, T)
    Z, Zm, src, dropped = jax.vmap(lambda k, x, a: _scan_measurements(k, x, a, model, config))(
        keys, truth, truth_mask
    )
    return Scenario(truth, truth_mask, Z, Zm, src, dropped)


# ----------------------------------------------------------------------------------------------
# A 2D laser looking at two walking people (circles); one passes in front of the other.


@dataclass(frozen=True)
class LaserConfig:
    """A 2D laser at the origin looking along +y (180 degrees), two people as circles.

    Attributes:
        n_steps: scans (at ``dt`` seconds). n_beams: beams over [0, pi] rad.
        max_range: m. radius: person radius (m). sigma_range: range noise std (m).
        clutter_rate: spurious returns per scan, uniform in ``region``.
        max_measurements: capacity per scan.
    """

    n_steps: int = 90
    dt: float = 0.1
    n_beams: int = 361
    max_range: float = 10.0
    radius: float = 0.25
    sigma_range: float = 0.02
    clutter_rate: float = 2.0
    region: tuple[float, float, float, float] = (-5.0, 5.0, 0.0, 10.0)
    max_measurements: int = 64


def laser_truth(config: LaserConfig = LaserConfig(), dtype=jnp.float32):
    """Person A walks along y = 2.5 m at 0.5 m/s; person B along y = 7 m at 1 m/s, behind A.

    Their bearings from the sensor coincide at t = 5 s, so B is hidden behind A for about 2 s.

    Returns:
        (truth (T, 2, 4), alive mask (T, 2)).
    """
    t = jnp.arange(config.n_steps, dtype=dtype) * config.dt
    a = jnp.stack([-2.0 + 0.5 * t, jnp.full_like(t, 2.5), jnp.full_like(t, 0.5), 0 * t], -1)
    b = jnp.stack([-3.6 + 1.0 * t, jnp.full_like(t, 7.0), jnp.full_like(t, 1.0), 0 * t], -1)
    return jnp.stack([a, b], axis=1), jnp.ones((config.n_steps, 2), bool)


def laser_params(config: LaserConfig = LaserConfig(), dtype=jnp.float32, meas_rate=12.0):
    """An extended-target model for the laser scenario (CV model, sigma_v = 1 m/s^2).

    Measurements are modelled as ``N(centre, R)`` with R = (0.2 m)^2 I: returns lie on the near
    side of each person, within about one radius of the centre. Births at the two entry points.
    """
    F, Q, H, _ = cv_model(config.dt, 1.0, 0.2, dtype)
    R = jnp.eye(2, dtype=dtype) * 0.2**2
    x0, x1, y0, y1 = config.region
    truth, _ = laser_truth(config, dtype)
    Pb = jnp.diag(jnp.asarray([0.3, 0.3, 1.0, 1.0], dtype) ** 2)
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    bm = truth[0, :, :].at[:, 2:].set(0.0)
    return PHDParams(
        F=F,
        Q=Q,
        H=H,
        R=R,
        p_survival=f(0.99),
        p_detect=f(0.95),
        clutter_rate=f(config.clutter_rate),
        clutter_area=f((x1 - x0) * (y1 - y0)),
        birth_weights=f([0.05, 0.05]),
        birth_means=bm,
        birth_covs=jnp.stack([Pb, Pb]),
        spawn_weights=jnp.zeros((0,), dtype),
        spawn_F=jnp.zeros((0, 4, 4), dtype),
        spawn_offsets=jnp.zeros((0, 4), dtype),
        spawn_Q=jnp.zeros((0, 4, 4), dtype),
        meas_rate=f(meas_rate),
        occlusion=f(1.0),
    )


def _ray_circles(angles, centres, radius, max_range):
    """Range of each beam from the origin to the nearest circle (max_range + 1 where it hits
    none), the circle's index and the beam directions: :func:`jaxslam.sim.laser.ray_discs`."""
    origin = jnp.zeros(2, angles.dtype)
    t, j = ray_discs(origin, angles, centres, jnp.full(centres.shape[0], radius, centres.dtype))
    u = jnp.stack([jnp.cos(angles), jnp.sin(angles)], -1)
    return jnp.where(jnp.isfinite(t), t, max_range + 1.0), j, u


@functools.partial(jax.jit, static_argnames=("config", "dtype"))
def simulate_laser(key: Key, config: LaserConfig = LaserConfig(), dtype=jnp.float32) -> Scenario:
    """Ray-cast scans of the two people plus uniform clutter.

    Each beam returns the nearest circle hit (range noise ``sigma_range``), so a person behind
    another gives no return while hidden. ``source`` says which person a return hit.
    """
    truth, alive = laser_truth(config, dtype)
    angles = jnp.linspace(0.0, jnp.pi, config.n_beams, dtype=dtype)
    M = config.max_measurements
    x0, x1, y0, y1 = config.region

    def one(k, x):
        kn, kc, kr = jax.random.split(k, 3)
        r, j, u = _ray_circles(angles, x[:, :2], config.radius, config.max_range)
        hit = r <= config.max_range
        r = r + config.sigma_range * jax.random.normal(kn, r.shape, dtype)
        z = r[:, None] * u
        nc = jax.random.poisson(kr, config.clutter_rate, ())
        uc = jax.random.uniform(kc, (M, 2), dtype)
        zc = jnp.stack([x0 + (x1 - x0) * uc[:, 0], y0 + (y1 - y0) * uc[:, 1]], -1)
        vc = jnp.arange(M) < nc
        zz = jnp.concatenate([z, zc])
        vv = jnp.concatenate([hit, vc])
        ss = jnp.concatenate([j, jnp.full((M,), -1)])
        Z, Zm, src, dropped = _compact(zz, vv, ss, M)
        return Z, Zm, src.astype(jnp.int32), (dropped + jnp.maximum(nc - M, 0)).astype(jnp.int32)

    keys = jax.random.split(key, config.n_steps)
    Z, Zm, src, dropped = jax.vmap(one)(keys, truth)
    return Scenario(truth, alive, Z, Zm, src, dropped)
