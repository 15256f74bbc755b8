"""Simulated landmark worlds and range-bearing robots for EKF-SLAM (pure functions of a PRNG key)."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam._types import Array, Bool, Float, Int, Key
from jaxslam.ekf.models import odometry_motion, range_bearing
from jaxslam.errors import ConfigError
from jaxslam.geometry import wrap_angle

__all__ = ["cloister", "CloisterScenario", "SimRun", "simulate"]


def cloister(xmin: float, xmax: float, ymin: float, ymax: float, n: int = 9) -> np.ndarray:
    """Landmarks on a cloister-shaped layout (the classic EKF-SLAM course world).

    ``cloister(-4, 4, -4, 4, 7)`` gives 36 landmarks: two concentric square rings of points.

    Returns:
        (N, 2) float64 landmark positions in metres.
    """
    if n < 5:
        raise ConfigError(f"cloister: n must be >= 5, got {n}")
    x0, y0 = (xmin + xmax) / 2, (ymin + ymax) / 2
    hsize, vsize = xmax - xmin, ymax - ymin
    outer = np.arange(-(n - 3) / 2, (n - 3) / 2 + 0.5)
    inner = np.arange(-(n - 3) / 2, (n - 5) / 2 + 0.5)
    No = np.stack([outer, np.full(outer.size, (n - 1) / 2)])
    Ni = np.stack([inner, np.full(inner.size, (n - 3) / 2)])
    N = np.concatenate([No, Ni], axis=1)
    E = np.array([[0.0, -1.0], [1.0, 0.0]]) @ N
    pts = np.concatenate([N, E, -N, -E], axis=1)
    f = np.diag([hsize, vsize]) @ pts / (n - 1)
    f[0] += x0
    f[1] += y0
    return f.T.copy()


@dataclass(frozen=True)
class CloisterScenario:
    """The course scenario: robot at [0, -2, 0] driving u = [0.1 m, 0.05 rad] per step.

    Attributes:
        steps: number of steps.
        start: initial robot pose.
        u: nominal control [dx (m), dalpha (rad)] per step.
        q: control noise standard deviations (m, rad).
        s: range-bearing noise standard deviations (m, rad).
        max_range: sensor range limit in metres (``inf``: every landmark seen every step).
        world: (xmin, xmax, ymin, ymax, n) of :func:`cloister`.
    """

    steps: int = 200
    start: tuple[float, float, float] = (0.0, -2.0, 0.0)
    u: tuple[float, float] = (0.1, 0.05)
    q: tuple[float, float] = (0.01, 0.02)
    s: tuple[float, float] = (0.1, float(np.deg2rad(1.0)))
    max_range: float = float("inf")
    world: tuple[float, float, float, float, int] = (-4.0, 4.0, -4.0, 4.0, 7)

    def __post_init__(self):
        if self.steps < 1:
            raise ConfigError(f"CloisterScenario.steps must be >= 1, got {self.steps}")
        if min(self.q) <= 0 or min(self.s) <= 0:
            raise ConfigError(
                f"CloisterScenario noise must be positive, got q={self.q}, s={self.s}"
            )
        if not self.max_range > 0:
            raise ConfigError(f"CloisterScenario.max_range must be positive, got {self.max_range}")

    @property
    def landmarks(self) -> np.ndarray:
        return cloister(*self.world)


class SimRun(NamedTuple):
    """One simulated run.

    Attributes:
        truth: (T, 3) true robot poses after each step.
        controls: (T, 2) odometry readings: the nominal control plus N(0, diag(q^2)) noise.
        z: (T, N, 2) range-bearing measurements of every landmark (noisy).
        ids: (T, N) landmark ids (known association).
        mask: (T, N) visible (within ``max_range``).
        landmarks: (N, 2) true landmark positions.
    """

    truth: Float[Array, "T 3"]
    controls: Float[Array, "T 2"]
    z: Float[Array, "T N 2"]
    ids: Int[Array, "T N"]
    mask: Bool[Array, "T N"]
    landmarks: Float[Array, "N 2"]


# jitted (one program per scenario and dtype): run eagerly, every op of the simulation and each
# op of a vmapped call compiles on its own (about 60 small programs)
@functools.partial(jax.jit, static_argnames=("scenario", "dtype"))
def simulate(
    key: Key, scenario: CloisterScenario = CloisterScenario(), dtype=jnp.float64
) -> SimRun:
    """Simulate the course scenario. The true robot moves with the nominal control; the filter
    receives odometry perturbed by N(0, diag(q^2)), as in the course.

    Pure function of ``key`` (jit/vmap friendly; ``scenario`` is static).
    """
    W = jnp.asarray(scenario.landmarks, dtype)
    N = W.shape[0]
    T = scenario.steps
    u = jnp.asarray(scenario.u, dtype)
    q = jnp.asarray(scenario.q, dtype)
    s = jnp.asarray(scenario.s, dtype)
    k_odo, k_meas = jax.random.split(key)
    odo_noise = q * jax.random.normal(k_odo, (T, 2), dtype)
    meas_noise = s * jax.random.normal(k_meas, (T, N, 2), dtype)

    def body(pose, _):
        pose = odometry_motion(pose, u, jnp.zeros(2, dtype))
        return pose, pose

    _, truth = jax.lax.scan(body, jnp.asarray(scenario.start, dtype), None, length=T)
    clean = jax.vmap(lambda p: jax.vmap(lambda lm: range_bearing(p, lm))(W))(truth)
    z = clean + meas_noise
    z = z.at[..., 1].set(wrap_angle(z[..., 1]))
    mask = clean[..., 0] < scenario.max_range
    ids = jnp.broadcast_to(jnp.arange(N, dtype=jnp.int32), (T, N))
    controls = u + odo_noise
    return SimRun(truth, controls, z, ids, mask, W)
