"""The ``kittiodom`` command: a thin dispatcher over ``kittiodom.app.commands.<name>`` modules.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args)``,
and imports its heavy dependencies (open3d, torch, matplotlib) inside ``run`` only, so that
start-up stays fast.
"""

from __future__ import annotations

import os
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import argparse


# everything else is imported inside the functions, under main()'s handling of Ctrl-C and missing packages

COMMANDS = ("simulate", "simkitti", "prepare", "train", "train_temporal", "train_refine", "evaluate", "register",
            "estimators", "report", "demo")


def _available_commands() -> list[str]:
    import importlib.util

    return [name for name in COMMANDS if importlib.util.find_spec(f"kittiodom.app.commands.{name}") is not None]


def build_parser() -> argparse.ArgumentParser:
    import argparse
    import importlib

    from kittiodom import __version__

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


def one_line(text: str) -> str:
    """An error message as one line: an error re-raised from a worker process (torch's DataLoader
    puts the worker's traceback into the message) keeps only the original error's own line; a
    library's colour codes and boilerplate are left out (:func:`kittiodom.errors.clean_message`)."""
    from kittiodom.errors import clean_message

    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if any(line.startswith("Original Traceback") for line in lines):
        last = lines[-1]
        text = last.split(": ", 1)[1] if last.split(": ", 1)[0].endswith("Error") else last
    return clean_message(text) or text


def final_path(path: str) -> str:
    """The path the user named for a path inside a staging folder or file (``.OUT.tmp-x/a`` → ``OUT/a``,
    ``.best.pt.tmp-x`` → ``best.pt``): what an error about writing it should name."""
    import re

    parts = os.path.normpath(str(path)).split(os.sep)
    return os.sep.join(re.sub(r"^\.(.+)\.(?:tmp|old)-[^/]*$", r"\1", part) for part in parts)


def os_error_text(exc: OSError) -> str:
    """``PATH: cannot write: Read-only file system`` for an operating-system error (EROFS, EPERM, ENOSPC …)."""
    import errno

    path = exc.filename if exc.filename is not None else getattr(exc, "filename2", None)
    path = final_path(os.fsdecode(path)) if isinstance(path, (str, bytes, os.PathLike)) else path
    reason = exc.strerror or (errno.errorcode.get(exc.errno or 0) if exc.errno else None) or one_line(str(exc))
    hint = {errno.ENOSPC: " (free some space or choose another folder)", errno.EROFS: " (choose a writable folder)",
            errno.EACCES: " (no permission; choose another folder)",
            errno.EPERM: " (not permitted: an immutable file or folder?)"}.get(exc.errno or -1, "")
    return f"{path}: {reason}{hint}" if path is not None else f"{reason}{hint}"


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns the exit code (2: bad input, 1: the environment, 130: interrupted).

    A missing or broken dependency (an ``ImportError`` of a package kittiodom declares) is one line
    naming the package and its install command, exit 1; a Ctrl-C is one line ``interrupted``, exit
    130, also when a library turned it into another error (pybind11's ``initialization failed``).
    """
    try:
        return _main(argv)
    except KeyboardInterrupt:  # also while starting up, before a command runs
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `kittiodom estimators --json | head`: the reader has all it wanted
        _silence_stdout()
        return 0
    except Exception as exc:
        from kittiodom.errors import interrupted, missing_dependency

        if interrupted(exc):
            print("interrupted", file=sys.stderr)
            return 130
        message = missing_dependency(exc) if isinstance(exc, ImportError) else None
        if message is None:
            raise
        print(f"error: {message}", file=sys.stderr)
        return 1


def _silence_stdout() -> None:
    """Point stdout at /dev/null so that the interpreter's final flush to a closed pipe stays quiet."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def joined_values(argv: list[str]) -> list[str]:
    """``--frames -1:5`` as ``--frames=-1:5``: a value that starts like a negative number or range
    reaches its option (and its range check) instead of argparse's "expected one argument"."""
    import re

    negative = re.compile(r"-\d[\d.:eE+-]*")
    out: list[str] = []
    for token in argv:
        if out and out[-1].startswith("--") and "=" not in out[-1] and negative.fullmatch(token):
            out[-1] = f"{out[-1]}={token}"
        else:
            out.append(token)
    return out


def _main(argv: list[str] | None = None) -> int:
    from kittiodom.errors import KittiodomError, interrupted

    parser = build_parser()
    args = parser.parse_args(joined_values(sys.argv[1:] if argv is None else list(argv)))
    args._argv = ["kittiodom", *(sys.argv[1:] if argv is None else argv)]  # provenance, also in-process
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        code = args._run(args)
    except KittiodomError as exc:
        print(f"error: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        raise  # handled by main: not an error of the environment
    except OSError as exc:  # the environment, not the input: a read-only, immutable or full output folder
        print(f"error: {os_error_text(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a library that turned a Ctrl-C into its own error
        if not interrupted(exc):
            raise
        print("interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
