"""The report's statistics: intervals of every headline figure, paired comparisons between methods.

Everything is computed from what ``evaluate`` wrote, so that the figures are those of the tables:
the devkit segments (``NN_drift.csv``) and frame pairs (``NN_errors.csv``) as scored, and the
trajectory and its ground truth (``NN.txt``, ``gt/NN.txt``) for the trajectory bootstrap. The
resampling is :mod:`kittiodom.eval.intervals` (``docs/statistics.md``):

- t_rel, r_rel and ATE: the **trajectory bootstrap** by default (its 95 % intervals cover 92–96 %
  in the measured set-up); ``scheme="item"`` resamples the scored segments instead (narrower,
  conditional on the run; the one that applies to loop-closing SLAM);
- RTE and RRE: the item bootstrap over the frame pairs (it covers 93–95 %);
- paired comparisons: the item bootstrap of the matched differences and the block sign-flip test,
  for the drift (segments matched by start frame and length) and for RTE / RRE (pairs matched by
  frame).

Rows (:func:`kittiodom.app.report.runs.summary_rows`): each sequence, the **macro** mean (unweighted
over sequences) and the **micro** mean (pooled over every segment / pair / frame of every sequence;
for the drift the devkit's pooled figure).
"""

from __future__ import annotations

import itertools
import math
import typing
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from kittiodom.app.report.runs import EstimatorResult, summary_rows
from kittiodom.eval import intervals as iv
from kittiodom.eval.drift import Segments

Scheme = typing.Literal["trajectory", "item", "none"]
SCHEMES: tuple[str, ...] = typing.get_args(Scheme)


STATISTICS = ("t_rel_pct", "r_rel_deg_per_100m", "ate_m", "rte_m", "rre_deg")
"""The headline figures given an interval, as :data:`kittiodom.eval.metrics.METRIC_KEYS`."""
PAIRED_STATISTICS = ("t_rel_pct", "r_rel_deg_per_100m", "rte_m", "rre_deg")
MAX_ALL_PAIRS = 8
"""Up to this many methods every pair is compared; beyond, each method against the best one."""


@dataclass(frozen=True)
class StatisticsSettings:
    """What the report's intervals and tests are computed with (``kittiodom report`` options)."""

    scheme: Scheme = "trajectory"
    """Resampling of t_rel, r_rel and ATE: ``trajectory``, ``item`` or ``none`` (no intervals, no tests)."""
    bootstrap: iv.BootstrapConfig = field(default_factory=lambda: iv.BootstrapConfig(resamples=1000))
    """Level, resamples, block length and seed (default: 95 %, 1000 resamples, 100-frame blocks, seed 0)."""
    baseline: str | None = None
    """Compare every method with this label only (default: every pair, or each with the best)."""

    def __post_init__(self) -> None:
        if self.scheme not in SCHEMES:
            raise ValueError(f"unknown interval scheme {self.scheme!r}; choose one of {', '.join(SCHEMES)}")


@dataclass
class ScoredSequence:
    """What one estimator scored on one sequence, read back from its evaluate output."""

    segments: Segments | None
    pair_frames: np.ndarray
    rte_m: np.ndarray
    rre_deg: np.ndarray
    poses: tuple[np.ndarray, np.ndarray] | None
    """``(ground truth, estimate)`` camera-0 poses of the same consecutive frames, or ``None`` where
    the trajectory bootstrap does not apply (no ground truth, gaps, sparse estimate)."""


def _segments(df: pd.DataFrame | None) -> Segments | None:
    if df is None:
        return None
    return Segments(df["first_frame"].to_numpy(np.int64), df["length_m"].to_numpy(float),
                    df["speed_mps"].to_numpy(float), df["t_err_pct"].to_numpy(float) / 100.0,
                    np.radians(df["r_err_deg_per_100m"].to_numpy(float) / 100.0))


def _poses(result: EstimatorResult, sequence: str) -> tuple[np.ndarray, np.ndarray] | None:
    from kittiodom.kitti import read_poses

    gt_file, est_file = result.ground_truth_file(sequence), result.trajectory_file(sequence)
    if gt_file is None or est_file is None or (result.value(sequence, "pieces") or 1) > 1:
        return None
    gt, est = read_poses(gt_file), read_poses(est_file)
    if len(est) < 2 or len(gt) != len(est) or np.any(np.diff(est.frames) != 1) or np.any(gt.frames != est.frames):
        return None
    return gt.poses, est.poses


def load_scored(result: EstimatorResult, sequence: str, with_poses: bool) -> ScoredSequence | None:
    """The scored items of ``result`` on ``sequence`` (``None`` without ground truth)."""
    if not result.has_ground_truth(sequence):
        return None
    errors = result.table(sequence, "errors")
    empty = np.zeros(0)
    return ScoredSequence(
        _segments(result.table(sequence, "drift")),
        errors["frame"].to_numpy(np.int64) if errors is not None else empty.astype(np.int64),
        errors["rte_m"].to_numpy(float) if errors is not None else empty,
        errors["rre_deg"].to_numpy(float) if errors is not None else empty,
        _poses(result, sequence) if with_poses else None,
    )


@dataclass
class Scored:
    """Every result's scored sequences: ``items[label][sequence]``."""

    sequences: list[str]
    items: dict[str, dict[str, ScoredSequence | None]]


def load_all(results: list[EstimatorResult], sequences: list[str], settings: StatisticsSettings) -> Scored:
    with_poses = settings.scheme == "trajectory"
    return Scored(sequences, {r.label: {s: load_scored(r, s, with_poses) for s in sequences} for r in results})


def _record(row: str, label: str, statistic: str, interval: iv.Interval, scheme: str) -> dict:
    return {"row": row, "estimator": label, "statistic": statistic, "estimate": interval.estimate,
            "low": interval.low, "high": interval.high, "level": interval.level, "scheme": scheme,
            "resamples": interval.resamples}


def figure_intervals(scored: Scored, settings: StatisticsSettings) -> pd.DataFrame:
    """Intervals of :data:`STATISTICS` per estimator and row (:func:`kittiodom.app.report.runs.summary_rows`).

    Columns: ``row, estimator, statistic, estimate, low, high, level, scheme, resamples, block_frames,
    seed``. A row is left out where its items are missing (a sequence without ground truth, no
    segments, or the trajectory bootstrap on gaps).
    """
    config = settings.bootstrap
    records: list[dict] = []
    if settings.scheme == "none":
        return pd.DataFrame(records, columns=_INTERVAL_COLUMNS)
    all_replicates = _trajectory_replicates(scored, config) if settings.scheme == "trajectory" else {}
    for label, per_seq in scored.items.items():
        replicates = all_replicates.get(label)
        for row, over, pooling in summary_rows(scored.sequences):
            items = [per_seq[s] for s in over]
            if any(x is None for x in items):
                continue
            if replicates is not None and all(s in replicates[0] for s in over):
                found = replicates[1].intervals(pooling, [replicates[0].index(s) for s in over])
                for key in ("t_rel_pct", "r_rel_deg_per_100m", "ate_m"):
                    if math.isfinite(found[key].estimate):
                        records.append(_record(row, label, key, found[key], "trajectory"))
            elif all(x.segments is not None and len(x.segments) for x in items):  # item, or trajectory not applicable
                segs = [x.segments for x in items]
                records.append(_record(row, label, "t_rel_pct", iv.interval_t_rel(segs, config, pooling), "item"))
                records.append(_record(row, label, "r_rel_deg_per_100m", iv.interval_r_rel(segs, config, pooling),
                                       "item"))
            if all(len(x.rte_m) for x in items):
                frames = [x.pair_frames for x in items]
                for key, values in (("rte_m", [x.rte_m for x in items]), ("rre_deg", [x.rre_deg for x in items])):
                    records.append(_record(row, label, key, iv.interval_pair_mean(values, frames, config, pooling),
                                           "item"))
    frame = pd.DataFrame(records, columns=_INTERVAL_COLUMNS[:-2])
    frame["block_frames"], frame["seed"] = config.block_frames, config.seed
    return frame


PARALLEL_FROM = 20_000
"""Frames × resamples / 1000 from which the methods' trajectory bootstraps run in worker processes."""
WORKERS = 2


def _replicates_of(poses: list[tuple[np.ndarray, np.ndarray]], config: iv.BootstrapConfig) -> iv.TrajectoryReplicates:
    return iv.trajectory_replicates([g for g, _ in poses], [e for _, e in poses], config)


def _trajectory_replicates(scored: Scored, config: iv.BootstrapConfig
                           ) -> dict[str, tuple[list[str], iv.TrajectoryReplicates]]:
    """Each method's trajectory-bootstrap draws over the sequences it applies to (one stream per method,
    so the result does not depend on how many processes computed it); the methods in worker processes
    (forked: they start with numpy imported) when the work is large and there are several."""
    import multiprocessing
    import os
    from concurrent.futures import ProcessPoolExecutor

    jobs = {}
    for label, per_seq in scored.items.items():
        usable = [s for s in scored.sequences if per_seq[s] is not None and per_seq[s].poses is not None]
        if usable:
            jobs[label] = (usable, [per_seq[s].poses for s in usable])
    work = sum(len(g) for _, poses in jobs.values() for g, _ in poses) * config.resamples / 1000
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    workers = min(WORKERS, cpus, len(jobs))
    if workers < 2 or work < PARALLEL_FROM:
        return {label: (usable, _replicates_of(poses, config)) for label, (usable, poses) in jobs.items()}
    methods = multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context("fork" if "fork" in methods else None)
    with ProcessPoolExecutor(workers, mp_context=context) as pool:
        futures = {label: pool.submit(_replicates_of, poses, config) for label, (_, poses) in jobs.items()}
        return {label: (jobs[label][0], future.result()) for label, future in futures.items()}


_INTERVAL_COLUMNS = ["row", "estimator", "statistic", "estimate", "low", "high", "level", "scheme", "resamples",
                     "block_frames", "seed"]


def comparison_pairs(results: list[EstimatorResult], settings: StatisticsSettings) -> list[tuple[str, str]]:
    """The ``(A, B)`` label pairs the paired table compares: each against ``settings.baseline``; else every
    pair up to :data:`MAX_ALL_PAIRS` methods; else each against the one with the lowest pooled t_rel."""
    labels = [r.label for r in results]
    if settings.baseline is not None:
        if settings.baseline not in labels:
            from kittiodom.errors import InputError

            raise InputError(f"--baseline {settings.baseline!r} is not a label of the report; labels: "
                             + ", ".join(labels))
        return [(a, settings.baseline) for a in labels if a != settings.baseline]
    if len(labels) <= MAX_ALL_PAIRS:
        return list(itertools.combinations(labels, 2))

    def pooled(r: EstimatorResult) -> float:
        value = (r.metrics.get("pooled") or {}).get("t_rel_pct")
        return float(value) if value is not None and math.isfinite(float(value)) else math.inf

    best = min(results, key=pooled).label
    return [(a, best) for a in labels if a != best]


def holm(p_values: list[float]) -> list[float]:
    """Holm–Bonferroni adjusted p-values (family-wise error over the comparisons of one table)."""
    order = np.argsort(p_values)
    m = len(p_values)
    adjusted = np.empty(m)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p_values[i]))
        adjusted[i] = running
    return adjusted.tolist()


def paired_comparisons(scored: Scored, pairs: list[tuple[str, str]], settings: StatisticsSettings) -> pd.DataFrame:
    """A − B for each pair, statistic (:data:`PAIRED_STATISTICS`) and row, with interval and p-value.

    Columns: ``row, a, b, statistic, difference, low, high, p_value, p_holm, holds, items, level,
    resamples, block_frames, seed``; ``holds`` is whether the interval excludes 0; ``p_holm`` is
    adjusted over all comparisons of the same row and statistic.
    """
    config = settings.bootstrap
    records = []
    for a, b in pairs:
        for row, over, pooling in summary_rows(scored.sequences):
            xa, xb = [scored.items[a][s] for s in over], [scored.items[b][s] for s in over]
            if any(x is None for x in xa + xb):
                continue
            results: list[iv.PairedResult] = []
            if all(x.segments is not None and len(x.segments) for x in xa + xb):
                for stat in ("t_rel", "r_rel"):
                    try:
                        results.append(iv.paired_difference([x.segments for x in xa], [x.segments for x in xb],
                                                            config, stat, pooling))
                    except ValueError:  # no segment in common
                        pass
            if all(len(x.rte_m) for x in xa + xb):
                for key, attr in (("rte_m", "rte_m"), ("rre_deg", "rre_deg")):
                    try:
                        results.append(iv.paired_pair_difference(
                            [getattr(x, attr) for x in xa], [x.pair_frames for x in xa],
                            [getattr(x, attr) for x in xb], [x.pair_frames for x in xb], config, pooling, key))
                    except ValueError:
                        pass
            for res in results:
                records.append({"row": row, "a": a, "b": b, "statistic": res.statistic, "difference": res.estimate,
                                "low": res.interval.low, "high": res.interval.high, "p_value": res.p_value,
                                "holds": bool(res.interval.low > 0 or res.interval.high < 0), "items": res.n_segments,
                                "level": config.level, "resamples": config.resamples,
                                "block_frames": config.block_frames, "seed": config.seed})
    frame = pd.DataFrame.from_records(records, columns=["row", "a", "b", "statistic", "difference", "low", "high",
                                                        "p_value", "holds", "items", "level", "resamples",
                                                        "block_frames", "seed"])
    frame.insert(frame.columns.get_loc("holds"), "p_holm", np.nan)
    for _, index in frame.groupby(["row", "statistic"]).groups.items():
        frame.loc[index, "p_holm"] = holm(frame.loc[index, "p_value"].tolist())
    return frame


def micro_values(scored: Scored, label: str) -> dict[str, float]:
    """The frame-to-frame and ATE figures pooled over every pair / frame of all sequences (micro).

    RTE / RRE: the mean over all pairs; ATE cannot be pooled from the tables (its per-frame errors are
    not written), so it is left out.
    """
    items = [scored.items[label][s] for s in scored.sequences]
    if any(x is None for x in items) or not all(len(x.rte_m) for x in items):
        return {}
    rte, rre = np.concatenate([x.rte_m for x in items]), np.concatenate([x.rre_deg for x in items])
    return {"rte_m": float(rte.mean()), "rte_rmse_m": float(np.sqrt((rte**2).mean())),
            "rre_deg": float(rre.mean()), "rre_rmse_deg": float(np.sqrt((rre**2).mean())),
            "rte_median_m": float(np.median(rte)), "rte_std_m": float(rte.std()), "rte_max_m": float(rte.max()),
            "rre_median_deg": float(np.median(rre)), "rre_std_deg": float(rre.std()), "rre_max_deg": float(rre.max())}
