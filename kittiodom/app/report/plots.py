"""The report's figures (matplotlib, Agg, no pyplot state).

The look is :mod:`kittiodom.eval.style`, shared with ``evaluate``'s plots: one colour per
estimator label for the whole report (:func:`colour_map`), ground truth in black, every axis
label with its unit in parentheses, every figure with more than one line a legend. Each
function writes one PNG and returns ``False`` (writing nothing) when it has nothing to draw.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib import colormaps

from kittiodom.app.report.runs import EstimatorResult
from kittiodom.errors import InputError
from kittiodom.eval import style
from kittiodom.eval.align import align
from kittiodom.eval.drift import LENGTHS
from kittiodom.kitti import read_poses

GT_COLOUR = style.GT_COLOUR
MPS_TO_KMH = style.MPS_TO_KMH
colour_map = style.colour_map
"""A fixed colour per estimator label (:func:`kittiodom.eval.style.colour_map`)."""


def _log_if_spread(ax, ratio: float = 100.0) -> None:
    """A log y axis when the plotted values span more than ``ratio`` (floors beside good estimators)."""
    ys = np.concatenate([np.asarray(line.get_ydata(), float) for line in ax.lines] or [np.zeros(0)])
    ys = ys[np.isfinite(ys) & (ys > 0)]
    if ys.size and ys.max() / ys.min() > ratio:
        ax.set_yscale("log")


def _finish(fig, title: str, path: Path) -> bool:
    """Title, tight layout, save; ``True`` (drawn)."""
    fig.suptitle(title)
    fig.tight_layout()
    style.save_figure(fig, path)
    return True


def _aligned_positions(gt: np.ndarray, result: EstimatorResult, est_file: Path) -> np.ndarray:
    """Estimated positions as scored: aligned to the ground truth the way ``evaluate`` did it
    (re-anchored at the first common frame, then ``--align``), in the frame of ``gt[0]``."""
    est = read_poses(est_file)
    frames = np.asarray(est.frames, dtype=int)
    if len(frames) == 0 or frames[-1] >= len(gt):
        raise InputError(f"estimate has frames beyond the ground truth ({len(gt)} poses)", est_file)
    _, aligned, _ = align(gt[frames], est.poses, result.align)
    anchor = np.linalg.inv(gt[0]) @ gt[frames[0]]
    return (anchor @ aligned)[:, :3, 3]


def trajectory_plot(results: list[EstimatorResult], sequence: str, colours: dict, path: Path) -> bool:
    """Top view of every estimate against the ground truth (if any), in the frame of the poses
    (camera-0: x against z; a scanner's own: x against y).

    Both start at the origin (the ground truth re-anchored at its first pose, ``P_0⁻¹ P_i``), as
    they were scored; without ground truth each estimate starts at its own first pose.
    """
    gt_file = next((f for r in results if (f := r.ground_truth_file(sequence))), None)
    estimates = [(r, f) for r in results if (f := r.trajectory_file(sequence))]
    if not estimates:
        return False
    frame = estimates[0][0].pose_frame(sequence)
    h, v = style.top_view_axes(frame)
    fig = style.new_figure((6.4, 5.6))
    ax = fig.add_subplot()
    gt = read_poses(gt_file).poses if gt_file is not None else None
    if gt is not None:
        p = (np.linalg.inv(gt[0]) @ gt)[:, :3, 3]
        ax.plot(p[:, h], p[:, v], color=GT_COLOUR, lw=2.0, label="ground truth")
    else:
        ax.text(0.02, 0.02, "no ground truth", transform=ax.transAxes)
    ax.plot(0.0, 0.0, "o", color=GT_COLOUR, ms=6, label="start")
    for r, f in estimates:
        if gt is not None:
            p = _aligned_positions(gt, r, f)
        else:
            poses = read_poses(f).poses
            p = (np.linalg.inv(poses[0]) @ poses)[:, :3, 3]
        ax.plot(p[:, h], p[:, v], color=colours[r.label], lw=1.3, label=r.label)
    style.finish_top_view(ax, f"Sequence {sequence}: trajectories, top view ({frame} frame)", frame)
    style.save_figure(fig, path)
    return True


def drift_plot(results: list[EstimatorResult], sequence: str, colours: dict, path: Path) -> bool:
    """The devkit's four curves: t and r drift against segment length and against speed."""
    curves = []
    for r in results:
        by_len, by_speed = r.table(sequence, "drift_length"), r.table(sequence, "drift_speed")
        if by_len is not None or by_speed is not None:
            curves.append((r, by_len, by_speed))
    if not curves:
        return False
    fig = style.new_figure((11, 7.5))
    axes = fig.subplots(2, 2)
    spec = [
        (axes[0, 0], 1, "length_m", "t_rel_pct", 1.0, style.PATH_LENGTH_M, style.T_REL_PCT),
        (axes[0, 1], 1, "length_m", "r_rel_deg_per_100m", 1.0, style.PATH_LENGTH_M, style.R_REL_DEG),
        (axes[1, 0], 2, "speed_mps", "t_rel_pct", MPS_TO_KMH, style.SPEED_KMH, style.T_REL_PCT),
        (axes[1, 1], 2, "speed_mps", "r_rel_deg_per_100m", MPS_TO_KMH, style.SPEED_KMH, style.R_REL_DEG),
    ]
    for ax, which, xkey, ykey, xscale, xlabel, ylabel in spec:
        for entry in curves:
            df = entry[which]
            if df is None:
                continue
            df = df.dropna(subset=[ykey])
            ax.plot(df[xkey] * xscale, df[ykey], "o-", ms=4, color=colours[entry[0].label], label=entry[0].label)
        if xkey == "length_m":
            ax.set_xticks(LENGTHS)  # the devkit's segment lengths (m)
            ax.set_xlim(50, 850)
        _log_if_spread(ax)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel + (", log scale" if ax.get_yscale() == "log" else ""))
        ax.grid(True, alpha=style.GRID_ALPHA)
        ax.legend(fontsize=style.LEGEND_FONTSIZE)
    return _finish(fig, f"Sequence {sequence}: drift per segment length and per speed (KITTI devkit)", path)


def error_histogram(results: list[EstimatorResult], sequence: str, colours: dict, path: Path) -> bool:
    """Histograms of the frame-to-frame translation (m) and rotation (deg) errors."""
    data = [(r, df) for r in results if (df := r.table(sequence, "errors")) is not None]
    if not data:
        return False
    fig = style.new_figure((11, 4.2))
    axes = fig.subplots(1, 2)
    for ax, key, xlabel in ((axes[0], "rte_m", "RTE, frame-to-frame translation error (m)"),
                            (axes[1], "rre_deg", "RRE, frame-to-frame rotation error (deg)")):
        values = [df[key].to_numpy(float) for _, df in data]
        finite = np.concatenate([v[np.isfinite(v)] for v in values])
        if finite.size == 0:
            continue
        hi = float(np.percentile(finite, 99.5)) or float(finite.max()) or 1.0
        medians = [float(np.median(v[np.isfinite(v)])) for v in values if np.isfinite(v).any()]
        lo = min((m for m in medians if m > 0), default=0.0) / 20.0
        logarithmic = lo > 0 and hi / lo > 1000  # estimators orders of magnitude apart
        bins = np.geomspace(lo, hi, 41) if logarithmic else np.linspace(0.0, hi, 41)
        for (r, _), v in zip(data, values, strict=True):
            v = np.clip(v[np.isfinite(v)], bins[0], hi)
            ax.hist(v, bins=bins, histtype="step", lw=1.5, color=colours[r.label], label=r.label)
        if logarithmic:
            ax.set_xscale("log")
        ax.set_xlabel(xlabel + (", log scale" if logarithmic else ""))
        ax.set_ylabel("frame pairs (count)")
        ax.grid(True, alpha=style.GRID_ALPHA)
        ax.legend(fontsize=style.LEGEND_FONTSIZE)
    return _finish(fig, f"Sequence {sequence}: frame-to-frame errors (values beyond the range in the end bins)", path)


def training_plot(logs: dict[int, pd.DataFrame], title: str, path: Path) -> bool:
    """Training loss and validation RTE / RRE against epoch, one line per hierarchical iteration."""
    if not logs:
        return False
    fig = style.new_figure((13, 4.2))
    axes = fig.subplots(1, 3)
    cmap = colormaps["viridis"]
    n = max(len(logs) - 1, 1)
    for i, (k, df) in enumerate(sorted(logs.items())):
        colour = cmap(0.85 * i / n)
        for ax, key in zip(axes, ("train_loss", "val_rte_m", "val_rre_deg"), strict=True):
            if key in df and df[key].notna().any():
                ax.plot(df["epoch"], df[key], "o-", ms=3, color=colour, label=f"iteration {k}")
    for ax, ylabel in zip(axes, ("training loss (weighted, dimensionless)", "validation RTE (m)",
                                 "validation RRE (deg)"), strict=True):
        ax.set_xlabel("epoch")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=style.GRID_ALPHA)
        if ax.lines:
            ax.legend(fontsize=style.LEGEND_FONTSIZE)
    return _finish(fig, title, path)


def ablation_plot(variants: list[tuple[str, str]], values: dict[str, dict[str, float | None]], setting: str,
                  colours: dict, path: Path) -> bool:
    """RTE and RRE (mean over the summary sequences) per variant of one setting, as in Figures 5–9.

    ``variants`` is ``[(estimator label, setting value)]``; ``values[label]`` holds ``rte_m`` and
    ``rre_deg``.
    """
    if len(variants) < 2:
        return False
    fig = style.new_figure((10, 4.0))
    axes = fig.subplots(1, 2)
    x = np.arange(len(variants))
    for ax, key, ylabel in ((axes[0], "rte_m", "RTE mean (m)"), (axes[1], "rre_deg", "RRE mean (deg)")):
        heights = [values[label].get(key) for label, _ in variants]
        heights = [np.nan if h is None else h for h in heights]
        for xi, (label, value), h in zip(x, variants, heights, strict=True):
            ax.bar(xi, h, color=colours[label], label=f"{label} ({setting}={value})")
        ax.set_xticks(x, [v for _, v in variants])
        ax.set_xlabel(setting)
        ax.set_ylabel(ylabel)
        ax.grid(True, axis="y", alpha=style.GRID_ALPHA)
    axes[0].legend(fontsize=style.LEGEND_FONTSIZE)
    return _finish(fig, f"Ablation over {setting}", path)
