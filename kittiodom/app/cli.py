"""The ``kittiodom`` command: a thin dispatcher over ``kittiodom.app.commands.<name>`` modules.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args)``,
and imports its heavy dependencies (open3d, torch, matplotlib) inside ``run`` only, so that
start-up stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from kittiodom import __version__
from kittiodom.errors import KittiodomError

COMMANDS = ("simulate", "simkitti", "prepare", "train", "train_temporal", "evaluate", "register", "estimators", "report", "demo")


def _available_commands() -> list[str]:
    return [name for name in COMMANDS if importlib.util.find_spec(f"kittiodom.app.commands.{name}") is not None]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kittiodom",
        description="KITTI LiDAR odometry toolkit: simulate, prepare, train, evaluate, report.",
    )
    parser.add_argument("--version", action="version", version=f"kittiodom {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _available_commands():
        module = importlib.import_module(f"kittiodom.app.commands.{name}")
        p = sub.add_parser(name.replace("_", "-"), help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args._argv = ["kittiodom", *(sys.argv[1:] if argv is None else argv)]  # provenance, also in-process
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        code = args._run(args)
    except KittiodomError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
