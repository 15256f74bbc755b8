"""Helpers shared by the CLI subcommands: output folder, summary.json, progress bars, errors.

The contract every subcommand keeps (tested for all of them in ``tests/cli/test_contract.py``):

- ``--out DIR`` is a folder, created by :func:`prepare_out` only after the inputs were checked;
  a folder whose ``summary.json`` was written by another command is refused (``ConfigError``)
  unless ``--force`` is given; the same command may write into its own folder again.
- :func:`write_summary` writes ``summary.json`` with the keys ``command``, ``version``, ``inputs``,
  ``outputs`` (``[{"path": name relative to DIR, "kind": ...}]``: every file written, summary.json
  excluded), ``time_s``, ``peak_rss_mb`` and the command's metrics, then prints the one closing
  line ``jaxslam COMMAND: wrote N files to DIR (a, b, ...)``.
- A missing input file is :class:`~jaxslam.errors.DataFileNotFoundError`, checked by
  :func:`require_file` before JAX is imported.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from jaxslam.errors import ConfigError
from jaxslam.io.atomic import write_text_atomic

__all__ = [
    "prepare_out",
    "check_out",
    "write_summary",
    "outputs_list",
    "require_file",
    "command_name",
    "remove_created_folders",
    "contract_problems",
    "progress",
    "CountBar",
    "StageBar",
    "fail",
    "to_jsonable",
    "StopOnInterrupt",
    "peak_rss_mb",
]

# file kind by suffix; a command names the kind itself where the suffix says too little
_KINDS = {
    ".png": "picture",
    ".csv": "table",
    ".tum": "trajectory",
    ".g2o": "graph",
    ".pgm": "map",
    ".yaml": "map",
    ".npz": "recording",
    ".json": "data",
    ".log": "log",
}

# folders created by prepare_out in this process (outermost first), removed again by
# remove_created_folders when the command fails before writing anything into them
_created: list[Path] = []
# perf_counter() when main() dispatched the current command (None outside main)
_started: float | None = None

_NOT_ARGS = ("func", "out", "force", "command_name")


def command_name(args: Any = None) -> str | None:
    """``"slam"``, ``"lidar record"``...: set on every subcommand's parser by :mod:`jaxslam.cli.main`."""
    return getattr(args, "command_name", None)


def start_command() -> None:
    """Mark the start of a command (``time_s`` in its summary counts from here); forget folders."""
    global _started
    _started = time.perf_counter()
    _created.clear()


def require_file(
    path: str | Path | None, what: str = "file", *, folder: bool = False
) -> Path | None:
    """Check that an input exists (before anything heavy is imported); return it as a Path.

    Raises:
        DataFileNotFoundError: the file (or folder) does not exist.
    """
    from jaxslam.errors import DataFileNotFoundError

    if path is None:
        return None
    p = Path(path)
    ok = p.is_dir() if folder else p.exists()
    if not ok:
        raise DataFileNotFoundError(p, f"{what} does not exist")
    return p


def check_out(out: str | Path, command: str | None = None, force: bool = False) -> Path:
    """Refuse an output folder that cannot be written (a file, another command's folder) without
    creating anything; return it as a Path.

    Raises:
        ConfigError: ``out`` is a file, or ``out/summary.json`` was written by another command and
            ``force`` is False.
    """
    from jaxslam.errors import ConfigError

    p = Path(out)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"--out {p}: exists and is not a folder (--out takes a folder)")
    summary = p / "summary.json"
    if command is not None and not force and summary.is_file():
        try:
            other = json.loads(summary.read_text()).get("command")
        except (OSError, ValueError, AttributeError):
            other = None
        if other != command:
            who = f"`jaxslam {other}`" if other else "another command (summary.json names none)"
            raise ConfigError(
                f"--out {p}: the folder holds the outputs of {who}; choose another folder, or "
                f"pass --force to let `jaxslam {command}` write into it"
            )
    return p


def prepare_out(out: str | Path, args: Any = None) -> Path:
    """Check (:func:`check_out`) and create the output folder (and parents); return it as a Path.

    Call it once the inputs were read and checked, so that a failing command leaves no folder.
    """
    p = check_out(out, command_name(args), bool(getattr(args, "force", False)))
    missing = [a for a in (p, *p.parents) if not a.exists()]
    p.mkdir(parents=True, exist_ok=True)
    _created.extend(reversed(missing))
    return p


def remove_created_folders() -> None:
    """Remove the folders :func:`prepare_out` created for a command that then failed, where they
    are still empty (innermost first; a folder holding anything is kept)."""
    for d in reversed(_created):
        try:
            d.rmdir()
        except OSError:
            break  # not empty (or gone): keep it and its parents
    _created.clear()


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


def outputs_list(outputs: Iterable[str | tuple[str, str]]) -> list[dict[str, str]]:
    """``["map.pgm", ("scans.npz", "recording")]`` -> ``[{"path", "kind"}]`` (kind from the suffix
    where not given)."""
    rows = []
    for o in outputs:
        name, kind = (o, None) if isinstance(o, (str, Path)) else o
        name = str(name)
        rows.append({"path": name, "kind": kind or _KINDS.get(Path(name).suffix.lower(), "file")})
    return rows


def write_summary(
    out: str | Path,
    summary: dict[str, Any],
    args: Any = None,
    *,
    inputs: dict[str, Any] | None = None,
    outputs: Iterable[str | tuple[str, str]] = (),
    note: str | None = None,
) -> Path:
    """Write ``summary.json`` into ``out`` and print the command's closing line; return its path.

    Adds the keys every command's summary has: ``command`` and the options (``inputs``: every
    parsed option but ``--out``/``--force``, updated with ``inputs``) from ``args``, ``version``,
    ``outputs`` (the files written into ``out``, paths relative to it, summary.json excluded),
    ``time_s`` (wall time since the command started, unless the command reports its own) and
    ``peak_rss_mb``. ``note`` (the headline figures, a capacity that was hit) ends the closing line.
    """
    from jaxslam import __version__

    out = Path(out)
    path = out / "summary.json"
    command = command_name(args)
    opts = {} if args is None else {
        k: v for k, v in vars(args).items()
        if k not in _NOT_ARGS and not k.startswith("_") and k != "command" and not k.endswith("_command")
    }  # fmt: skip
    opts.update(inputs or {})
    rows = outputs_list(outputs)
    wall = None if _started is None else time.perf_counter() - _started
    data = {
        "command": command,
        "version": __version__,
        "inputs": opts,
        "outputs": rows,
        "time_s": wall,
        "peak_rss_mb": peak_rss_mb(),
    }
    for k, v in summary.items():
        if k in ("command", "version", "inputs", "outputs"):
            raise ConfigError(f"summary key {k!r} is set by write_summary")
        if k != "time_s" or v is not None:
            data[k] = v
    data = to_jsonable(data)
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")
    names = ", ".join(r["path"] for r in rows)
    n = len(rows)
    line = f"jaxslam {command or 'command'}: wrote {n} file{'' if n == 1 else 's'} to {out}"
    line += f" ({names})" if names else ""
    print(line + (f"; {note}" if note else ""), flush=True)
    return path


_COMMON_KEYS = {"command": str, "version": str, "inputs": dict, "outputs": list, "time_s": (int, float),
                "peak_rss_mb": (int, float)}  # fmt: skip


def closing_problems(stdout: str, out: str | Path, command: str) -> list[str]:
    """What a command's printed closing line breaks of the contract (empty when it keeps it):
    exactly one line ``jaxslam COMMAND: wrote N file(s) to OUT (...)`` naming every output that
    ``OUT/summary.json`` lists."""
    listed = [o["path"] for o in json.loads((Path(out) / "summary.json").read_text())["outputs"]]
    closing = [ln for ln in stdout.splitlines() if ln.startswith(f"jaxslam {command}: ")]
    if len(closing) != 1:
        return [f"{len(closing)} closing lines, not 1: {closing!r}"]
    n = len(listed)
    head = f"jaxslam {command}: wrote {n} file{'s' * (n != 1)} to {out} ("
    bad = [] if closing[0].startswith(head) else [f"closing line does not start {head!r}"]
    return bad + [f"closing line does not name {p}" for p in listed if p not in closing[0]]


def contract_problems(out: str | Path, command: str, others: Iterable[str] = ()) -> list[str]:
    """What a command's output folder breaks of the contract (empty when it keeps it).

    Checks ``out/summary.json``: the common keys and their types, ``command``, every listed output
    a non-empty file, nothing else in the folder but summary.json and ``others`` (files that were
    there before). The closing line is the caller's to check (it went to stdout).
    """
    out = Path(out)
    try:
        s = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError) as e:
        return [f"summary.json unreadable: {e}"]
    bad = [
        f"{k}: {s.get(k)!r} is not {t}"
        for k, t in _COMMON_KEYS.items()
        if not isinstance(s.get(k), t)
    ]
    if s.get("command") != command:
        bad.append(f"command is {s.get('command')!r}, not {command!r}")
    listed = []
    for o in s.get("outputs") or []:
        if not (isinstance(o, dict) and set(o) == {"path", "kind"} and o["kind"]):
            bad.append(f"output entry {o!r} is not {{path, kind}}")
            continue
        listed.append(o["path"])
        f = out / o["path"]
        if not (f.is_file() and f.stat().st_size > 0):
            bad.append(f"listed output {o['path']} is missing or empty")
    if not listed:
        bad.append("no outputs listed")
    known = {*(Path(p).name for p in listed if not Path(p).is_absolute()), "summary.json", *others}
    bad += [
        f"{f.name} is in the folder but not listed" for f in out.iterdir() if f.name not in known
    ]
    return bad


def peak_rss_mb() -> float | None:
    """Peak resident memory of this process so far, in MiB (None where the OS does not say)."""
    try:
        import resource
    except ImportError:  # not on POSIX
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return (
        peak / (1024 * 1024) if sys.platform == "darwin" else peak / 1024
    )  # bytes on macOS, KiB on Linux


def progress(
    iterable=None, *, total=None, desc: str = "", disable: bool | None = None, bar_format=None
):
    """A tqdm progress bar on stderr (disabled when stderr is not a terminal unless forced)."""
    from tqdm.auto import tqdm

    return tqdm(
        iterable,
        total=total,
        desc=desc,
        file=sys.stderr,
        disable=disable,
        dynamic_ncols=True,
        bar_format=bar_format,
    )


class CountBar:
    """A progress bar fed by a pipeline's ``callback(name, done, total)``: the first call for a
    ``name`` (a filter, a stage) opens its bar in a "compiling" step, a second ``done == 0`` ends
    that step, later calls move the bar to ``done``. A bar closes when the next name starts or on
    :meth:`close`."""

    def __init__(self, desc: str) -> None:
        self.desc = desc
        self.bar = None
        self.name = None
        self.t0 = time.perf_counter()

    def __call__(self, name: str, done: int, total: int) -> None:
        if name != self.name or self.bar is None:
            self.close()
            self.name = name
            self.bar = progress(total=total, desc=f"{self.desc} {name}: compiling")
            self.t0 = time.perf_counter()
            return
        if done == 0:
            self.bar.set_description(
                f"{self.desc} {name} (compiled in {time.perf_counter() - self.t0:.1f} s)"
            )
            self.bar.refresh()
            return
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class StageBar:
    """A progress bar over a command's named stages (known count): ``bar(stage)`` marks the previous
    stage done and shows ``stage``; :meth:`close` marks the last one done."""

    def __init__(self, desc: str, stages) -> None:
        self.desc = desc
        self.stages = list(stages)
        self.bar = progress(
            total=len(self.stages),
            desc=desc,
            bar_format="{desc} |{bar:20}| stage {n_fmt}/{total_fmt} [{elapsed}]",
        )
        self.started = 0

    def __call__(self, stage: str) -> None:
        if self.started:
            self.bar.update(1)
        self.started += 1
        self.bar.set_description(f"{self.desc}: {stage}")
        self.bar.refresh()

    def close(self) -> None:
        if self.started and self.bar.n < self.bar.total:
            self.bar.update(1)
        self.bar.close()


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
