"""The one look of every figure kittiodom draws (``evaluate``'s plots and the report's).

- one palette, and a stable colour per estimator label (:func:`colour_map`): a label keeps its
  colour across the figures of a run and of a report, whatever the order the labels come in;
- ground truth in black (:data:`GT_COLOUR`);
- one resolution (:data:`DPI`), PNG, tight bounding box, written atomically (:func:`save_figure`);
- axis labels with the unit in parentheses, ``name (unit)``: :func:`axis_label` and the labels
  below (``distance (m)``, ``t_rel (%)``).

Figures are :class:`matplotlib.figure.Figure` objects (no pyplot state, no display needed).
"""

from __future__ import annotations

import os
import zlib
from pathlib import Path

DPI = 100
"""Resolution of every PNG, dots per inch."""
GT_COLOUR = "black"
"""Ground truth (and its start marker)."""
PALETTE = (
    "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f",
)
"""The estimator colours (matplotlib's tab10, distinct from the black ground truth)."""
PALETTE_LIGHT = (
    "#aec7e8", "#ff9896", "#98df8a", "#ffbb78", "#c5b0d5", "#c49c94", "#f7b6d2", "#9edae5", "#dbdb8d", "#c7c7c7",
)
"""Lighter variants (tab20's), used only when a figure has more labels than :data:`PALETTE` colours."""
LEGEND_FONTSIZE = "small"
GRID_ALPHA = 0.3
MPS_TO_KMH = 3.6


def axis_label(quantity: str, unit: str | None = None) -> str:
    """``"quantity (unit)"``, the style of every axis label (``quantity`` alone without a unit)."""
    return f"{quantity} ({unit})" if unit else quantity


PATH_LENGTH_M = axis_label("path length", "m")
SPEED_KMH = axis_label("speed", "km/h")
T_REL_PCT = axis_label("translation error", "%")
R_REL_DEG = axis_label("rotation error", "deg/100 m")


def colour_map(labels: list[str]) -> dict[str, str]:
    """A colour (hex) per estimator label, distinct within ``labels`` (up to 20 labels).

    Each label prefers the palette colour picked by a fixed hash of its text (CRC-32), so the same
    estimator gets the same colour in every figure, evaluate folder and report it appears in;
    labels whose preferred colour is taken (in sorted order) get the next free one. The result
    depends on the set of labels, not on their order.
    """
    colours = PALETTE + PALETTE_LIGHT
    taken: dict[int, str] = {}
    out: dict[str, str] = {}
    for label in sorted(set(labels)):
        slot = zlib.crc32(label.encode()) % len(PALETTE)
        for k in range(len(colours)):
            candidate = (slot + k) % len(PALETTE) + (k // len(PALETTE)) * len(PALETTE)
            if candidate not in taken:
                slot = candidate
                break
        else:  # more labels than colours: share
            slot = slot % len(colours)
        taken[slot] = label
        out[label] = colours[slot]
    return {label: out[label] for label in labels}


POSE_FRAMES = {"camera-0": (0, 2), "scanner": (0, 1)}
"""The two frames poses come in, and the axes of their top view: KITTI's camera-0 (x right, z
forward; y points down) and a scanner's own (x forward, y left; z points up)."""


def top_view_axes(frame: str) -> tuple[int, int]:
    """The (horizontal, vertical) position axes of a top view of poses in ``frame`` (:data:`POSE_FRAMES`)."""
    if frame not in POSE_FRAMES:
        raise ValueError(f"unknown pose frame {frame!r}; one of {', '.join(POSE_FRAMES)}")
    return POSE_FRAMES[frame]


def finish_top_view(ax, title: str, frame: str = "camera-0") -> None:
    """Axes of a top view of poses in ``frame`` (metres): labels, ``title``, equal scales, grid, legend."""
    h, v = top_view_axes(frame)
    ax.set_xlabel(axis_label("xyz"[h], "m"))
    ax.set_ylabel(axis_label("xyz"[v], "m"))
    ax.set_title(title)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=GRID_ALPHA)
    ax.legend(loc="best", fontsize=LEGEND_FONTSIZE)


def new_figure(figsize: tuple[float, float]):
    """A :class:`~matplotlib.figure.Figure` of ``figsize`` inches (Agg canvas, no pyplot)."""
    from matplotlib.figure import Figure

    return Figure(figsize=figsize)


def save_figure(fig, path: str | os.PathLike) -> None:
    """Write ``fig`` as a PNG at :data:`DPI` (tight bounding box), atomically."""
    from kittiodom.atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI, bbox_inches="tight")
