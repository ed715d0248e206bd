"""Matplotlib figures of one sequence: trajectory top view, drift per length and per speed.

Camera-0 frame: the top view plots x (right) against z (forward), in metres. Colours come from
:func:`colour_for` so that one estimator keeps its colour across all figures of a run.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kittiodom.atomic import atomic_path

GT_COLOUR = "black"
_PALETTE = (
    "#1f77b4",
    "#d62728",
    "#2ca02c",
    "#ff7f0e",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#17becf",
    "#bcbd22",
    "#7f7f7f",
)


def colour_for(label: str, labels: list[str]) -> str:
    """The colour of ``label`` among ``labels`` (stable: sorted order)."""
    return _PALETTE[sorted(labels).index(label) % len(_PALETTE)]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")


def plot_trajectories(path: Path, sequence: str, gt: np.ndarray, estimates: dict[str, np.ndarray]) -> None:
    """Top view (x–z, camera-0) of ground truth and each estimate {label: (N, 4, 4)}."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    ax.plot(gt[:, 0, 3], gt[:, 2, 3], color=GT_COLOUR, lw=2.0, label="ground truth")
    labels = list(estimates)
    for label, poses in estimates.items():
        ax.plot(poses[:, 0, 3], poses[:, 2, 3], color=colour_for(label, labels), lw=1.3, label=label)
    ax.plot(gt[0, 0, 3], gt[0, 2, 3], "ko", ms=5, label="start")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_title(f"Sequence {sequence}: trajectory (top view)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    _save(fig, path)
    plt.close(fig)


def plot_drift(path: Path, sequence: str, curves: dict[str, list[tuple]], by: str) -> None:
    """Devkit drift curves {label: [(x, t_rel_pct, r_rel_deg_per_100m, n), …]} by ``length`` or ``speed``."""
    plt = _pyplot()
    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(10, 4))
    labels = list(curves)
    for label, rows in curves.items():
        if not rows:
            continue
        x, t, r = (np.array([row[i] for row in rows]) for i in range(3))
        if by == "speed":
            x = x * 3.6
        style = dict(color=colour_for(label, labels), marker="o", ms=4, label=label)
        ax_t.plot(x, t, **style)
        ax_r.plot(x, r, **style)
    xlabel = "path length [m]" if by == "length" else "speed [km/h]"
    ax_t.set_xlabel(xlabel)
    ax_r.set_xlabel(xlabel)
    ax_t.set_ylabel("translation error [%]")
    ax_r.set_ylabel("rotation error [deg/100 m]")
    for ax in (ax_t, ax_r):
        ax.grid(True, alpha=0.3)
        if ax.lines:
            ax.legend(loc="best", fontsize=8)
        else:
            ax.text(0.5, 0.5, "no segment long enough", ha="center", va="center", transform=ax.transAxes)
    fig.suptitle(f"Sequence {sequence}: drift per {'segment length' if by == 'length' else 'speed'}")
    _save(fig, path)
    plt.close(fig)
