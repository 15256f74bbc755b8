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
_cache = Path(__file__).resolve().parent.parent / ".jax_cache"
jax.config.update("jax_compilation_cache_dir", str(_cache))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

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
