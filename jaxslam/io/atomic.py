"""Atomic file output: write to a temporary file beside the target, then rename it into place.

An interrupted run (Ctrl-C, a kill, a full disk) leaves either the previous file or the complete
new one, never a truncated ``map.pgm``, ``summary.json`` or checkpoint: ``os.replace`` within one
folder is atomic on POSIX and Windows.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_path", "write_text_atomic", "write_bytes_atomic"]


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write instead of ``path``; on normal exit it replaces ``path``.

    The temporary file lives in the target's folder (so the rename never crosses file systems) and
    keeps the target's suffix (so writers that choose a format or add an extension by suffix, such
    as ``savefig`` and ``np.savez``, behave as for the target). On an exception it is removed and
    ``path`` is left as it was.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(
        dir=path.parent, prefix=f".{path.name}.", suffix=f".part{path.suffix}"
    )
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def write_text_atomic(path: str | Path, text: str) -> Path:
    """``Path.write_text`` that never leaves a partial file."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """``Path.write_bytes`` that never leaves a partial file."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)
