"""Checks shared by every command on values it did not produce itself.

- :func:`check_number`: a command-line number within its range (finite, bounded) before any work;
  the bounds (:data:`MAX_SEED`, :data:`MAX_WORKERS`, :data:`MAX_FRAMES`, …) keep a typo such as
  ``--sampling 1000000000`` from exhausting memory or disk;
- :func:`check_finite`: points or numbers read from a file hold no NaN or infinity;
- :func:`sequence_key` and :func:`member_path`: names read from files (sequence ids, shard file
  names) cannot point outside the folder they belong to;
- :func:`files_identity`: the identity (name, size, mtime) of input files, the key under which a
  resumed job may reuse what it computed from them.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from kittiodom.errors import InputError

MAX_SEED = 2**32 - 1
"""Largest seed any command accepts (NumPy and torch seed with 32-bit words)."""
MAX_WORKERS = 256
"""Most worker processes any command starts."""
MAX_FRAMES = 100_000
"""Most frames one simulated sequence may hold (KITTI's longest has 4661)."""
MAX_AZIMUTH_STEPS = 36_000
"""Most columns a simulated revolution may hold (0.01°; the HDL-64E has 2000)."""
MAX_SAMPLED_POINTS = 1_000_000
"""Most points one prepared frame may hold (a KITTI scan has about 120 000)."""


def check_number(name: str, value, lo: float | None = None, hi: float | None = None, integer: bool = False,
                 where: object = None):
    """``value`` as an int (``integer``) or a finite float within ``[lo, hi]``; an :class:`InputError`
    naming ``name`` and its valid range otherwise (strings from the command line are converted)."""
    kind = "an integer" if integer else "a finite number"
    bounds = ("" if lo is None else f" >= {lo}") + ("" if lo is None or hi is None else " and")
    bounds += "" if hi is None else f" <= {hi}"
    try:
        if integer:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            number = int(value) if not isinstance(value, str) else int(value.strip())
        else:
            number = float(value)
            if not math.isfinite(number):
                raise ValueError
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{name} must be {kind}{bounds}, not {value!r}", where) from None
    if (lo is not None and number < lo) or (hi is not None and number > hi):
        raise InputError(f"{name} must be {kind}{bounds}, not {value!r}", where)
    return number


def check_finite(values: np.ndarray, what: str, where: object = None) -> np.ndarray:
    """``values`` if every entry is finite; an :class:`InputError` counting the bad rows otherwise."""
    values = np.asarray(values)
    finite = np.isfinite(values)
    if finite.all():
        return values
    rows = finite.reshape(len(values), -1).all(axis=1) if values.ndim > 1 else finite
    bad = int((~rows).sum())
    raise InputError(f"{what}: {bad} of {len(rows)} entries hold NaN or infinite values", where)


SEQUENCE_PATTERN = re.compile(r"\d{1,4}")


def sequence_key(value, where: object = None) -> str:
    """A sequence id read from a file (``metrics.json``, ``run.json``, a shard index): digits only,
    so that it can name files (``09.txt``, ``plots/09_*.png``) without leaving their folder."""
    text = str(value)
    if not SEQUENCE_PATTERN.fullmatch(text):
        raise InputError(f"invalid sequence id {text[:60]!r} (expected digits, e.g. 09)", where)
    return text


NAME_PATTERN = re.compile(r"[A-Za-z0-9_.+-]+")


def member_path(folder: str | os.PathLike, name, what: str, where: object = None) -> Path:
    """``folder / name`` for a file name read from a file; an :class:`InputError` unless ``name`` is
    one plain component (letters, digits, ``_ . + -``; not ``.`` or ``..``), which keeps it inside ``folder``."""
    text = str(name)
    if not NAME_PATTERN.fullmatch(text) or text in (".", ".."):
        raise InputError(f"{what} {text[:80]!r} is not a plain file name inside {folder}", where)
    return Path(folder) / text


def files_identity(paths: Iterable[str | os.PathLike]) -> str:
    """SHA-256 over ``name size mtime_ns`` of each file (``missing`` for an absent one): it changes
    when a file is replaced, grown, truncated or touched, without reading any content."""
    digest = hashlib.sha256()
    for p in paths:
        p = Path(p)
        try:
            st = p.stat()
            digest.update(f"{p.name} {st.st_size} {st.st_mtime_ns}\n".encode())
        except FileNotFoundError:
            digest.update(f"{p.name} missing\n".encode())
    return digest.hexdigest()
