"""Shared test set-up.

- x64 is enabled here, for the tests (never at import of the library): float64 tests compare with
  GTSAM / small_gicp / NumPy references; float32 tests pass float32 inputs explicitly and check
  that the output dtype follows.
- ``data_file(*parts)`` returns the path of a shared data file, skipping with a clear reason when it
  is absent, or failing when ``JAXSLAM_REQUIRE_DATA=1`` (CI).
- A persistent compilation cache under ``.jax_cache`` makes repeated local runs faster. (XLA's
  backend optimisation level 1 would compile faster but changes results at rounding level: a
  pose-graph solve then stops on another code; the tests run at the default level.)
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_platforms", "cpu")
# JAX_COMPILATION_CACHE_DIR, when set, points the cache elsewhere (an empty folder measures a
# fresh clone's compile times without deleting the local cache)
_cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(
    Path(__file__).resolve().parent.parent / ".jax_cache"
)
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.3)

os.environ.setdefault("MPLBACKEND", "Agg")

from jaxslam.data import data_path, require_data  # noqa: E402
from jaxslam.errors import DataNotFoundError  # noqa: E402


def _get_data(*parts: str) -> Path:
    try:
        return data_path(*parts)
    except DataNotFoundError as e:
        if require_data():
            pytest.fail(f"JAXSLAM_REQUIRE_DATA=1 and a data file is missing: {e}")
        pytest.skip(f"data not available: {e}")


@pytest.fixture(scope="session")
def data_file():
    """``data_file("ekf", "utias_mrclam", "MRCLAM_Dataset1")`` -> Path (skip/fail when absent)."""
    return _get_data


@pytest.fixture(scope="session")
def on_forced_devices():
    """``on_forced_devices(code, n=4)`` runs Python ``code`` in a subprocess whose CPU backend has
    ``n`` forced host devices (a mesh test without a machine that has them) and returns the JSON
    object of its last output line; a failing subprocess fails the test with its stderr."""
    import json
    import subprocess
    import sys

    def run(code: str, n: int = 4) -> dict:
        env = dict(
            os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}", JAX_PLATFORMS="cpu"
        )
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600
        )
        assert out.returncode == 0, out.stderr[-3000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    return run


@pytest.fixture
def ctrl_c_at_update(monkeypatch):
    """Make the CLI's progress bar deliver a real SIGINT to this process at its ``n``-th update,
    as a user's Ctrl-C in the middle of a run would: ``ctrl_c_at_update(n)``."""
    import signal

    import jaxslam.cli._common as common

    def install(n: int):
        calls = {"updates": 0}

        class Bar:
            def __init__(self, *a, **k):
                pass

            def update(self, k=1):
                calls["updates"] += 1
                if calls["updates"] == n:
                    signal.raise_signal(signal.SIGINT)

            def __getattr__(self, name):  # set_description, set_postfix, close, ...
                return lambda *a, **k: None

        monkeypatch.setattr(common, "progress", Bar)
        return calls

    return install


# Scopes that take longest (a minute or more of CPU, mostly XLA compilation), longest first. A
# parallel run (`-n 2 --dist loadscope`) hands scopes to the workers in this order, so the long
# ones start first and short ones fill in at the end, instead of a long notebook starting last
# and running alone (xdist's default order, most tests first, puts one-test scopes such as the
# notebooks at the end; `pytest_configure` below turns it off). Order only: it changes no result.
_LONG_SCOPES = (
    "tests/registration/test_neighbors.py",
    "tests/posegraph/test_solver.py",
    "tests/registration/test_real_data.py",
    "tests/registration/test_icp_synthetic.py",
    "tests/pipelines/test_ekf_monte_carlo.py",
    "tests/tracking/test_etphd.py",
    "tests/tracking/test_gmphd.py",
    "tests/pipelines/test_robot.py",
    "tests/test_notebooks.py::TestNotebook_loop_closure",
    "tests/registration/test_pcrnet.py",
    "tests/posegraph/test_implicit_batch.py",
    "tests/posegraph/test_outliers.py",
    "tests/pipelines/test_slam.py",
    "tests/cli/test_ekf_cli.py",
    "tests/tracking/test_cli.py",
)


def pytest_configure(config):
    if getattr(config.option, "dist", "no") == "loadscope":
        config.option.loadscopereorder = False  # keep the order of pytest_collection_modifyitems


def pytest_collection_modifyitems(config, items):
    rank = {s: i for i, s in enumerate(_LONG_SCOPES)}

    def key(item):
        nodeid = item.nodeid
        for scope in (nodeid.rsplit("::", 1)[0], nodeid.split("::", 1)[0]):
            if scope in rank:
                return rank[scope]
        return len(rank)

    items.sort(key=key)  # stable: within a scope and among the rest, the collection order
