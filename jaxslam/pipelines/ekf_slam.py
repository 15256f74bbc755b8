"""EKF-SLAM pipelines: simulated runs, batched Monte Carlo (vmap, chunked, one stream per CPU core or
sharded over a device mesh), NEES consistency statistics, and gradient tuning of the noise
parameters with optax.
"""

from __future__ import annotations

import functools
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxslam._types import Array, Float, Key
from jaxslam.ekf.filter import Measurements, run
from jaxslam.ekf.state import EkfConfig, EkfParams, init_state
from jaxslam.errors import ConfigError
from jaxslam.geometry import wrap_angle
from jaxslam.pipelines._batches import equal_groups, equal_parts
from jaxslam.sim.worlds import CloisterScenario, SimRun, simulate

__all__ = [
    "MonteCarloResult",
    "default_config",
    "run_simulated",
    "monte_carlo",
    "monte_carlo_groups",
    "default_streams",
    "nees_band",
    "nees_in_band_fraction",
    "innovation_nll",
    "tune_noise",
    "TuneResult",
]


def default_config(scenario: CloisterScenario = CloisterScenario(), **kw) -> EkfConfig:
    """Filter configuration for a cloister scenario: one slot per landmark, indexed rows."""
    n = scenario.landmarks.shape[0]
    association = kw.pop("association", "indexed")
    if association != "nn":
        # two measurement updates per pass over P, one block per loop iteration: measured
        # fastest here for batched runs (benchmarks/ekf_slam.py)
        kw.setdefault("block", 2)
        kw.setdefault("unroll", 1)
    else:
        kw.setdefault("unroll", 4)
    return EkfConfig(capacity=n, motion="odometry", association=association, **kw)


class MonteCarloResult(NamedTuple):
    """Per-run diagnostics of a Monte Carlo, with a leading runs axis.

    Attributes:
        nees: (R, T) robot NEES per step (NaN where the pose covariance is singular, e.g. step 0).
        nis: (R, T) sum of normalised innovations squared per step.
        n_assoc: (R, T) accepted updates per step.
        n_rejected: (R, T) gated-out measurements per step.
        final_pose_error: (R, 3) final robot error [dx, dy, dtheta].
        landmark_rmse: (R,) RMSE of the mapped landmarks against the truth (metres).
        n_landmarks: (R,) landmarks in the final map.
    """

    nees: Float[Array, "R T"]
    nis: Float[Array, "R T"]
    n_assoc: Array
    n_rejected: Array
    final_pose_error: Float[Array, "R 3"]
    landmark_rmse: Float[Array, " R"]
    n_landmarks: Array


def run_simulated(
    key: Key,
    params: EkfParams,
    scenario: CloisterScenario = CloisterScenario(),
    config: EkfConfig | None = None,
    dtype=jnp.float64,
):
    """Simulate one run of ``scenario`` and filter it. Returns (final state, StepInfo, SimRun)."""
    config = config or default_config(scenario)
    sim = simulate(key, scenario, dtype)
    st0 = init_state(jnp.asarray(scenario.start, dtype), config.capacity)
    st, info = run(
        st0, sim.controls, Measurements(sim.z, sim.ids, sim.mask), params, config, sim.truth
    )
    return st, info, sim


def _summarise(st, info, sim: SimRun) -> MonteCarloResult:
    err = st.x[:3] - sim.truth[-1]
    err = err.at[2].set(wrap_angle(err[2]))
    C = st.mask.shape[0]
    lm = st.x[3:].reshape(C, 2)
    ids = jnp.clip(st.ids, 0, sim.landmarks.shape[0] - 1)
    d2 = jnp.sum((lm - sim.landmarks[ids]) ** 2, axis=-1)
    cnt = jnp.maximum(jnp.sum(st.mask), 1)
    rmse = jnp.sqrt(jnp.sum(jnp.where(st.mask, d2, 0.0)) / cnt)
    return MonteCarloResult(info.nees, info.nis, info.n_assoc, info.n_rejected, err, rmse, st.n)


@functools.partial(jax.jit, static_argnames=("scenario", "config", "batch_size", "dtype"))
def _mc_local(keys, params, scenario, config, batch_size, dtype):
    def one(k):
        st, info, sim = run_simulated(k, params, scenario, config, dtype)
        return _summarise(st, info, sim)

    return lax.map(one, keys, batch_size=batch_size)


def monte_carlo(
    key: Key,
    n_runs: int,
    params: EkfParams,
    scenario: CloisterScenario = CloisterScenario(),
    config: EkfConfig | None = None,
    *,
    batch_size: int = 32,
    mesh: Mesh | None = None,
    axis: str = "runs",
    streams: int | None = None,
    dtype=jnp.float64,
    callback: Callable[[int, int], None] | None = None,
) -> MonteCarloResult:
    """``n_runs`` independent simulated runs, batched in one compiled program.

    The runs are ``vmap``-ed in chunks of ``batch_size`` under ``lax.map`` (so the working set of
    the 75x75 covariances stays in cache on a CPU; on a GPU use one large chunk). With a ``mesh``,
    the runs are split over the mesh axis ``axis`` by ``shard_map``: each device runs its share;
    the numbers are identical to the unsharded call.

    Without a mesh, on a CPU, the runs are split into ``streams`` equal parts and the same
    compiled program runs on each part at once, from one Python thread per part. XLA:CPU executes
    one program's loops on one core (the second core of a 2-core machine idles: the same
    throughput pinned to one core, measured), so one stream per core nearly doubles the runs/s
    there. Run i still uses key i, and its numbers do not depend on ``streams``. Inside a
    transformation (``jit``, ``grad``: traced arguments) there is a single stream.

    Args:
        key: PRNG key; run i uses ``jax.random.split(key, n_runs)[i]``.
        n_runs: number of runs (a multiple of the mesh size when sharded).
        params: filter noise parameters (they may differ from the scenario's true noise).
        scenario: the simulated world (static).
        config: filter configuration (static); default :func:`default_config`.
        batch_size: runs per vmapped chunk.
        mesh: optional device mesh.
        axis: mesh axis name to shard runs over.
        streams: concurrent executions without a mesh; default: one per available CPU core on
            the CPU backend (at most one per chunk of runs), 1 on other backends.
        dtype: float dtype of the simulation and filter.
        callback: progress report for long runs (unsharded, untraced calls only): the runs go in
            equal groups of at most ``batch_size`` (:func:`monte_carlo_groups`), ``streams`` groups
            at a time; ``callback(0, n_runs)`` is called once the program is compiled and
            ``callback(done, n_runs)`` each time a group finishes. The numbers are the same.
    """
    if n_runs < 1:
        raise ConfigError(f"monte_carlo: n_runs must be >= 1, got {n_runs}")
    if batch_size < 1:
        raise ConfigError(f"monte_carlo: batch_size must be >= 1, got {batch_size}")
    if streams is not None and (not isinstance(streams, (int, np.integer)) or streams < 1):
        raise ConfigError(f"monte_carlo: streams must be a positive integer, got {streams!r}")
    if mesh is not None and streams not in (None, 1):
        raise ConfigError(
            "monte_carlo: streams applies to the unsharded call; with a mesh each device runs one"
        )
    config = config or default_config(scenario)
    keys = jax.random.split(key, n_runs)
    if mesh is None:
        traced = any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves((key, params)))
        if streams is None:
            streams = default_streams(n_runs, batch_size)
        if callback is not None and not traced:
            return _mc_grouped(keys, params, scenario, config, batch_size, dtype, streams, callback)
        if traced or streams == 1:
            b = min(batch_size, n_runs)
            (padded,) = equal_parts(keys, 1, multiple=b)
            return _joined([_mc_local(padded, params, scenario, config, b, dtype)], n_runs)
        return _mc_streams(keys, params, scenario, config, batch_size, dtype, streams)
    if axis not in mesh.axis_names:
        raise ConfigError(f"monte_carlo: mesh has no axis {axis!r} (axes {mesh.axis_names})")
    n_dev = mesh.shape[axis]
    if n_runs % n_dev:
        raise ConfigError(
            f"monte_carlo: n_runs={n_runs} is not a multiple of the {n_dev} devices on {axis!r}"
        )
    local = n_runs // n_dev
    keys = jax.device_put(keys, NamedSharding(mesh, PartitionSpec(axis)))
    return _sharded_mc(mesh, axis, scenario, config, min(batch_size, local), dtype)(keys, params)


@functools.lru_cache(maxsize=16)
def _sharded_mc(mesh: Mesh, axis: str, scenario, config, batch_size: int, dtype):
    """The jitted ``shard_map`` of ``_mc_local``, built once per mesh and static arguments (a
    new function object per call would be a jit cache miss: one compilation per call)."""
    spec = PartitionSpec(axis)

    def per_device(k, p):
        return _mc_local(k, p, scenario, config, batch_size, dtype)

    return jax.jit(
        jax.shard_map(
            per_device, mesh=mesh, in_specs=(spec, PartitionSpec()), out_specs=spec, check_vma=False
        )
    )


def default_streams(n_runs: int, batch_size: int = 32) -> int:
    """Streams :func:`monte_carlo` uses by default: on the CPU backend one per core this process
    may run on (at most one per chunk of runs), else 1."""
    if jax.default_backend() != "cpu":
        return 1
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, -(-n_runs // batch_size)))


def _mc_streams(keys, params, scenario, config, batch_size, dtype, streams) -> MonteCarloResult:
    """Run equal parts of ``keys`` through ``_mc_local`` concurrently, one thread per part.

    The parts have equal length (the last is padded with copies of the last key and the padding
    dropped), so every stream runs the same compiled program.
    """
    n = keys.shape[0]
    streams = min(streams, n)
    batch = min(batch_size, -(-n // streams))
    parts = equal_parts(keys, streams, multiple=batch)

    def work(k):
        return jax.block_until_ready(_mc_local(k, params, scenario, config, batch, dtype))

    with ThreadPoolExecutor(max_workers=streams) as ex:
        outs = list(ex.map(work, parts))
    return _joined(outs, n)


def _joined(outs: list, n: int) -> MonteCarloResult:
    """The per-part results concatenated run by run, without the padding."""
    return jax.tree.map(lambda *a: jnp.concatenate(a)[:n], *outs)


def monte_carlo_groups(n_runs: int, batch_size: int = 32) -> tuple[int, int]:
    """How :func:`monte_carlo` with a ``callback`` splits ``n_runs``: (number of groups, runs per
    group), the groups equal (the last padded with copies of the last key, dropped) so that one
    compiled program serves all of them."""
    return equal_groups(n_runs, batch_size)


def _mc_grouped(
    keys, params, scenario, config, batch_size, dtype, streams, callback
) -> MonteCarloResult:
    n = keys.shape[0]
    n_groups, g = monte_carlo_groups(n, batch_size)
    groups = equal_parts(keys, n_groups)
    program = _mc_local.lower(groups[0], params, scenario, config, g, dtype).compile()
    callback(0, n)
    lock, done = threading.Lock(), [0]

    def work(i):
        res = jax.block_until_ready(program(groups[i], params))
        with lock:
            done[0] += min(g, n - i * g)
            callback(done[0], n)
        return res

    with ThreadPoolExecutor(max_workers=max(1, min(streams, n_groups))) as ex:
        outs = list(ex.map(work, range(n_groups)))
    return _joined(outs, n)


def nees_band(n_runs: int, dof: int = 3, p: float = 0.95) -> tuple[float, float]:
    """Two-sided ``p`` band of the average NEES over ``n_runs`` runs (chi-square, n_runs*dof DoF)."""
    from scipy.stats import chi2

    a = (1 - p) / 2
    n = n_runs * dof
    return float(chi2.ppf(a, n) / n_runs), float(chi2.ppf(1 - a, n) / n_runs)


def nees_in_band_fraction(
    nees: np.ndarray, dof: int = 3, p: float = 0.95
) -> tuple[float, np.ndarray, tuple]:
    """Fraction of steps whose run-averaged NEES lies inside the ``p`` chi-square band.

    Steps where any run's NEES is undefined (singular pose covariance: the first step) are skipped.

    Returns:
        (fraction, average NEES per step (T,), (lo, hi)).
    """
    nees = np.asarray(nees, dtype=np.float64)
    R = nees.shape[0]
    avg = nees.mean(axis=0)
    lo, hi = nees_band(R, dof, p)
    ok = np.isfinite(avg)
    inside = (avg >= lo) & (avg <= hi) & ok
    return float(inside.sum() / max(ok.sum(), 1)), avg, (lo, hi)


def innovation_nll(
    log_q: Float[Array, "2"],
    log_s: Float[Array, "2"],
    sims: SimRun,
    scenario: CloisterScenario,
    config: EkfConfig,
) -> Float[Array, ""]:
    """Mean (over runs) negative log-likelihood of the innovations of a batch of runs ``sims``.

    Differentiable with respect to the log standard deviations of the control and measurement
    noise. Use a ``config`` with a relaxed gate (e.g. ``gate=1e6``) so that the set of accepted
    measurements does not jump with the parameters.
    """
    params = EkfParams.from_log_std(log_q, log_s)
    dtype = sims.z.dtype
    st0 = init_state(jnp.asarray(scenario.start, dtype), config.capacity)

    def one(sim):
        _, info = run(st0, sim.controls, Measurements(sim.z, sim.ids, sim.mask), params, config)
        return jnp.sum(info.nll)

    return jnp.mean(jax.vmap(one)(sims))


def _gradient_by_forward_mode(f: Callable) -> Callable:
    """``f`` (a scalar function of a short parameter vector) whose reverse-mode derivative is
    computed in forward mode, one tangent per parameter.

    Why: the optimiser below asks for ``value_and_grad``, i.e. reverse mode, which through the
    EKF's scans over steps and landmarks stores a covariance per landmark update and compiles a
    transposed program; with four parameters, four tangents carried along the forward pass give
    the same gradient (to rounding), run no slower, and compile in about half the time (the
    L-BFGS step holds three copies of the gradient: its own and two in the line search).
    """

    @jax.custom_vjp
    def g(th):
        return f(th)

    def fwd(th):
        basis = jnp.eye(th.shape[0], dtype=th.dtype)
        vals, tangents = jax.vmap(lambda v: jax.jvp(f, (th,), (v,)))(basis)
        return vals[0], tangents

    def bwd(tangents, ct):
        return (ct * tangents,)

    g.defvjp(fwd, bwd)
    return g


class TuneResult(NamedTuple):
    """Result of :func:`tune_noise`: tuned standard deviations and the loss history."""

    q: np.ndarray
    s: np.ndarray
    loss: np.ndarray


def tune_noise(
    sims: SimRun,
    q0,
    s0,
    scenario: CloisterScenario = CloisterScenario(),
    config: EkfConfig | None = None,
    *,
    steps: int = 30,
    method: str = "lbfgs",
    learning_rate: float = 0.05,
) -> TuneResult:
    """Fit the noise standard deviations by optax on :func:`innovation_nll` (log parameters).

    Args:
        sims: a batch of simulated runs (leading axis).
        q0, s0: initial standard deviations.
        config: filter configuration; default ``default_config(scenario, gate=1e6, block=1)``
            (a relaxed gate, see :func:`innovation_nll`).
        steps: optimiser iterations.
        method: "lbfgs" (optax L-BFGS with zoom line search; converges in tens of iterations) or
            "adam" (with ``learning_rate``).
    """
    import optax

    if steps < 1:
        raise ConfigError(f"tune_noise: steps must be >= 1, got {steps}")
    if method not in ("lbfgs", "adam"):
        raise ConfigError(f"tune_noise: method must be 'lbfgs' or 'adam', got {method!r}")
    # one measurement update per pass over P (block=1): for the forward-mode gradient below
    # measured faster to compile and to run than the Monte Carlo's block=2 (same numbers, to
    # rounding)
    config = config or default_config(scenario, gate=1e6, block=1)
    dtype = sims.z.dtype
    theta = jnp.concatenate([jnp.log(jnp.asarray(q0, dtype)), jnp.log(jnp.asarray(s0, dtype))])
    nq = len(q0)

    def nll(th):
        return innovation_nll(th[:nq], th[nq:], sims, scenario, config)

    loss = _gradient_by_forward_mode(nll)
    opt = optax.lbfgs() if method == "lbfgs" else optax.adam(learning_rate)
    value_and_grad = (
        optax.value_and_grad_from_state(loss) if method == "lbfgs" else jax.value_and_grad(loss)
    )

    @jax.jit
    def update(th, os_):
        if method == "lbfgs":
            val, g = value_and_grad(th, state=os_)
            upd, os_ = opt.update(g, os_, th, value=val, grad=g, value_fn=loss)
        else:
            val, g = value_and_grad(th)
            upd, os_ = opt.update(g, os_, th)
        return optax.apply_updates(th, upd), os_, val

    opt_state = opt.init(theta)
    hist = []
    for _ in range(steps):
        theta, opt_state, val = update(theta, opt_state)
        hist.append(float(val))
    theta = np.asarray(theta)
    return TuneResult(np.exp(theta[:nq]), np.exp(theta[nq:]), np.asarray(hist))
