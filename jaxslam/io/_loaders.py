"""Host-side helpers shared by the EKF dataset loaders (UTIAS MRCLAM, Victoria Park)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxslam.errors import ConfigError, DataFileNotFoundError, DataFormatError, DataNotFoundError  # noqa: F401 - DataFileNotFoundError kept importable here
from jaxslam.io._text import iter_lines

__all__ = [
    "DataFileNotFoundError",
    "require_file",
    "row_error",
    "check_nondecreasing",
    "freeze",
    "positive_int",
    "pack",
]


def require_file(path: Path) -> Path:
    if not path.is_file():
        raise DataFileNotFoundError(path)
    return path


def _line_of_row(path: Path, row: int, comment: str = "#") -> int | None:
    """1-based file line of the ``row``-th (0-based) data row that :func:`read_table` returned."""
    for k, (i, _) in enumerate(iter_lines(path, comment)):
        if k == row:
            return i
    return None


def row_error(path: Path, row: int, reason: str) -> DataFormatError:
    return DataFormatError(path, _line_of_row(path, row), reason)


def check_nondecreasing(path: Path, t: np.ndarray, *, strict: bool = False) -> None:
    """Raise naming the first row whose time goes back (or repeats, when ``strict``)."""
    d = np.diff(t)
    bad = np.nonzero(d <= 0 if strict else d < 0)[0]
    if bad.size:
        k = int(bad[0]) + 1
        how = "is not after" if strict else "is before"
        raise row_error(path, k, f"time {t[k]!r} {how} the previous time {t[k - 1]!r}")


def freeze(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.setflags(write=False)


def positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ConfigError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def pack(step: np.ndarray, n_steps: int, max_obs: int) -> tuple[np.ndarray, ...]:
    """Slot of each item in its step (items sorted by step): (slot, fits, overflow per step)."""
    counts = np.bincount(step, minlength=n_steps) if step.size else np.zeros(n_steps, np.int64)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(step.size) - first[step] if step.size else np.zeros(0, np.int64)
    fits = slot < max_obs
    overflow = np.maximum(counts - max_obs, 0).astype(np.int32)
    return slot, fits, overflow
