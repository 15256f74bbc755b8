"""Entry point of the ``jaxslam`` command: discovers the subcommand modules of this package.

Every subcommand parser gets, here and not in its module: its full name (``command_name``, e.g.
``"lidar record"``, written into ``summary.json``), ``--force`` where it has ``--out`` (write into
a folder another command wrote), and a help formatter that shows every option's default.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import textwrap
from collections.abc import Iterator

import jaxslam.cli as _pkg
from jaxslam import __version__
from jaxslam.errors import JaxSlamError

__all__ = ["build_parser", "main", "iter_commands"]

_EPILOG = (
    "Real data are read from $JAXSLAM_DATA (default: ../shared/data beside the repository). Every "
    "command with --out writes into that folder its files and summary.json (command, version, "
    "inputs, outputs, time_s, peak_rss_mb, metrics) and prints one closing line naming them."
)


# one example per subcommand, shown at the end of its --help ($JAXSLAM_DATA: the shared data)
EXAMPLES = {
    "demo": "jaxslam demo --seed 0 --out out/demo",
    "ekf": "jaxslam ekf --dataset sim --runs 100 --out out/ekf",
    "icp": "jaxslam icp $JAXSLAM_DATA/lidar/kitti00/000094.bin $JAXSLAM_DATA/lidar/kitti00/000095.bin "
    "--out out/icp",
    "lidar calibrate": "jaxslam lidar calibrate $JAXSLAM_DATA/rplidar/calibration_test1.csv --out out/calibrate",
    "lidar emulate": "jaxslam lidar emulate --world out/world/world.yaml --people 2 --out out/emulate",
    "lidar record": "jaxslam lidar record --port /dev/ttyUSB0 --scans 20 --out out/record",
    "lidar replay": "jaxslam lidar replay out/record --out out/replay",
    "loops": "jaxslam loops intel --out out/loops",
    "odometry": "jaxslam odometry $JAXSLAM_DATA/lidar/carmen2d/intel-corrected.log.gz --out out/odometry",
    "pcrnet eval": "jaxslam pcrnet eval --checkpoint out/pcrnet/checkpoint.npz --out out/pcrnet_eval",
    "pcrnet train": "jaxslam pcrnet train --width small --out out/pcrnet",
    "pgo": "jaxslam pgo $JAXSLAM_DATA/lidar/posegraph/intel.g2o --out out/pgo",
    "plan": "jaxslam plan out/slam/map.yaml --start 0 0 --goal 5 2 --out out/plan",
    "sim world": "jaxslam sim world --seed 3 --out out/world",
    "sim street": "jaxslam sim street --seed 0 --out out/street  # then: jaxslam slam out/street --reference --out out/slam3d",
    "slam": "jaxslam slam $JAXSLAM_DATA/lidar/radish/intel.clf.bz2 --out out/slam",
    "track": "jaxslam track --scenario vo-ma --runs 10 --out out/track",
}


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults shown after each option's help (not for flags, required options, or ``None``,
    whose meaning the help says in words); descriptions and epilogs keep their line breaks."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.required or action.default is None or action.nargs == 0:
            return action.help or ""
        return super()._get_help_string(action)


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def iter_commands(
    parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()
) -> Iterator[tuple[str, argparse.ArgumentParser]]:
    """Every leaf subcommand of ``parser`` as ``("lidar record", its parser)``."""
    subs = _subparsers(parser)
    if not subs and prefix:
        yield " ".join(prefix), parser
    for name, p in subs.items():
        yield from iter_commands(p, (*prefix, name))


def _wrap(text: str | None) -> str | None:
    """Fill the paragraphs of a description that carry no line breaks of their own (the help
    formatter keeps breaks, so that tables and examples stay as written)."""
    if not text:
        return text
    paras = text.strip("\n").split("\n\n")
    return "\n\n".join(
        p if "\n" in p else textwrap.fill(p, 90, break_on_hyphens=False) for p in paras
    )


def _finish(parser: argparse.ArgumentParser, name: str) -> None:
    parser.formatter_class = _HelpFormatter
    parser.description, parser.epilog = _wrap(parser.description), _wrap(parser.epilog)
    parser.set_defaults(command_name=name)
    if name in EXAMPLES:
        example = f"example:\n  {EXAMPLES[name]}"
        parser.epilog = f"{parser.epilog}\n\n{example}" if parser.epilog else example
    if any("--out" in a.option_strings for a in parser._actions) and not any(
        "--force" in a.option_strings for a in parser._actions
    ):
        parser.add_argument(
            "--force",
            action="store_true",
            help="write into --out even if another command's outputs (summary.json) are there",
        )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxslam",
        description="Differentiable laser/LiDAR SLAM estimators in JAX.",
        epilog=_wrap(_EPILOG),
        formatter_class=_HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"jaxslam {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(_pkg.__path__), key=lambda m: m.name):
        if info.name.startswith("_") or info.name == "main":
            continue
        mod = importlib.import_module(f"jaxslam.cli.{info.name}")
        if hasattr(mod, "register"):
            mod.register(sub)
    for p in _subparsers(parser).values():  # groups without an action of their own: lidar, sim
        p.formatter_class = _HelpFormatter
    for name, p in iter_commands(parser):
        _finish(p, name)
    return parser


def main(argv: list[str] | None = None) -> int:
    from jaxslam.cli import _common

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    _common.start_command()
    try:
        if (
            getattr(args, "out", None) is not None
        ):  # refuse another command's folder before any work
            _common.check_out(
                args.out, _common.command_name(args), bool(getattr(args, "force", False))
            )
        return int(args.func(args) or 0)
    except JaxSlamError as e:
        _common.remove_created_folders()
        print(f"jaxslam: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:
        _common.remove_created_folders()
        print(f"jaxslam: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
