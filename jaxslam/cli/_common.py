"""Helpers shared by the CLI subcommands: output folder, summary.json, progress bars, errors."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["prepare_out", "write_summary", "progress", "fail", "to_jsonable"]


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
    data = to_jsonable(summary)
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    print(json.dumps(data, sort_keys=True))
    return path


def progress(iterable=None, *, total=None, desc: str = "", disable: bool | None = None):
    """A tqdm progress bar on stderr (disabled when stderr is not a terminal unless forced)."""
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=desc, file=sys.stderr, disable=disable, dynamic_ncols=True)


def fail(message: str, code: int = 2) -> int:
    """Print an error line to stderr and return the exit code to use."""
    print(f"jaxslam: error: {message}", file=sys.stderr)
    return code
