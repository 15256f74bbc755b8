"""Named exceptions raised at the host-side boundary (file readers, drivers, CLI, constructors).

Kernels under ``jit`` never raise: they report problems in their result/info pytrees, and the
host-side wrappers turn those reports into these exceptions when asked to.
"""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "JaxSlamError",
    "DataFormatError",
    "DataNotFoundError",
    "DataFileNotFoundError",
    "CheckpointError",
    "ConfigError",
    "ConvergenceError",
    "RPLidarError",
    "RPLidarTimeout",
    "RPLidarProtocolError",
    "PlanningError",
]


class JaxSlamError(Exception):
    """Base class of every exception that jaxslam raises on purpose."""


class DataFormatError(JaxSlamError, ValueError):
    """A file (or stream) does not hold what its format promises.

    Attributes:
        path: the file that was being read (``None`` for in-memory streams).
        line: 1-based line number of the offending record (``None`` when not line-based).
        reason: what was wrong, in words.
    """

    def __init__(self, path: str | Path | None, line: int | None, reason: str):
        self.path = None if path is None else str(path)
        self.line = line
        self.reason = reason
        where = self.path if self.path is not None else "<stream>"
        if line is not None:
            where = f"{where}:{line}"
        super().__init__(f"{where}: {reason}")


class DataNotFoundError(JaxSlamError, FileNotFoundError):
    """A data file that a loader, test or benchmark needs is absent."""


class DataFileNotFoundError(DataFormatError, DataNotFoundError):
    """A file or folder that was named (on the command line, in a call) does not exist: the one
    error for a missing input, at every reader and every CLI command.

    Both a :class:`DataFormatError` (``path`` set, ``line`` None; the message is
    ``"PATH: file does not exist"``) and a :class:`DataNotFoundError` (hence a
    ``FileNotFoundError``). ``jaxslam.io.utias.DataFileNotFoundError`` is the same situation's
    older name in the EKF loaders.
    """

    def __init__(self, path: str | Path, reason: str = "file does not exist"):
        super().__init__(path, None, reason)


class CheckpointError(DataFormatError):
    """A model checkpoint is truncated, of another schema version, or inconsistent with itself."""

    def __init__(self, path: str | Path | None, reason: str):
        super().__init__(path, None, reason)


class ConfigError(JaxSlamError, ValueError):
    """A configuration or parameter value is invalid (e.g. a non-positive noise, zero capacity)."""


class ConvergenceError(JaxSlamError, RuntimeError):
    """A solver did not converge and the caller asked for an exception (``throw=True``)."""


class RPLidarError(JaxSlamError):
    """Base class of RPLIDAR driver errors."""


class RPLidarTimeout(RPLidarError, TimeoutError):
    """The device did not send what was expected in time."""


class RPLidarProtocolError(RPLidarError):
    """The device sent bytes that do not follow the protocol."""


class PlanningError(JaxSlamError, ValueError):
    """A path query failed; ``reason`` says which way (see ``PlanningError.REASONS``).

    Attributes:
        reason: ``start_outside``, ``goal_outside``, ``start_blocked``, ``goal_blocked`` or
            ``unreachable``.
        detail: the cell, point or map that failed, in words.
    """

    REASONS = ("start_outside", "goal_outside", "start_blocked", "goal_blocked", "unreachable")

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)
