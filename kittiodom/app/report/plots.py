"""The report's figures (matplotlib, Agg, no pyplot state).

The look is :mod:`kittiodom.eval.style`, shared with ``evaluate``'s plots: one colour and dash per
estimator label for the whole report (:func:`line_styles`), ground truth in black, legends outside
the axes, drift and error axes from 0, every axis label with its unit in parentheses. Each
function writes one figure as PNG, PDF and SVG (:data:`FORMATS`, beside the ``.png`` path it is
given) and returns ``False`` (writing nothing) when it has nothing to draw.

``colours`` is the report's ``{label: plot keywords}`` (:func:`line_styles`); a ``{label: colour}``
mapping (:func:`colour_map`) is drawn with solid lines.

Positions are metres in the frame of the ground truth's first pose, estimates aligned as
``evaluate`` scored them (:func:`_aligned_positions`).
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib import colormaps

from kittiodom.app.report.runs import EstimatorResult
from kittiodom.errors import InputError
from kittiodom.eval import style
from kittiodom.eval.align import align
from kittiodom.eval.drift import LENGTHS, Segments, path_distances, pool
from kittiodom.kitti import read_poses
from kittiodom.trajectory import Trajectory

GT_COLOUR = style.GT_COLOUR
MPS_TO_KMH = style.MPS_TO_KMH
FORMATS = style.FORMATS
colour_map = style.colour_map
"""A fixed colour per estimator label (:func:`kittiodom.eval.style.colour_map`)."""
line_styles = style.line_styles
"""A fixed colour and dash per estimator label (:func:`kittiodom.eval.style.line_styles`)."""
ERROR_CMAP = "viridis"
"""Colour scale of the position error along the path: perceptually uniform, colour-blind-safe."""
ERROR_LEVELS = 64
"""Colours of that scale (steps of 1/64 of the largest error): fewer colour changes along a path."""
WHISKER_IQR = 1.5
"""Box plots: whiskers reach the farthest value within this many inter-quartile ranges of the box."""
INTERVAL_STATISTICS = ("t_rel_pct", "r_rel_deg_per_100m", "ate_m", "rte_m", "rre_deg")
"""The statistics :func:`interval_plot` draws, one panel each, in this order."""
DRIFT_COLUMNS = ["t_rel_pct", "r_rel_deg_per_100m", "segments"]


def _save(fig, path: Path) -> None:
    style.save_figure(fig, path, FORMATS)


def _log_if_spread(ax, ratio: float = 100.0, values: np.ndarray | None = None) -> None:
    """A log y axis when the plotted values (or ``values``) span more than ``ratio`` (floors beside
    good estimators)."""
    if values is None:
        values = np.concatenate([np.asarray(line.get_ydata(), float) for line in ax.lines] or [np.zeros(0)])
    ys = values[np.isfinite(values) & (values > 0)]
    if ys.size and ys.max() / ys.min() > ratio:
        ax.set_yscale("log")


def _from_zero(ax) -> None:
    """A linear y axis starts at 0 (a log one where it is)."""
    if ax.get_yscale() == "linear":
        ax.set_ylim(bottom=0.0)


def _finish(fig, title: str, path: Path, legend: str | None = "right", tight: bool = False) -> bool:
    """Title, layout (fixed gaps, :func:`~kittiodom.eval.style.space_panels`; measured with
    ``tight``), one legend outside the axes (``right``, ``below`` or none), save; ``True``."""
    fig.suptitle(title)
    if tight:
        fig.tight_layout()
    else:
        style.space_panels(fig)
    if legend:
        style.figure_legend(fig, below=legend == "below")
    _save(fig, path)
    return True


@functools.lru_cache(maxsize=64)
def _read(path: str, stamp: tuple[int, int]):
    return read_poses(Path(path))


def _poses(path: Path):
    """The poses of a file (read once per report; ``stamp`` keeps a rewritten file from a stale copy)."""
    st = path.stat()
    return _read(str(path), (st.st_mtime_ns, st.st_size))


def _rows(gt: Trajectory, est_file: Path) -> np.ndarray:
    """Rows of ``gt`` holding the frames of the estimate in ``est_file`` (both may be a ``--frames`` range
    or sparse: rows and frame numbers differ)."""
    frames = np.asarray(_poses(est_file).frames, dtype=int)
    rows = np.searchsorted(gt.frames, frames)
    if len(frames) == 0 or rows[-1] >= len(gt.frames) or np.any(gt.frames[np.minimum(rows, len(gt) - 1)] != frames):
        raise InputError(f"estimate has frames the ground truth ({len(gt)} poses) does not", est_file)
    return rows


def _aligned_positions(gt: Trajectory, result: EstimatorResult, est_file: Path) -> np.ndarray:
    """Estimated positions as scored: aligned to the ground truth the way ``evaluate`` did it
    (re-anchored at the first common frame, then ``--align``), in the frame of the ground truth's first pose."""
    rows = _rows(gt, est_file)
    _, aligned, _ = align(gt.poses[rows], _poses(est_file).poses, result.align)
    anchor = np.linalg.inv(gt.poses[0]) @ gt.poses[rows[0]]
    return (anchor @ aligned)[:, :3, 3]


def position_errors(gt: Trajectory, result: EstimatorResult, est_file: Path
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(rows, positions, errors)`` of an estimate: the rows of ``gt`` it has, its positions as scored
    (:func:`_aligned_positions`) and their distance to the ground truth's, ``|p_est − p_gt|`` (m)."""
    rows = _rows(gt, est_file)
    p = _aligned_positions(gt, result, est_file)
    g = (np.linalg.inv(gt.poses[0]) @ gt.poses[rows])[:, :3, 3]
    return rows, p, np.linalg.norm(p - g, axis=1)


def _ground_truth(results: list[EstimatorResult], sequence: str) -> Trajectory | None:
    gt_file = next((f for r in results if (f := r.ground_truth_file(sequence))), None)
    return _poses(gt_file) if gt_file is not None else None


def _scored(results: list[EstimatorResult], sequence: str):
    """``(ground truth, estimates, pose frame, ground-truth positions from its first pose)`` of a
    sequence, or ``None`` without ground truth or estimates."""
    gt = _ground_truth(results, sequence)
    estimates = _estimates(results, sequence)
    if gt is None or not estimates:
        return None
    return gt, estimates, estimates[0][0].pose_frame(sequence), (np.linalg.inv(gt.poses[0]) @ gt.poses)[:, :3, 3]


def _estimates(results: list[EstimatorResult], sequence: str) -> list[tuple[EstimatorResult, Path]]:
    return [(r, f) for r in results if (f := r.trajectory_file(sequence))]


def coloured_runs(xy: np.ndarray, values: np.ndarray, norm, cmap) -> tuple[list[np.ndarray], np.ndarray]:
    """A path of points ``xy`` (N, 2) whose N − 1 pieces take ``values``, as polylines of
    consecutive pieces that ``cmap`` draws in the same colour, and one value per polyline.

    Each piece keeps exactly the colour of its own value (the colour map has ``cmap.N`` colours,
    and a run ends where the colour index changes); a vector file holds a few hundred paths
    instead of one per frame."""
    if len(xy) < 2:
        return [], np.zeros(0)
    scaled = np.ma.filled(norm(values), np.nan)
    index = np.where(np.isfinite(scaled), np.clip(np.floor(scaled * cmap.N), -1, cmap.N), -2).astype(int)
    index[(index == cmap.N) & (scaled == 1.0)] = cmap.N - 1  # as Colormap.__call__ maps the top value
    starts = np.r_[0, np.flatnonzero(np.diff(index)) + 1]
    ends = np.r_[starts[1:], len(index)]
    return [xy[a:b + 1] for a, b in zip(starts, ends, strict=True)], np.asarray(values, float)[starts]


def trajectory_plot(results: list[EstimatorResult], sequence: str, colours: dict, path: Path) -> bool:
    """Top view of every estimate against the ground truth (if any), in the frame of the poses
    (camera-0: x against z; a scanner's own: x against y).

    Both start at the origin (the ground truth re-anchored at its first pose, ``P_0⁻¹ P_i``), as
    they were scored; without ground truth each estimate starts at its own first pose.
    """
    estimates = _estimates(results, sequence)
    if not estimates:
        return False
    frame = estimates[0][0].pose_frame(sequence)
    h, v = style.top_view_axes(frame)
    fig = style.new_figure((6.4, 5.6))
    ax = fig.add_subplot()
    gt = _ground_truth(results, sequence)
    if gt is not None:
        p = (np.linalg.inv(gt.poses[0]) @ gt.poses)[:, :3, 3]
        ax.plot(p[:, h], p[:, v], color=GT_COLOUR, lw=2.0, label="ground truth")
    else:
        ax.text(0.02, 0.02, "no ground truth", transform=ax.transAxes)
    ax.plot(0.0, 0.0, "o", color=GT_COLOUR, ms=6, label="start")
    for r, f in estimates:
        if gt is not None:
            p = _aligned_positions(gt, r, f)
        else:
            poses = _poses(f).poses
            p = (np.linalg.inv(poses[0]) @ poses)[:, :3, 3]
        ax.plot(p[:, h], p[:, v], lw=1.3, label=r.label, **style.line_style(colours, r.label))
    style.finish_top_view(ax, f"Sequence {sequence}: trajectories, top view ({frame} frame)", frame)
    _save(fig, path)
    return True


def elevation_plot(results: list[EstimatorResult], sequence: str, colours: dict, path: Path) -> bool:
    """Side view: the elevation (m; −y in camera-0, z in a scanner's frame) of the ground truth and
    of every estimate as scored, against the distance travelled along the ground truth (m) at the
    same frame. Needs ground truth."""
    scored = _scored(results, sequence)
    if scored is None:
        return False
    gt, estimates, frame, g = scored
    k, sign = style.up_axis(frame)
    dist = path_distances(gt.poses)
    fig = style.new_figure((9.0, 3.8))
    ax = fig.add_subplot()
    ax.plot(dist, sign * g[:, k], color=GT_COLOUR, lw=2.0, label="ground truth")
    for r, f in estimates:
        rows, p, _ = position_errors(gt, r, f)
        ax.plot(dist[rows], sign * p[:, k], lw=1.3, label=r.label, **style.line_style(colours, r.label))
    ax.set_xlabel(style.DISTANCE_GT_M)
    ax.set_ylabel(style.axis_label(f"elevation, {'−' if sign < 0 else ''}{'xyz'[k]}", "m"))
    ax.set_title(f"Sequence {sequence}: elevation along the drive ({frame} frame)")
    ax.grid(True, alpha=style.GRID_ALPHA)
    style.legend_outside(ax)
    _save(fig, path)
    return True


def error_along_trajectory_plot(results: list[EstimatorResult], sequence: str, colours: dict, path: Path) -> bool:
    """Top view of each estimate's path coloured by its position error ``|p_est − p_gt|`` (m) after
    the evaluation's alignment, one panel per estimator, one colour scale (0 to the largest error
    of any estimator, in :data:`ERROR_LEVELS` colours) and one colour bar; the ground truth thin in black. Each piece of path
    between two consecutive frames takes the mean error of its two ends (:func:`coloured_runs`).
    Needs ground truth."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize

    scored = _scored(results, sequence)
    if scored is None:
        return False
    gt, estimates, frame, g = scored
    h, v = style.top_view_axes(frame)
    paths = [(r, *position_errors(gt, r, f)[1:]) for r, f in estimates]
    top = max((float(np.nanmax(e)) for _, _, e in paths if np.isfinite(e).any()), default=0.0)
    norm, cmap = Normalize(0.0, top if top > 0 else 1.0), colormaps[ERROR_CMAP].resampled(ERROR_LEVELS)
    ncols = min(len(paths), 3)
    nrows = math.ceil(len(paths) / ncols)
    fig = style.new_figure((4.6 * ncols + 1.0, 4.4 * nrows + 0.6))
    grid = fig.add_gridspec(nrows, ncols + 1, width_ratios=[1.0] * ncols + [0.05])
    for i, (r, p, err) in enumerate(paths):
        ax = fig.add_subplot(grid[i // ncols, i % ncols])
        ax.plot(g[:, h], g[:, v], color=GT_COLOUR, lw=0.8)
        runs, values = coloured_runs(p[:, [h, v]], 0.5 * (err[:-1] + err[1:]), norm, cmap)
        pieces = LineCollection(runs, cmap=cmap, norm=norm, linewidths=2.2, capstyle="round", joinstyle="round")
        pieces.set_array(values)
        ax.add_collection(pieces)
        ax.plot(0.0, 0.0, "o", color=GT_COLOUR, ms=5)
        colour = style.line_style(colours, r.label)["color"]
        ax.set_title(r.label, color=colour)
        for spine in ax.spines.values():
            spine.set_edgecolor(colour)
            spine.set_linewidth(2.0)
        ax.set_xlabel(style.axis_label("xyz"[h], "m"))
        ax.set_ylabel(style.axis_label("xyz"[v], "m"))
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=style.GRID_ALPHA)
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), cax=fig.add_subplot(grid[:, -1]),
                 label="position error after alignment (m)")
    return _finish(fig, f"Sequence {sequence}: position error along the path, top view ({frame} frame; ground "
                   "truth thin black)", path, legend=None, tight=True)


_DRIFT_PANELS = [
    (1, "length_m", "t_rel_pct", 1.0, style.PATH_LENGTH_M, style.T_REL_PCT),
    (1, "length_m", "r_rel_deg_per_100m", 1.0, style.PATH_LENGTH_M, style.R_REL_DEG),
    (2, "speed_mps", "t_rel_pct", MPS_TO_KMH, style.SPEED_KMH, style.T_REL_PCT),
    (2, "speed_mps", "r_rel_deg_per_100m", MPS_TO_KMH, style.SPEED_KMH, style.R_REL_DEG),
]


def _drift_figure(curves: list[tuple[str, pd.DataFrame | None, pd.DataFrame | None]], colours: dict, title: str,
                  path: Path) -> bool:
    """The devkit's four curves of ``[(label, by length, by speed)]``; y from 0 (log beyond a 100× spread)."""
    fig = style.new_figure((11, 7.5))
    for ax, (which, xkey, ykey, xscale, xlabel, ylabel) in zip(fig.subplots(2, 2).flat, _DRIFT_PANELS, strict=True):
        for entry in curves:
            df = entry[which]
            if df is None:
                continue
            df = df.dropna(subset=[ykey])
            ax.plot(df[xkey] * xscale, df[ykey], marker="o", ms=4, label=entry[0],
                    **style.line_style(colours, entry[0]))
        if xkey == "length_m":
            ax.set_xticks(LENGTHS)  # the devkit's segment lengths (m)
            ax.set_xlim(50, 850)
        _log_if_spread(ax)
        _from_zero(ax)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel + (", log scale" if ax.get_yscale() == "log" else ""))
        ax.grid(True, alpha=style.GRID_ALPHA)
    return _finish(fig, title, path)


def drift_plot(results: list[EstimatorResult], sequence: str, colours: dict, path: Path) -> bool:
    """The devkit's four curves: t and r drift against segment length and against speed."""
    curves = []
    for r in results:
        by_len, by_speed = r.table(sequence, "drift_length"), r.table(sequence, "drift_speed")
        if by_len is not None or by_speed is not None:
            curves.append((r.label, by_len, by_speed))
    if not curves:
        return False
    return _drift_figure(curves, colours, f"Sequence {sequence}: drift per segment length and per speed (KITTI devkit)",
                         path)


def segments_of(table: pd.DataFrame) -> Segments:
    """A sequence's devkit segments back from its ``NN_drift.csv`` (errors as fraction and rad/m)."""
    return Segments(
        first_frame=table["first_frame"].to_numpy(int),
        length=table["length_m"].to_numpy(float),
        speed=table["speed_mps"].to_numpy(float),
        t_err=table["t_err_pct"].to_numpy(float) / 100.0,
        r_err=np.radians(table["r_err_deg_per_100m"].to_numpy(float) / 100.0),
    )


def pooled_drift_curves(result: EstimatorResult, sequences: list[str]) -> tuple[pd.DataFrame, pd.DataFrame] | None:
    """Drift per length and per speed over every segment of every sequence together: the devkit's
    bins (:meth:`~kittiodom.eval.drift.Segments.by_length`, ``by_speed``) of the pooled segments."""
    parts = [segments_of(t) for s in sequences if (t := result.table(s, "drift")) is not None]
    if not parts:
        return None
    segments = pool(parts)
    return (pd.DataFrame(segments.by_length(), columns=["length_m", *DRIFT_COLUMNS]),
            pd.DataFrame(segments.by_speed(), columns=["speed_mps", *DRIFT_COLUMNS]))


def pooled_drift_plot(results: list[EstimatorResult], sequences: list[str], colours: dict, path: Path) -> bool:
    """The devkit's four curves over all sequences together (every segment of every sequence pooled,
    then binned by length and by speed as the devkit bins one sequence). Needs two sequences."""
    if len(sequences) < 2:
        return False
    curves = [(r.label, *c) for r in results if (c := pooled_drift_curves(r, sequences)) is not None]
    if not curves:
        return False
    return _drift_figure(curves, colours, f"Sequences {', '.join(sequences)} pooled: drift per segment length and per "
                         "speed (KITTI devkit bins over all segments)", path)


def error_histogram(results: list[EstimatorResult], sequence: str, colours: dict, path: Path) -> bool:
    """Histograms of the frame-to-frame translation (m) and rotation (deg) errors."""
    data = [(r, df) for r in results if (df := r.table(sequence, "errors")) is not None]
    if not data:
        return False
    fig = style.new_figure((11, 4.2))
    axes = fig.subplots(1, 2)
    for ax, key, xlabel in ((axes[0], "rte_m", style.RTE_M), (axes[1], "rre_deg", style.RRE_DEG)):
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
            ax.hist(v, bins=bins, histtype="step", lw=1.5, label=r.label, **style.line_style(colours, r.label))
        if logarithmic:
            ax.set_xscale("log")
        ax.set_xlabel(xlabel.removesuffix(")") + (", log scale)" if logarithmic else ")"))
        ax.set_ylabel("frame pairs (count)")
        ax.grid(True, alpha=style.GRID_ALPHA)
    return _finish(fig, f"Sequence {sequence}: frame-to-frame errors (values beyond the range in the end bins)", path,
                   legend="below")


def error_box_plot(results: list[EstimatorResult], sequences: list[str], colours: dict, path: Path) -> bool:
    """Box plots of RTE (m) and RRE (deg) per estimator: over every frame pair of every sequence
    (``all``) and per sequence. Box: quartiles; line: median; whiskers: the farthest pair within
    :data:`WHISKER_IQR` inter-quartile ranges of the box; pairs beyond are not drawn."""
    groups = (["all"] if len(sequences) > 1 else []) + list(sequences)
    data: dict[tuple[str, str, str], np.ndarray] = {}
    for r in results:
        tables = {s: df for s in sequences if (df := r.table(s, "errors")) is not None}
        for key in ("rte_m", "rre_deg"):
            per = {s: v[np.isfinite(v)] for s, df in tables.items() if (v := df[key].to_numpy(float)).size}
            for s, v in per.items():
                data[r.label, s, key] = v
            if per and "all" in groups:
                data[r.label, "all", key] = np.concatenate(list(per.values()))
    if not any(v.size for v in data.values()):
        return False
    n = len(results)
    width = 0.8 / n
    fig = style.new_figure((min(max(8.0, 1.5 + 0.32 * len(groups) * n), 24.0), 8.0))
    for ax, key, ylabel in zip(fig.subplots(2, 1), ("rte_m", "rre_deg"), (style.RTE_M, style.RRE_DEG), strict=True):
        medians = []
        for j, r in enumerate(results):
            boxes = [(i, v) for i, g in enumerate(groups) if (v := data.get((r.label, g, key))) is not None and v.size]
            if not boxes:
                continue
            st = style.line_style(colours, r.label)
            ax.boxplot([v for _, v in boxes], positions=[i - 0.4 + width * (j + 0.5) for i, _ in boxes],
                       widths=0.85 * width, whis=WHISKER_IQR, showfliers=False, patch_artist=True, manage_ticks=False,
                       label=r.label, boxprops={"facecolor": st["color"], "edgecolor": "black",
                                                "linestyle": st["linestyle"]},
                       medianprops={"color": "black"}, whiskerprops={"linestyle": st["linestyle"]})
            medians += [float(np.median(v)) for _, v in boxes]
        ax.set_xticks(range(len(groups)), groups)
        ax.set_xlim(-0.5, len(groups) - 0.5)
        ax.set_xlabel("sequence (all: every frame pair of every sequence)" if "all" in groups else "sequence")
        _log_if_spread(ax, values=np.asarray(medians))
        _from_zero(ax)
        ax.set_ylabel(ylabel.removesuffix(")") + (", log scale)" if ax.get_yscale() == "log" else ")"))
        ax.grid(True, axis="y", alpha=style.GRID_ALPHA)
    return _finish(fig, f"Frame-to-frame errors per estimator (box: quartiles, line: median, whiskers: "
                   f"{WHISKER_IQR:g} IQR, pairs beyond not drawn)", path, legend="below")


def interval_plot(frame: pd.DataFrame, colours: dict, path: Path) -> bool:
    """Each figure with its interval (error bars), one panel per statistic of
    :data:`INTERVAL_STATISTICS` present in ``frame``: the rows (sequences, summary rows) along x in
    the order they first appear, the estimators side by side, y from 0 in the statistic's unit.

    ``frame`` has columns ``row``, ``estimator``, ``statistic``, ``estimate``, ``low``, ``high`` and
    ``level`` (e.g. 0.95), one line per (row, estimator, statistic). An interval that does not hold
    its estimate is drawn up to the estimate; a missing one (NaN) as the point alone.
    """
    missing = {"row", "estimator", "statistic", "estimate", "low", "high", "level"} - set(frame.columns)
    if missing:
        raise ValueError(f"interval frame lacks columns {', '.join(sorted(missing))}")
    df = frame[frame["statistic"].isin(INTERVAL_STATISTICS)].assign(
        row=lambda d: d["row"].astype(str), estimator=lambda d: d["estimator"].astype(str))
    if df.empty:
        return False
    statistics = [s for s in INTERVAL_STATISTICS if s in set(df["statistic"])]
    rows = list(dict.fromkeys(df["row"]))
    estimators = list(dict.fromkeys(df["estimator"]))
    position = {row: i for i, row in enumerate(rows)}
    width = 0.8 / len(estimators)
    fig = style.new_figure((min(max(7.0, 1.5 + 0.3 * len(rows) * len(estimators)), 24.0), 2.8 * len(statistics) + 0.6))
    axes = fig.subplots(len(statistics), 1, squeeze=False)[:, 0]
    for ax, statistic in zip(axes, statistics, strict=True):
        sub = df[df["statistic"] == statistic]
        for j, estimator in enumerate(estimators):
            e = sub[sub["estimator"] == estimator]
            if e.empty:
                continue
            y = e["estimate"].to_numpy(float)
            below = np.clip(y - e["low"].to_numpy(float), 0.0, None)
            above = np.clip(e["high"].to_numpy(float) - y, 0.0, None)
            st = style.line_style(colours, estimator)
            solid = st["linestyle"] == "-"
            bars = ax.errorbar(e["row"].map(position).to_numpy(float) - 0.4 + width * (j + 0.5), y,
                               yerr=np.vstack([below, above]),
                               fmt="o" if solid else "s", color=st["color"], mfc=st["color"] if solid else "white",
                               ms=5, capsize=3, elinewidth=1.4, label=estimator)
            for line in bars.lines[2]:
                line.set_linestyle(st["linestyle"])
        ax.set_xticks(range(len(rows)), rows, rotation=30 if len(rows) > 8 else 0)
        ax.set_xlim(-0.5, len(rows) - 0.5)
        _log_if_spread(ax, values=sub["estimate"].to_numpy(float))
        _from_zero(ax)
        label = style.STATISTIC_LABELS[statistic]
        ax.set_ylabel(label.removesuffix(")") + (", log scale)" if ax.get_yscale() == "log" else ")"))
        ax.grid(True, axis="y", alpha=style.GRID_ALPHA)
    levels = ", ".join(f"{lv:.0%}" for lv in sorted(set(df["level"].astype(float))))
    return _finish(fig, f"Figures with their {levels} intervals", path)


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
            ax.bar(xi, h, color=style.line_style(colours, label)["color"], label=f"{label} ({setting}={value})")
        ax.set_xticks(x, [v for _, v in variants])
        ax.set_xlabel(setting)
        ax.set_ylabel(ylabel)
        ax.grid(True, axis="y", alpha=style.GRID_ALPHA)
    return _finish(fig, f"Ablation over {setting}", path)
