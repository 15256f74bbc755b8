"""Entry point of the ``jaxslam`` command: discovers the subcommand modules of this package."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import jaxslam.cli as _pkg
from jaxslam.errors import JaxSlamError

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxslam", description="Differentiable laser/LiDAR SLAM estimators in JAX."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(_pkg.__path__), key=lambda m: m.name):
        if info.name.startswith("_") or info.name == "main":
            continue
        mod = importlib.import_module(f"jaxslam.cli.{info.name}")
        if hasattr(mod, "register"):
            mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except JaxSlamError as e:
        print(f"jaxslam: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:
        print(f"jaxslam: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
