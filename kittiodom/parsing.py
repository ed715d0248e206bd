"""Parsing of the small value formats the commands share: frame ranges and ``KEY=VALUE`` pairs.

(Sequence lists are parsed by :func:`kittiodom.dataset.parse_sequences`.)
"""

from __future__ import annotations

import re

from kittiodom.errors import InputError

OPEN_END = 1 << 62
"""The stop of an open frame range ``A:``."""


def parse_frame_range(text: str, option: str = "--frames", open_ended: bool = False,
                      min_frames: int = 1) -> tuple[int, int]:
    """``"A:B"`` → ``(A, B)``, frames ``A ≤ f < B``.

    With ``open_ended`` either side may be left out (``":B"``, ``"A:"``; a missing stop is
    :data:`OPEN_END`). Fewer than ``min_frames`` frames is an error.
    """
    pattern = r"\s*(\d*)\s*:\s*(\d*)\s*" if open_ended else r"\s*(\d+)\s*:\s*(\d+)\s*"
    m = re.fullmatch(pattern, str(text))
    if not m:
        example = "A:B (either may be left out)" if open_ended else "START:STOP, e.g. 0:300"
        raise InputError(f"{option}: expected {example}, not {text!r}")
    start = int(m.group(1) or 0)
    stop = int(m.group(2)) if m.group(2) else OPEN_END
    if stop <= start:
        raise InputError(f"{option}: empty frame range {text!r} (STOP must exceed START)")
    if stop - start < min_frames:
        raise InputError(f"{option}: frame range {text!r} is too short (need at least {min_frames} frames)")
    return start, stop


def parse_key_value(text: str, option: str = "--param") -> tuple[str, str]:
    """``"key=value"`` → ``("key", "value")``; the value may contain ``=``."""
    key, sep, value = str(text).partition("=")
    key = key.strip()
    if not sep or not key:
        raise InputError(f"{option}: expected KEY=VALUE, not {text!r}")
    return key, value.strip()


def parse_key_values(items: list[str] | None, option: str = "--param") -> dict[str, str]:
    """A list of ``KEY=VALUE`` strings as a dict (a repeated key keeps its last value)."""
    return dict(parse_key_value(item, option) for item in (items or []))
