"""Where the real (third-party) data lives.

The data are never copied into the repository. They are found under ``$JAXSLAM_DATA`` when it is
set, otherwise under ``../shared/data`` relative to the repository root (and then relative to the
current directory). :func:`data_path` returns the path of one file or folder and raises
:class:`~jaxslam.errors.DataNotFoundError` with the searched locations when it is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

from jaxslam.errors import DataNotFoundError

__all__ = ["data_root", "data_path", "data_available", "require_data"]

_ENV = "JAXSLAM_DATA"
_REQUIRE_ENV = "JAXSLAM_REQUIRE_DATA"


def _candidates() -> list[Path]:
    env = os.environ.get(_ENV)
    if env:
        return [Path(env).expanduser()]
    repo = Path(__file__).resolve().parent.parent
    return [repo.parent / "shared" / "data", Path.cwd().parent / "shared" / "data"]


def data_root() -> Path:
    """The data folder: ``$JAXSLAM_DATA`` or ``../shared/data`` (first that exists)."""
    cands = _candidates()
    for c in cands:
        if c.is_dir():
            return c.resolve()
    raise DataNotFoundError(
        f"no data folder found; looked in {', '.join(map(str, cands))} (set ${_ENV})"
    )


def data_path(*parts: str) -> Path:
    """Path of a file or folder inside the data root, e.g. ``data_path("ekf", "utias_mrclam")``.

    Raises:
        DataNotFoundError: the data root or the named entry does not exist.
    """
    p = data_root().joinpath(*parts)
    if not p.exists():
        raise DataNotFoundError(
            f"data file not found: {p} (data root from ${_ENV} or ../shared/data)"
        )
    return p


def data_available(*parts: str) -> bool:
    """Whether :func:`data_path` would succeed."""
    try:
        data_path(*parts)
    except DataNotFoundError:
        return False
    return True


def require_data() -> bool:
    """True when ``$JAXSLAM_REQUIRE_DATA`` asks that missing data fail rather than skip (CI)."""
    return os.environ.get(_REQUIRE_ENV, "").strip().lower() in {"1", "true", "yes"}
