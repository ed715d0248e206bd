"""Progress bars for long work (tqdm, on stderr, on a terminal only; never when ``KITTIODOM_NO_PROGRESS`` is set)."""

from __future__ import annotations

import os
from collections.abc import Iterable
from typing import TypeVar

T = TypeVar("T")


def progress(iterable: Iterable[T], desc: str, total: int | None = None, unit: str = "it",
             leave: bool = False) -> Iterable[T]:
    """Wrap ``iterable`` in a tqdm bar labelled ``desc``; ``leave``: the finished bar stays on screen
    (a job's overall bar), else it vanishes (the bars of its parts)."""
    from tqdm import tqdm

    # None: tqdm shows the bar only on a terminal, so logs and CI stay readable
    disable = True if os.environ.get("KITTIODOM_NO_PROGRESS") else None
    return tqdm(iterable, desc=desc, total=total, unit=unit, disable=disable, dynamic_ncols=True, leave=leave)
