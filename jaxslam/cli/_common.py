"""Helpers shared by the CLI subcommands: output folder, summary.json, progress bars, errors."""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np

from jaxslam.io.atomic import write_text_atomic

__all__ = ["prepare_out", "write_summary", "progress", "fail", "to_jsonable", "StopOnInterrupt", "peak_rss_mb"]


def prepare_out(out: str | Path) -> Path:
    """Create the output folder (and parents); return it as a Path."""
    p = Path(out)
    p.mkdir(parents=True, exist_ok=True)
    return p


def to_jsonable(x: Any) -> Any:
    """Convert NumPy/JAX scalars and arrays (recursively) to plain JSON values; NaN/inf -> None."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "__array__") and not isinstance(x, (str, bytes)):
        a = np.asarray(x)
        if a.ndim == 0:
            return to_jsonable(a.item())
        return to_jsonable(a.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return to_jsonable(float(x))
    return x


def write_summary(out: Path, summary: dict[str, Any]) -> Path:
    """Write ``summary.json`` into ``out`` and print it; return its path."""
    path = Path(out) / "summary.json"
    data = to_jsonable({"peak_rss_mb": peak_rss_mb(), **summary})
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")
    print(json.dumps(data, sort_keys=True))
    return path


def peak_rss_mb() -> float | None:
    """Peak resident memory of this process so far, in MiB (None where the OS does not say)."""
    try:
        import resource
    except ImportError:  # not on POSIX
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 * 1024) if sys.platform == "darwin" else peak / 1024  # bytes on macOS, KiB on Linux


def progress(iterable=None, *, total=None, desc: str = "", disable: bool | None = None):
    """A tqdm progress bar on stderr (disabled when stderr is not a terminal unless forced)."""
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=desc, file=sys.stderr, disable=disable, dynamic_ncols=True)


def fail(message: str, code: int = 2) -> int:
    """Print an error line to stderr and return the exit code to use."""
    print(f"jaxslam: error: {message}", file=sys.stderr)
    return code


class StopOnInterrupt:
    """Turn the first Ctrl-C (SIGINT) into a request to stop at the next step boundary.

    A long command calls the instance (``stop()`` -> bool) between steps; when it is True the
    command ends its loop, writes every output for the work done so far and says
    ``"interrupted": true`` in ``summary.json``. A second Ctrl-C interrupts at once
    (``KeyboardInterrupt``), as without the handler. The previous handler is restored on exit; off
    the main thread (where signals cannot be caught) it does nothing.
    """

    def __init__(self) -> None:
        self.requested = False
        self._previous = None

    def __call__(self) -> bool:
        return self.requested

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(
            "jaxslam: interrupted: stopping after the current step and writing the outputs "
            "(Ctrl-C again to abort)",
            file=sys.stderr,
            flush=True,
        )

    def __enter__(self) -> StopOnInterrupt:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
