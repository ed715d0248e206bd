"""Matplotlib figures of one sequence: trajectory top view, drift per length and per speed.

The top view plots the poses' ground plane, in metres: x (right) against z (forward) for KITTI's
camera-0 poses, x (forward) against y (left) for a scanner's own poses. The look — colours
and dash (one per estimator label, :func:`kittiodom.eval.style.line_styles`), legends outside the
axes, drift axes from 0, resolution, axis labels — is :mod:`kittiodom.eval.style`, shared with the
report's figures. ``evaluate`` writes PNG only; the report writes PDF and SVG beside it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kittiodom.eval import style


def plot_trajectories(path: Path, sequence: str, gt: np.ndarray | None, estimates: dict[str, np.ndarray],
                      frame: str = "camera-0") -> None:
    """Top view of the ground truth (if any) and each estimate {label: (N, 4, 4)}, poses in ``frame``
    (``camera-0``: x against z; ``scanner``: x against y, :data:`kittiodom.eval.style.POSE_FRAMES`)."""
    h, v = style.top_view_axes(frame)
    fig = style.new_figure((6.4, 6.0))
    ax = fig.add_subplot()
    start = gt if gt is not None else next(iter(estimates.values()))
    if gt is not None:
        ax.plot(gt[:, h, 3], gt[:, v, 3], color=style.GT_COLOUR, lw=2.0, label="ground truth")
    looks = style.line_styles(estimates)
    for label, poses in estimates.items():
        ax.plot(poses[:, h, 3], poses[:, v, 3], lw=1.3, label=label, **looks[label])
    ax.plot(start[0, h, 3], start[0, v, 3], "o", color=style.GT_COLOUR, ms=5, label="start")
    style.finish_top_view(ax, f"Sequence {sequence}: trajectory (top view, {frame} frame)", frame)
    style.save_figure(fig, path)


def plot_drift(path: Path, sequence: str, curves: dict[str, list[tuple]], by: str) -> None:
    """Devkit drift curves {label: [(x, t_rel_pct, r_rel_deg_per_100m, n), …]} by ``length`` or ``speed``."""
    fig = style.new_figure((10, 4))
    ax_t, ax_r = fig.subplots(1, 2)
    looks = style.line_styles(curves)
    for label, rows in curves.items():
        if not rows:
            continue
        x, t, r = (np.array([row[i] for row in rows]) for i in range(3))
        if by == "speed":
            x = x * style.MPS_TO_KMH
        line = dict(marker="o", ms=4, label=label, **looks[label])
        ax_t.plot(x, t, **line)
        ax_r.plot(x, r, **line)
    xlabel = style.PATH_LENGTH_M if by == "length" else style.SPEED_KMH
    ax_t.set_xlabel(xlabel)
    ax_r.set_xlabel(xlabel)
    ax_t.set_ylabel(style.T_REL_PCT)
    ax_r.set_ylabel(style.R_REL_DEG)
    for ax in (ax_t, ax_r):
        ax.grid(True, alpha=style.GRID_ALPHA)
        ax.set_ylim(bottom=0.0)
        if not ax.lines:
            ax.text(0.5, 0.5, "no segment long enough", ha="center", va="center", transform=ax.transAxes)
    fig.suptitle(f"Sequence {sequence}: drift per {'segment length' if by == 'length' else 'speed'}")
    style.figure_legend(fig)
    style.save_figure(fig, path)
