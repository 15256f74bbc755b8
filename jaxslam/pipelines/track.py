"""Monte Carlo runs of the tracking scenarios behind ``jaxslam track``.

A scenario (Vo & Ma's point targets, the same with extended targets, people in 2D laser scans)
is simulated and filtered per run; the runs go through one compiled program in equal groups (the
last padded with copies of the last key, dropped), so that a caller can follow them (compilation
first, then each group). Each run is scored
by OSPA / GOSPA against the truth (:func:`jaxslam.tracking.evaluate_run`).

The CLI's filters use the library's defaults (``PHDConfig()``: Vo & Ma's Table II merge, their
birth terms, no gate), not Stone Soup's rules (``gmphd.stonesoup_settings``) that
``benchmarks/phd.py`` uses so that both trackers do the same work; the two give different OSPA on
the same scenario.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.errors import ConfigError
from jaxslam.pipelines._batches import equal_groups, equal_parts

__all__ = ["SCENARIOS", "TrackingScenario", "FilterRuns", "TrackingResult", "run_tracking"]

SCENARIOS = ("vo-ma", "extended", "laser")


class TrackingScenario(NamedTuple):
    """A scenario's truth, simulator and filters (built by :func:`scenario`)."""

    name: str
    truth: Any
    alive: Any
    region: tuple
    cutoff: float
    simulate: Callable
    filters: dict


class FilterRuns(NamedTuple):
    """One filter's Monte Carlo: per-run means and run 0 (estimates and its measurements)."""

    ospa_per_run: np.ndarray
    cardinality_error_per_run: np.ndarray
    gospa_per_run: np.ndarray
    ospa_curve: np.ndarray
    n_estimates_curve: np.ndarray
    overflow: int
    seconds: float
    compile_seconds: float
    info0: Any
    measurements0: tuple

    def summary(self) -> dict:
        return dict(
            mean_ospa=float(self.ospa_per_run.mean()),
            mean_cardinality_error=float(self.cardinality_error_per_run.mean()),
            mean_gospa=float(self.gospa_per_run.mean()),
            seconds=self.seconds,
            compile_seconds=self.compile_seconds,
            ospa_per_run=self.ospa_per_run,
            overflow=self.overflow,
        )


class TrackingResult(NamedTuple):
    """:func:`run_tracking`'s result: the scenario and each filter's runs (first: the headline)."""

    scenario: TrackingScenario
    runs: int
    filters: dict
    seconds: float

    @property
    def first(self) -> str:
        return next(iter(self.filters))

    @property
    def overflow(self) -> int:
        return sum(f.overflow for f in self.filters.values())

    def summary(self) -> dict:
        head = self.filters[self.first]
        return dict(
            scenario=self.scenario.name,
            runs=self.runs,
            filter=self.first,
            mean_ospa=float(head.ospa_per_run.mean()),
            mean_cardinality_error=float(head.cardinality_error_per_run.mean()),
            ospa_cutoff_m=self.scenario.cutoff,
            seconds=self.seconds,
            filters={k: f.summary() for k, f in self.filters.items()},
        )


def scenario(name: str, dtype=jnp.float32) -> TrackingScenario:
    """The scenario ``name`` (one of :data:`SCENARIOS`) with its filters, headline first."""
    from jaxslam.sim import tracking as simt
    from jaxslam.tracking import ETPHDConfig, PHDConfig, etphd, gmphd

    if name not in SCENARIOS:
        raise ConfigError(f"scenario must be one of {SCENARIOS}, got {name!r}")
    if name in ("vo-ma", "extended"):
        ext = name == "extended"
        params = gmphd.vo_ma_params(clutter_rate=10.0 if ext else 50.0, meas_rate=10.0, dtype=dtype)
        truth, alive = simt.vo_ma_truth(100, dtype)
        mcfg = simt.MeasurementConfig(max_measurements=64 if ext else 80, extended=ext)

        def simulate(k):
            return simt.simulate_measurements(k, truth, alive, params, mcfg)

        filters = {"GM-PHD": lambda Z, m: gmphd.run(params, Z, m, PHDConfig())}
        if ext:
            filters = {"ET-GM-PHD": lambda Z, m: etphd.run(params, Z, m, ETPHDConfig()), **filters}
        return TrackingScenario(name, truth, alive, simt.VO_MA_REGION, 100.0, simulate, filters)
    lc = simt.LaserConfig()
    params = simt.laser_params(lc, dtype)
    truth, alive = simt.laser_truth(lc, dtype)
    cfg = ETPHDConfig(
        variable_pd=True, occluder_radius=0.35, max_merged_weight=1.0, max_components=50
    )
    p0 = params._replace(occlusion=jnp.asarray(0.0, dtype))

    def simulate_laser(k):
        return simt.simulate_laser(k, lc, dtype)

    filters = {
        "ET-GM-PHD, variable pD": lambda Z, m: etphd.run(params, Z, m, cfg),
        "ET-GM-PHD, constant pD": lambda Z, m: etphd.run(p0, Z, m, cfg),
    }
    return TrackingScenario(name, truth, alive, lc.region, 1.0, simulate_laser, filters)


@functools.cache
def _scenario(name: str) -> TrackingScenario:
    return scenario(name)


@functools.cache
def _compiled(name: str, filter_name: str, group: int):
    """The compiled group program of one filter, per group size (reused by later calls)."""
    sc = _scenario(name)
    keys = jax.random.split(jax.random.PRNGKey(0), group)
    return _group_program(sc, sc.filters[filter_name]).lower(keys).compile()


def _group_program(sc: TrackingScenario, filt: Callable):
    from jaxslam.tracking import evaluate_run

    def one(key):
        m = sc.simulate(key)
        _, info = filt(m.Z, m.Zmask)
        score = evaluate_run(info, sc.truth, sc.alive, 1.0, sc.cutoff)
        overflow = jnp.max(info.prune_overflow) + jnp.max(info.partition_overflow)
        return score, overflow, info, (m.Z, m.Zmask)

    def group(keys):
        score, overflow, info, meas = jax.vmap(one)(keys)
        first = jax.tree.map(lambda a: a[0], (info, meas))  # run 0 of the group, for the plots
        return score, overflow, first

    return jax.jit(group)


def run_tracking(
    name: str,
    runs: int,
    seed: int = 0,
    *,
    group_size: int = 25,
    callback: Callable[[str, int, int], None] | None = None,
) -> TrackingResult:
    """``runs`` Monte Carlo runs of scenario ``name`` for each of its filters.

    Args:
        name: one of :data:`SCENARIOS`.
        runs: number of runs (>= 1); run ``i`` uses ``split(PRNGKey(seed), runs)[i]``.
            The scenarios run in float32; a group size's program is compiled once per process.
        group_size: runs per compiled call (the runs are split into equal groups).
        callback: ``callback(filter_name, done, total)``: with ``done = 0`` when the filter starts
            (compiling) and again once its program is compiled, then after each group.
    """
    if runs < 1:
        raise ConfigError(f"runs must be >= 1, got {runs}")
    if group_size < 1:
        raise ConfigError(f"group_size must be >= 1, got {group_size}")
    tic = time.perf_counter()
    sc = _scenario(name)  # raises ConfigError for an unknown name
    keys = jax.random.split(jax.random.PRNGKey(seed), runs)
    n_groups, g = equal_groups(runs, group_size)
    groups = equal_parts(keys, n_groups)
    results = {}
    for fname in sc.filters:
        t0 = time.perf_counter()
        if callback is not None:
            callback(fname, 0, runs)
        program = _compiled(name, fname, g)
        compile_s = time.perf_counter() - t0
        if callback is not None:
            callback(fname, 0, runs)
        parts, first = [], None
        for i in range(n_groups):
            score, overflow, f0 = jax.block_until_ready(program(groups[i]))
            parts.append(jax.tree.map(np.asarray, (score, overflow)))
            first = f0 if first is None else first
            if callback is not None:
                callback(fname, min((i + 1) * g, runs), runs)
        score, overflow = jax.tree.map(lambda *a: np.concatenate(a)[:runs], *parts)
        o = np.asarray(score.ospa)
        results[fname] = FilterRuns(
            ospa_per_run=o.mean(1),
            cardinality_error_per_run=np.abs(score.n_est - score.n_true).mean(1),
            gospa_per_run=np.asarray(score.gospa).mean(1),
            ospa_curve=o.mean(0),
            n_estimates_curve=np.asarray(score.n_est).mean(0),
            overflow=int(overflow.max()),
            seconds=time.perf_counter() - t0,
            compile_seconds=compile_s,
            info0=first[0],
            measurements0=first[1],
        )
    return TrackingResult(sc, runs, results, time.perf_counter() - tic)
