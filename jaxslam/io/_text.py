"""Validated reading of whitespace- or comma-separated numeric tables (host side)."""

from __future__ import annotations

import gzip
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from jaxslam.errors import DataFileNotFoundError, DataFormatError

__all__ = ["open_text", "iter_lines", "read_table", "parse_floats"]


def open_text(path: str | Path):
    """Open a text file, transparently gunzipping ``*.gz``. Missing file -> DataFormatError."""
    path = Path(path)
    if not path.is_file():
        raise DataFileNotFoundError(path)
    if path.suffix == ".gz":
        return gzip.open(path, "rt", encoding="utf-8", errors="replace")
    return open(path, encoding="utf-8", errors="replace")


def iter_lines(path: str | Path, comment: str = "#") -> Iterator[tuple[int, str]]:
    """Yield ``(line_number, stripped_line)`` of the non-empty, non-comment lines."""
    with open_text(path) as f:
        try:
            for i, raw in enumerate(f, start=1):
                s = raw.strip()
                if not s or (comment and s.startswith(comment)):
                    continue
                yield i, s
        except (OSError, EOFError) as e:  # truncated gzip etc.
            raise DataFormatError(path, None, f"cannot read: {e}") from e


def parse_floats(tokens: list[str], path, line: int, what: str = "value") -> list[float]:
    """Parse tokens to finite floats, else DataFormatError naming file, line and token."""
    out = []
    for k, t in enumerate(tokens):
        try:
            v = float(t)
        except ValueError:
            raise DataFormatError(path, line, f"{what} {k + 1} is not a number: {t!r}") from None
        if not math.isfinite(v):
            raise DataFormatError(path, line, f"{what} {k + 1} is not finite: {t!r}")
        out.append(v)
    return out


def read_table(
    path: str | Path,
    ncols: int,
    *,
    comment: str = "#",
    delimiter: str | None = None,
    skip_header_lines: int = 0,
    min_rows: int = 1,
) -> np.ndarray:
    """Read a numeric table with exactly ``ncols`` finite values per row (float64 array).

    Raises:
        DataFormatError: missing file, wrong column count, non-numeric or non-finite value, or
            fewer than ``min_rows`` rows; the message names the file and the line.
    """
    rows = []
    for i, s in iter_lines(path, comment):
        if i <= skip_header_lines:
            continue
        toks = s.split(delimiter) if delimiter else s.split()
        toks = [t.strip() for t in toks]
        if len(toks) != ncols:
            raise DataFormatError(path, i, f"expected {ncols} columns, found {len(toks)}")
        rows.append(parse_floats(toks, path, i))
    if len(rows) < min_rows:
        raise DataFormatError(
            path, None, f"expected at least {min_rows} data rows, found {len(rows)}"
        )
    return np.asarray(rows, dtype=np.float64).reshape(-1, ncols)
