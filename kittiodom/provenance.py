"""Provenance: what made a result — the command line, package versions, file checksums — and
the one conversion of result values to JSON.

Every command records its provenance through these functions, so that run files, manifests,
checkpoints and reports all describe a run the same way.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import shlex
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

PACKAGES = ("kittiodom", "numpy", "scipy", "pandas", "matplotlib", "open3d", "kiss-icp", "torch", "fpsample",
            "pypatchworkpp", "h5py", "genz-icp", "small-gicp", "kiss-slam", "map-closures")
"""The packages whose versions a result depends on (the sampled clouds on fpsample and Patchwork++; the
optional systems' estimates on theirs: ``—`` where one is not installed)."""

_PROGRAM_NAMES = ("__main__.py", "kittiodom", "cli.py")


def current_command() -> list[str]:
    """The running process's command line, its program shown as ``kittiodom``."""
    return ["kittiodom", *sys.argv[1:]] if sys.argv else ["kittiodom"]


def invoked_as_kittiodom() -> bool:
    """Whether this process runs the ``kittiodom`` program (``kittiodom …``, ``python -m kittiodom …``),
    not kittiodom's functions called from another program (a script, a test runner)."""
    return bool(sys.argv) and "kittiodom" in sys.argv[0]


def command_line(argv: list[str] | None) -> str:
    """A recorded argv as one shell command line, the program shown as ``kittiodom`` (``—`` if none)."""
    if not argv:
        return "—"
    args = [str(a) for a in argv]
    if Path(args[0]).name in _PROGRAM_NAMES or args[0].endswith(("kittiodom", "kittiodom/__main__.py")):
        args = args[1:]
    return "kittiodom " + shlex.join(args)


def package_versions(packages: tuple[str, ...] = PACKAGES) -> dict[str, str]:
    """Versions of Python and of ``packages`` (``—`` for one that is not installed)."""
    out = {"python": platform.python_version()}
    for name in packages:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            if name == "kittiodom":
                from kittiodom import __version__

                out[name] = __version__
            else:
                out[name] = "—"
    return out


HEADER_KEYS = ("kind", "program", "version", "created", "command", "versions")
"""The keys of :func:`header`, the one provenance record every command writes."""


def header(kind: str, command: list[str] | None = None) -> dict[str, Any]:
    """The provenance header of an output, the same keys with the same meaning for every command.

    ``kind`` names the output (``kittiodom-evaluate``, ``kittiodom-shards``, …); ``version`` is
    kittiodom's; ``created`` the UTC time in ISO 8601 (seconds); ``command`` the argv that made
    it, its program shown as ``kittiodom`` (default: this process's, :func:`current_command`);
    ``versions`` those of Python and of :data:`PACKAGES`. Outputs store it under ``"provenance"``.
    """
    import datetime

    from kittiodom import __version__

    return {
        "kind": kind,
        "program": "kittiodom",
        "version": __version__,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": [str(a) for a in (command if command is not None else current_command())],
        "versions": package_versions(),
    }


def read_header(record: Any, path: str | os.PathLike) -> dict[str, Any]:
    """The provenance header stored in ``record`` (an output's parsed JSON) read from ``path``.

    Raises :class:`~kittiodom.errors.InputError` naming ``path`` when it has none or it lacks a key.
    """
    from kittiodom.errors import InputError

    head = record.get("provenance") if isinstance(record, dict) else None
    if not isinstance(head, dict):
        raise InputError("no provenance header (written by another program, or by an older kittiodom)", path)
    missing = [k for k in HEADER_KEYS if k not in head]
    if missing:
        raise InputError(f"provenance header lacks {', '.join(missing)}", path)
    return head


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sha256_json(value: Any) -> str:
    """Hex SHA-256 of ``value`` as canonical JSON (sorted keys): a key for a configuration."""
    return hashlib.sha256(json.dumps(jsonable(value), sort_keys=True).encode()).hexdigest()


def jsonable(value: Any) -> Any:
    """``value`` as plain JSON data, the one conversion every JSON file of kittiodom goes through.

    numpy arrays and scalars become lists and Python numbers, paths strings, tuples lists,
    NaN and infinities ``None`` (JSON has no such numbers); dataclasses their fields; any
    other object its ``str``. Dict keys become strings the way :func:`json.dumps` writes them
    (``True`` → ``"true"``, ``1.5`` → ``"1.5"``), so that ``json.dumps(jsonable(v))`` is
    ``json.dumps(v)`` for any ``v`` that :mod:`json` can write and that holds only finite numbers.
    """
    import dataclasses

    if isinstance(value, dict):
        return {_key(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, bool) or value is None or isinstance(value, (str, int)):
        return value
    if isinstance(value, float):  # np.float64 too (a float subclass): made a plain float
        return float(value) if math.isfinite(value) else None
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return jsonable(dataclasses.asdict(value))
    if type(value).__module__ == "numpy" and hasattr(value, "tolist"):
        return jsonable(value.tolist())
    return str(value)


def _key(key: Any) -> str:
    """A dict key as :func:`json.dumps` writes it (numpy scalars as their Python values)."""
    if type(key).__module__ == "numpy" and hasattr(key, "item"):
        key = key.item()
    if isinstance(key, str):
        return key
    if key is True or key is False or key is None:
        return json.dumps(key)
    if isinstance(key, int):
        return int.__repr__(key)
    if isinstance(key, float):
        if math.isnan(key):
            return "NaN"
        return float.__repr__(key) if math.isfinite(key) else ("Infinity" if key > 0 else "-Infinity")
    return str(key)
