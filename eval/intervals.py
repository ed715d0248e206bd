"""Confidence intervals and paired comparisons for the KITTI metrics (block bootstraps, numpy only).

Two resampling schemes, both in circular blocks of ``BootstrapConfig.block_frames`` consecutive
frames, each sequence resampled on its own, deterministic for the seed (``docs/statistics.md``):

- **Item bootstrap** (:func:`interval_t_rel`, :func:`interval_r_rel`, :func:`paired_difference`,
  :func:`interval_rte`, :func:`interval_rre`, :func:`paired_frame_difference`, :func:`interval_ate`):
  the scored items — devkit segments at their start frame, frame pairs at their source frame,
  frames — are resampled in blocks of frames and the mean recomputed; percentile interval; paired
  test by random sign flips of whole blocks of differences. Needs only the items. Valid for the
  frame-to-frame errors (RTE / RRE). For drift and ATE it only says how the figure depends on which
  stretches of this one run it is taken over: a segment's error depends on all its poses, up to
  ~1000 frames for 800 m, and ATE on the drift of the whole run, further than any block that fits a
  sequence several times, so these intervals are far narrower than the spread over repeated runs.
- **Trajectory bootstrap** (:func:`trajectory_intervals`, :func:`paired_trajectories`): the
  estimate's per-frame error motions ``E_i = (P_i⁻¹ P_{i+1})⁻¹ (P̂_i⁻¹ P̂_{i+1})`` are resampled in
  blocks, replayed on the ground-truth motions (``P̂*_{i+1} = P̂*_i · P_i⁻¹ P_{i+1} · E*_i``) and
  the devkit segments and ATE recomputed; the long dependence between segments is rebuilt by the
  replay. A replayed run is a fresh run of the error law, so the interval is the estimate minus the
  replicates' spread about their mean (basic interval). Paired test: swaps of whole blocks of error
  motions between the two methods. Assumes errors that do not depend on where they occur: not for
  loop-closing SLAM, whose errors cancel over the loops (ORB-SLAM2 on 00: 0.70 %, its replays
  average 1.29 %).

Coverage of the nominal 95 % interval, measured by ``tests/test_intervals.py`` (frames 0–1499 of
KITTI 00; each ground-truth frame-to-frame motion composed with a random yaw of 5e-4 rad and a
random translation of 1 cm per axis, AR(1) with 0.5 from frame to frame; truth: the mean over 400
other draws; 200 resamples, blocks of 25 frames): trajectory bootstrap (100 draws) t_rel 92 %,
r_rel 96 %, ATE 92 %; item bootstrap (200 draws) RTE 95.5 %, RRE 91.5 %, but t_rel 28.5 %,
r_rel 34 %, ATE 17 %. With 300 draws, 500 resamples and the default 100-frame blocks (15 blocks in
the 1500 frames): trajectory t_rel 92 %, r_rel 92 %, ATE 93 %; item RTE 93 %, RRE 93 %, t_rel 51 %.

Units: t_rel in %, r_rel in deg/100 m, RTE and ATE in metres, RRE in degrees; differences A − B in
the same units (t_rel: percentage points). Poses are camera-0; ``P_i`` maps frame i into frame 0.
"""

from __future__ import annotations

import math
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from kittiodom.eval.align import ALIGNMENTS, align
from kittiodom.eval.ate import ate_rmse
from kittiodom.eval.drift import LENGTHS, STEP, Segments, path_distances, segment_ends, segment_errors
from kittiodom.eval.metrics import SequenceMetrics
from kittiodom.trajectory import Trajectory
from kittiodom.transforms import inverse, nearest_rigid

Pooling = typing.Literal["micro", "macro"]
POOLINGS: tuple[str, ...] = typing.get_args(Pooling)
"""``micro``: one mean over all items of all sequences (for drift the devkit's pooled mean, longer
sequences weigh more); ``macro``: the unweighted mean over sequences of each sequence's mean."""

DriftStatistic = typing.Literal["t_rel", "r_rel"]
DRIFT_STATISTICS: tuple[str, ...] = typing.get_args(DriftStatistic)
FrameStatistic = typing.Literal["rte", "rre"]
FRAME_STATISTICS: tuple[str, ...] = typing.get_args(FrameStatistic)

DRIFT_KEYS = {"t_rel": "t_rel_pct", "r_rel": "r_rel_deg_per_100m"}
"""The :data:`kittiodom.eval.metrics.METRIC_KEYS` name of each drift statistic."""
_DRIFT_SCALE = {"t_rel": 100.0, "r_rel": float(np.degrees(1.0)) * 100.0}
"""Fraction → %, and rad/m → deg/100 m."""
_CHUNK_BYTES = 256 * 2**20
"""Memory of one chunk of resampled trajectories in the trajectory bootstrap."""


@dataclass(frozen=True)
class BootstrapConfig:
    """Settings of the block bootstraps and of the paired block tests.

    ``block_frames`` is the block length in frames. Errors of nearby frames are not independent:
    devkit segments start every 10 frames but run 100…800 m, up to ~1000 frames in KITTI 00 (0.8 m
    a frame), so segments with nearby start frames share most of their poses; the frame-to-frame
    errors (RTE / RRE) and error motions of consecutive pairs are autocorrelated (the same scene,
    the same failure mode). Resampling single segments or pairs would treat them as independent;
    resampling contiguous runs of frames (segments with the block of their start frame) keeps the
    dependence within a block. 100 frames (10 s, ~80 m) holds the autocorrelation of the per-frame
    errors of real systems (a few tens of frames) and leaves a full-length sequence dozens of blocks
    (45 in 00). No block length makes the item bootstrap of drift cover: its coverage peaks near
    64 % at 200–500 frames, so segment overlap is handled by the trajectory bootstrap instead. With
    few blocks (short sequences) intervals are a little too narrow: 92 % instead of 95 % with 15.
    """

    level: float = 0.95
    """Confidence level of the two-sided percentile interval, in (0, 1)."""
    resamples: int = 2000
    """Bootstrap resamples, and random sign flips (block swaps) of the paired tests."""
    block_frames: int = 100
    """Block length in consecutive frames of a sequence."""
    seed: int = 0
    """Seed of the numpy Generator: the same seed gives the same intervals and p-values."""

    def __post_init__(self) -> None:
        for name in ("resamples", "block_frames", "seed"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)):
                raise ValueError(f"BootstrapConfig.{name} must be an integer, got {value!r}")
        level = self.level
        if isinstance(level, (bool, np.bool_)) or not isinstance(level, (int, float, np.integer, np.floating)) \
                or not 0.0 < float(level) < 1.0:
            raise ValueError(f"BootstrapConfig.level must be a number strictly between 0 and 1, got {level!r}")
        if self.resamples < 1:
            raise ValueError(f"BootstrapConfig.resamples must be at least 1, got {self.resamples}")
        if self.block_frames < 1:
            raise ValueError(f"BootstrapConfig.block_frames must be at least 1 frame, got {self.block_frames}")
        if self.seed < 0:
            raise ValueError(f"BootstrapConfig.seed must be non-negative, got {self.seed}")


@dataclass(frozen=True)
class Interval:
    """A point estimate and its two-sided percentile bootstrap interval, in the statistic's unit."""

    estimate: float
    low: float
    high: float
    level: float
    resamples: int

    def format(self, digits: int = 2) -> str:
        """``"1.13 [1.05, 1.22]"``: estimate and interval with ``digits`` decimals."""
        return f"{self.estimate:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"

    def contains(self, value: float) -> bool:
        """Whether ``low ≤ value ≤ high``."""
        return bool(self.low <= value <= self.high)


@dataclass(frozen=True)
class PairedResult:
    """Method A minus method B on the same sequences, items matched one to one.

    ``estimate`` is the mean difference A − B in the statistic's unit (t_rel: percentage points,
    r_rel: deg/100 m, RTE: m, RRE: deg); negative means A has the lower error.
    """

    statistic: str
    estimate: float
    interval: Interval
    p_value: float
    """Two-sided p-value of the paired block test of "no difference": ``(1 + #|d*| ≥ |d|) / (1 + resamples)``."""
    n_segments: int
    """Matched items that count: segments for drift, consecutive frame pairs for RTE / RRE."""
    replicates: np.ndarray = field(repr=False, compare=False)
    """Bootstrap replicates of the difference, in the statistic's unit (for intervals at other levels)."""

    def holds(self, level: float | None = None) -> bool:
        """Whether the interval at ``level`` (default: the interval's, from the same replicates) excludes 0."""
        level = self.interval.level if level is None else level
        if not 0.0 < level < 1.0:
            raise ValueError(f"level must be strictly between 0 and 1, got {level!r}")
        low, high = _percentiles(self.replicates, level)
        return bool(low > 0.0 or high < 0.0)


# ---------------------------------------------------------------------------------------------
# Shared helpers


def _check_pooling(pooling: str) -> None:
    if pooling not in POOLINGS:
        raise ValueError(f"unknown pooling {pooling!r}; choose one of {', '.join(POOLINGS)}")


def _check_drift(statistic: str) -> None:
    if statistic not in DRIFT_STATISTICS:
        raise ValueError(f"unknown drift statistic {statistic!r}; choose one of {', '.join(DRIFT_STATISTICS)}")


def _means(sums: Sequence[np.ndarray], counts: Sequence[np.ndarray], pooling: str,
           transform: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """The statistic of per-sequence sums and counts (equal shapes): ``micro`` pools the items of all
    sequences, ``macro`` averages the sequences' own values; ``transform`` maps a mean to the statistic."""
    f = transform or (lambda x: x)

    def mean(s: np.ndarray, n: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return f(np.where(n > 0, s / np.where(n > 0, n, 1), np.nan))

    if pooling == "micro":
        return mean(np.sum(sums, axis=0), np.sum(counts, axis=0))
    return np.mean([mean(s, n) for s, n in zip(sums, counts, strict=True)], axis=0)


def _percentiles(replicates: np.ndarray, level: float) -> tuple[float, float]:
    finite = np.asarray(replicates)[np.isfinite(replicates)]
    if not len(finite):
        return float("nan"), float("nan")
    low, high = np.quantile(finite, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return float(low), float(high)


def _interval(estimate: float, replicates: np.ndarray, config: BootstrapConfig) -> Interval:
    low, high = _percentiles(replicates, config.level)
    return Interval(float(estimate), low, high, float(config.level), int(config.resamples))


def _reflected(estimate: float, replicates: np.ndarray) -> np.ndarray:
    """``estimate + mean(θ*) − θ*``: the trajectory bootstrap's replicates are fresh runs of the error law
    (centred on the expected value, not on this run's estimate), so the spread ``θ* − mean(θ*)`` stands
    for the estimate's error ``θ̂ − θ``; percentiles of the reflected replicates are ``θ̂ − (q* − mean(θ*))``."""
    finite = replicates[np.isfinite(replicates)]
    return estimate + (float(finite.mean()) if len(finite) else np.nan) - replicates


def _p_value(estimate: float, null: np.ndarray) -> float:
    # A relative tolerance keeps exact ties (all-zero differences) ties despite the rounding of sums.
    tol = 1e-9 * max(abs(estimate), float(np.max(np.abs(null))) if len(null) else 0.0, 1e-300)
    return (1 + int(np.sum(np.abs(null) >= abs(estimate) - tol))) / (1 + len(null))


def _block_starts(span: int, block: int, resamples: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Starts (resamples, k) of circular moving blocks covering a span of ``span`` frames, and the
    blocks' lengths (k,): ``k = ceil(span / block)`` blocks, the last one cut to the span."""
    block = min(block, span)
    k = math.ceil(span / block)
    lengths = np.full(k, block)
    lengths[-1] = span - (k - 1) * block
    return rng.integers(0, span, size=(resamples, k)), lengths


def _listed(items, single: type | tuple[type, ...], ndim: int | None = None) -> list:
    """``items`` as a list of per-sequence items: one item (of type ``single``, or an array of ``ndim``) or many."""
    if isinstance(items, single) and (ndim is None or np.ndim(items) == ndim):
        return [items]
    return list(items)


# ---------------------------------------------------------------------------------------------
# Item bootstrap: items (segments, pairs, frames) of one sequence, each at a frame index


@dataclass(frozen=True)
class _Items:
    """One sequence's item values binned by frame on the circle of its frame span (first to last item frame).

    ``cum_sum`` / ``cum_count``: cumulative per-frame sums of the values and counts of the items over
    the span laid out twice, so that a block may wrap around the end.
    """

    span: int
    cum_sum: np.ndarray
    cum_count: np.ndarray
    total: float
    count: int

    @classmethod
    def of(cls, frames: np.ndarray, values: np.ndarray) -> _Items:
        frames = np.asarray(frames, dtype=np.int64).ravel()
        values = np.asarray(values, dtype=np.float64).ravel()
        if frames.shape != values.shape:
            raise ValueError(f"{len(values)} values but {len(frames)} frame indices")
        if not len(frames):
            raise ValueError("a sequence has nothing to resample (no segments, frame pairs or frames)")
        if not np.isfinite(values).all():
            raise ValueError("the values to resample must be finite")
        offset = frames - frames.min()
        span = int(offset.max()) + 1
        sums = np.bincount(offset, weights=values, minlength=span)
        counts = np.bincount(offset, minlength=span).astype(np.float64)
        zero = np.zeros(1)
        return cls(span, np.concatenate([zero, np.cumsum(np.tile(sums, 2))]),
                   np.concatenate([zero, np.cumsum(np.tile(counts, 2))]), float(values.sum()), len(values))

    def bootstrap(self, block: int, resamples: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Sums and counts (resamples,) of the items in circular moving-block resamples of the span."""
        starts, lengths = _block_starts(self.span, block, resamples, rng)
        ends = starts + lengths
        return ((self.cum_sum[ends] - self.cum_sum[starts]).sum(axis=1),
                (self.cum_count[ends] - self.cum_count[starts]).sum(axis=1))

    def sign_flips(self, block: int, resamples: int, rng: np.random.Generator) -> np.ndarray:
        """Sums (resamples,) of the values with the sign of each run of ``block`` frames from the first flipped at random."""
        edges = np.unique(np.minimum(np.arange(0, self.span + block, block), self.span))
        block_sums = self.cum_sum[edges[1:]] - self.cum_sum[edges[:-1]]
        signs = rng.integers(0, 2, size=(resamples, len(block_sums))) * 2.0 - 1.0
        return signs @ block_sums


def _item_bootstrap(items: list[_Items], config: BootstrapConfig, pooling: str,
                    transform: Callable[[np.ndarray], np.ndarray] | None = None) -> tuple[float, np.ndarray]:
    """The statistic of the items and its bootstrap replicates; each sequence is resampled on its own."""
    _check_pooling(pooling)
    if not items:
        raise ValueError("no sequences to resample")
    rng = np.random.default_rng(config.seed)
    drawn = [s.bootstrap(config.block_frames, config.resamples, rng) for s in items]
    reps = _means([s for s, _ in drawn], [n for _, n in drawn], pooling, transform)
    estimate = _means([np.array([s.total]) for s in items], [np.array([float(s.count)]) for s in items], pooling,
                      transform)[0]
    return float(estimate), reps


def _item_paired(statistic: str, items: list[_Items], config: BootstrapConfig, pooling: str,
                 scale: float) -> PairedResult:
    """Bootstrap interval of the mean of the difference series and its block sign-flip p-value."""
    estimate, reps = _item_bootstrap(items, config, pooling)
    rng = np.random.default_rng([config.seed, 1])
    flipped = [s.sign_flips(config.block_frames, config.resamples, rng) for s in items]
    null = _means(flipped, [np.full(config.resamples, float(s.count)) for s in items], pooling)
    return PairedResult(statistic, float(estimate * scale), _interval(estimate * scale, reps * scale, config),
                        float(_p_value(estimate, null)), int(sum(s.count for s in items)), reps * scale)


def drift_interval(
    segments: Segments | Sequence[Segments],
    config: BootstrapConfig | None = None,
    statistic: DriftStatistic = "t_rel",
    pooling: Pooling = "micro",
) -> Interval:
    """Item-bootstrap interval of the devkit drift of the segments of one or more sequences.

    ``statistic``: ``t_rel`` (mean ``t_err``, in %) or ``r_rel`` (mean ``r_err``, in deg/100 m).
    ``pooling``: ``micro`` is the devkit's pooled mean over all segments of all sequences
    (:func:`kittiodom.eval.drift.pool`, the leaderboard's figure); ``macro`` the unweighted mean
    over sequences of each sequence's mean. Each sequence's start frames are resampled in circular
    blocks of ``config.block_frames`` frames (a segment goes with the block of its start frame),
    the sequences independently. This resamples the segments as scored: it is much narrower than
    the spread of the drift over repeated runs (see the module docstring), for which use
    :func:`trajectory_intervals`.
    """
    config = config or BootstrapConfig()
    _check_drift(statistic)
    items = [_Items.of(s.first_frame, s.t_err if statistic == "t_rel" else s.r_err) for s in _listed(segments, Segments)]
    estimate, reps = _item_bootstrap(items, config, pooling)
    scale = _DRIFT_SCALE[statistic]
    return _interval(estimate * scale, reps * scale, config)


def interval_t_rel(
    segments: Segments | Sequence[Segments], config: BootstrapConfig | None = None, pooling: Pooling = "micro"
) -> Interval:
    """t_rel in % with its item-bootstrap interval (:func:`drift_interval`)."""
    return drift_interval(segments, config, "t_rel", pooling)


def interval_r_rel(
    segments: Segments | Sequence[Segments], config: BootstrapConfig | None = None, pooling: Pooling = "micro"
) -> Interval:
    """r_rel in deg/100 m with its item-bootstrap interval (:func:`drift_interval`)."""
    return drift_interval(segments, config, "r_rel", pooling)


def paired_difference(
    a: Segments | Sequence[Segments],
    b: Segments | Sequence[Segments],
    config: BootstrapConfig | None = None,
    statistic: DriftStatistic = "t_rel",
    pooling: Pooling = "micro",
) -> PairedResult:
    """Drift of method A minus method B on the same sequences (``a[i]``, ``b[i]``: sequence i), item bootstrap.

    Segments are matched by (sequence, first frame, length); only segments both methods have count.
    The statistic is the mean of ``t_err_a − t_err_b`` in % (``t_rel``) or of ``r_err_a − r_err_b``
    in deg/100 m (``r_rel``), pooled (``micro``) or per-sequence means averaged (``macro``); on fully
    matched segments it is the difference of the two methods' t_rel. The interval resamples the
    matched difference series in blocks (the same blocks for both methods); the p-value comes from
    ``resamples`` random sign flips of whole blocks of differences. Like :func:`drift_interval`, it
    treats the segments as scored; :func:`paired_trajectories` accounts for the runs' variability.
    """
    config = config or BootstrapConfig()
    _check_drift(statistic)
    a_list, b_list = _listed(a, Segments), _listed(b, Segments)
    if len(a_list) != len(b_list):
        raise ValueError(f"method A has {len(a_list)} sequences, method B {len(b_list)}")
    items = []
    for i, (sa, sb) in enumerate(zip(a_list, b_list, strict=True)):
        la, lb = np.asarray(sa.length, np.float64), np.asarray(sb.length, np.float64)
        lengths = np.unique(np.concatenate([la, lb]))
        key_a = np.asarray(sa.first_frame, np.int64) * len(lengths) + np.searchsorted(lengths, la)
        key_b = np.asarray(sb.first_frame, np.int64) * len(lengths) + np.searchsorted(lengths, lb)
        common, ia, ib = np.intersect1d(key_a, key_b, assume_unique=True, return_indices=True)
        if not len(common):
            raise ValueError(f"sequence {i}: the two methods have no segment in common")
        va, vb = (sa.t_err, sb.t_err) if statistic == "t_rel" else (sa.r_err, sb.r_err)
        items.append(_Items.of(np.asarray(sa.first_frame)[ia], np.asarray(va, np.float64)[ia] - np.asarray(vb, np.float64)[ib]))
    return _item_paired(DRIFT_KEYS[statistic], items, config, pooling, _DRIFT_SCALE[statistic])


def interval_pair_mean(
    values: np.ndarray | Sequence[np.ndarray],
    pair_frames: np.ndarray | Sequence[np.ndarray],
    config: BootstrapConfig | None = None,
    pooling: Pooling = "micro",
) -> Interval:
    """Item-bootstrap interval of the mean of a per-pair error (RTE in m, RRE in deg, …), in its unit.

    ``values[i]`` (one array per sequence, or one array for one sequence) holds one error per
    consecutive frame pair, ``pair_frames[i]`` the pairs' source frames
    (:attr:`SequenceMetrics.pair_frames`); pairs are resampled in blocks of ``config.block_frames``.
    """
    config = config or BootstrapConfig()
    values_list, frames_list = _listed(values, np.ndarray, 1), _listed(pair_frames, np.ndarray, 1)
    if len(values_list) != len(frames_list):
        raise ValueError(f"{len(values_list)} sequences of values but {len(frames_list)} of pair frames")
    items = [_Items.of(f, v) for v, f in zip(values_list, frames_list, strict=True)]
    return _interval(*_item_bootstrap(items, config, pooling), config)


def _frame_values(metrics: SequenceMetrics, statistic: str) -> np.ndarray:
    if statistic not in FRAME_STATISTICS:
        raise ValueError(f"unknown frame-to-frame statistic {statistic!r}; choose one of {', '.join(FRAME_STATISTICS)}")
    return metrics.rte_m if statistic == "rte" else metrics.rre_deg


def interval_rte(
    metrics: SequenceMetrics | Sequence[SequenceMetrics], config: BootstrapConfig | None = None, pooling: Pooling = "micro"
) -> Interval:
    """Mean RTE in metres (frame-to-frame translation error) with its item-bootstrap interval."""
    listed = _listed(metrics, SequenceMetrics)
    return interval_pair_mean([m.rte_m for m in listed], [m.pair_frames for m in listed], config, pooling)


def interval_rre(
    metrics: SequenceMetrics | Sequence[SequenceMetrics], config: BootstrapConfig | None = None, pooling: Pooling = "micro"
) -> Interval:
    """Mean RRE in degrees (frame-to-frame rotation error) with its item-bootstrap interval."""
    listed = _listed(metrics, SequenceMetrics)
    return interval_pair_mean([m.rre_deg for m in listed], [m.pair_frames for m in listed], config, pooling)


def paired_pair_difference(
    a_values: np.ndarray | Sequence[np.ndarray],
    a_frames: np.ndarray | Sequence[np.ndarray],
    b_values: np.ndarray | Sequence[np.ndarray],
    b_frames: np.ndarray | Sequence[np.ndarray],
    config: BootstrapConfig | None = None,
    pooling: Pooling = "micro",
    statistic: str = "pair_error",
) -> PairedResult:
    """Mean per-pair error of A minus B (unit of the values), pairs matched by (sequence, pair frame).

    ``*_values[i]`` hold one error per consecutive frame pair of sequence i (RTE in m, RRE in deg),
    ``*_frames[i]`` the pairs' source frames; only pairs both methods scored count. Interval and
    block sign-flip p-value as in :func:`paired_difference`.
    """
    config = config or BootstrapConfig()
    av, af = _listed(a_values, np.ndarray, 1), _listed(a_frames, np.ndarray, 1)
    bv, bf = _listed(b_values, np.ndarray, 1), _listed(b_frames, np.ndarray, 1)
    if not len(av) == len(af) == len(bv) == len(bf):
        raise ValueError("both methods need values and pair frames for the same number of sequences")
    items = []
    for i, (va, fa, vb, fb) in enumerate(zip(av, af, bv, bf, strict=True)):
        if len(va) != len(fa) or len(vb) != len(fb):
            raise ValueError(f"sequence {i}: one value per pair frame is needed")
        common, ia, ib = np.intersect1d(np.asarray(fa, np.int64), np.asarray(fb, np.int64), assume_unique=True,
                                        return_indices=True)
        if not len(common):
            raise ValueError(f"sequence {i}: the two methods have no frame pair in common")
        items.append(_Items.of(common, np.asarray(va, np.float64)[ia] - np.asarray(vb, np.float64)[ib]))
    return _item_paired(statistic, items, config, pooling, 1.0)


def paired_frame_difference(
    a: SequenceMetrics | Sequence[SequenceMetrics],
    b: SequenceMetrics | Sequence[SequenceMetrics],
    config: BootstrapConfig | None = None,
    statistic: FrameStatistic = "rte",
    pooling: Pooling = "micro",
) -> PairedResult:
    """Mean RTE (m) or RRE (deg) of method A minus method B, pairs matched by (sequence, pair frame)."""
    a_list, b_list = _listed(a, SequenceMetrics), _listed(b, SequenceMetrics)
    if len(a_list) != len(b_list):
        raise ValueError(f"method A has {len(a_list)} sequences, method B {len(b_list)}")
    key = "rte_m" if statistic == "rte" else "rre_deg"
    return paired_pair_difference([_frame_values(m, statistic) for m in a_list], [m.pair_frames for m in a_list],
                                  [_frame_values(m, statistic) for m in b_list], [m.pair_frames for m in b_list],
                                  config, pooling, key)


def interval_ate(
    gt_positions: np.ndarray | Sequence[np.ndarray],
    est_positions: np.ndarray | Sequence[np.ndarray],
    frames: np.ndarray | Sequence[np.ndarray] | None = None,
    config: BootstrapConfig | None = None,
    pooling: Pooling = "micro",
) -> Interval:
    """ATE RMSE in metres with its item-bootstrap interval (the frames' squared errors resampled).

    ``gt_positions[i]`` / ``est_positions[i]``: (N, 3) camera-0 positions of sequence i *after* the
    alignment (``SequenceMetrics.gt_aligned.positions`` / ``est_aligned.positions``); ``frames[i]``
    their frame indices (default 0..N-1). The alignment is held fixed, and the errors are those of
    this one run: the interval says how the RMSE depends on which stretches of the drive it is taken
    over, not how it would vary over runs (ATE accumulates drift over the whole sequence; for that
    use :func:`trajectory_intervals`). ``micro``: RMSE over all frames of all sequences (``ate_m``
    of a sequence scored in pieces); ``macro``: the mean of the sequences' RMSEs.
    """
    config = config or BootstrapConfig()
    gts, ests = _listed(gt_positions, np.ndarray, 2), _listed(est_positions, np.ndarray, 2)
    if len(gts) != len(ests):
        raise ValueError(f"{len(gts)} ground-truth sequences but {len(ests)} estimates")
    frames_list = [np.arange(len(g)) for g in gts] if frames is None else _listed(frames, np.ndarray, 1)
    if len(frames_list) != len(gts):
        raise ValueError(f"{len(gts)} sequences of positions but {len(frames_list)} of frames")
    items = []
    for g, e, f in zip(gts, ests, frames_list, strict=True):
        g, e = np.asarray(g, dtype=np.float64), np.asarray(e, dtype=np.float64)
        if g.shape != e.shape or g.ndim != 2 or g.shape[1] != 3:
            raise ValueError(f"positions must be two (N, 3) arrays of the same frames, got {g.shape} and {e.shape}")
        items.append(_Items.of(f, ((g - e) ** 2).sum(axis=1)))
    return _interval(*_item_bootstrap(items, config, pooling, transform=np.sqrt), config)


# ---------------------------------------------------------------------------------------------
# Trajectory bootstrap: per-frame error motions resampled, trajectories recomposed, metrics recomputed


@dataclass(frozen=True)
class _Drive:
    """One sequence's ground truth: rigid motions, and the devkit segments it defines."""

    gt: np.ndarray
    """(N, 4, 4) rigid poses anchored at the first frame."""
    motions: np.ndarray
    """(N-1, 4, 4) ``P_i⁻¹ P_{i+1}``."""
    first: np.ndarray
    last: np.ndarray
    length: np.ndarray
    delta: np.ndarray
    """(S, 4, 4) ground-truth motion of each segment, ``P_first⁻¹ P_last``."""

    @classmethod
    def of(cls, gt_poses: np.ndarray, lengths: tuple[float, ...]) -> _Drive:
        first, last, length = segment_ends(path_distances(gt_poses), lengths, STEP, None, np.float64)
        g = nearest_rigid(gt_poses)
        g = inverse(g[0]) @ g
        return cls(g, inverse(g[:-1]) @ g[1:], first, last, length, inverse(g[first]) @ g[last])

    def error_motions(self, est_poses: np.ndarray) -> np.ndarray:
        """(N-1, 4, 4) per-frame error motions ``(P_i⁻¹ P_{i+1})⁻¹ (P̂_i⁻¹ P̂_{i+1})`` of rigid estimated poses."""
        e = nearest_rigid(est_poses)
        return inverse(self.motions) @ (inverse(e[:-1]) @ e[1:])

    def chunk(self, resamples: int) -> int:
        """Resampled trajectories computed at once (positions of every frame, poses at segment starts)."""
        starts = len(np.unique(self.first))
        return max(1, min(resamples, _CHUNK_BYTES // (8 * (3 * len(self.gt) + 12 * starts + 64))))

    def replay(self, rot_errors: np.ndarray, t_errors: np.ndarray, index: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sums over the segments of ``t_err`` and ``r_err`` (R,), and the positions (N, R, 3), of the R
        trajectories driven by the ground-truth motions with error motions ``index`` (N-1, R) of the
        error rotations ``rot_errors`` (M, 3, 3) and translations ``t_errors`` (M, 3).

        The poses are composed frame by frame; a segment's error is taken when its last frame is
        reached, from the pose kept at its first frame, so only the poses at segment starts are kept."""
        n, r = len(self.gt), index.shape[1]
        m_rot, m_t = self.motions[:, :3, :3], self.motions[:, :3, 3]
        starts, slot_of_segment = np.unique(self.first, return_inverse=True)
        slot_at = np.full(n, -1)
        slot_at[starts] = np.arange(len(starts))
        kept_rot, kept_pos = np.empty((len(starts), r, 3, 3)), np.empty((len(starts), r, 3))
        order = np.argsort(self.last, kind="stable")
        bounds = np.searchsorted(self.last[order], np.arange(n + 1))
        t_sum, r_sum = np.zeros(r), np.zeros(r)
        pos = np.zeros((n, r, 3))
        rot = np.broadcast_to(np.eye(3), (r, 3, 3)).copy()
        turned, nxt = np.empty((r, 3, 3)), np.empty((r, 3, 3))
        for i in range(n):
            if slot_at[i] >= 0:
                kept_rot[slot_at[i]], kept_pos[slot_at[i]] = rot, pos[i]
            for k in order[bounds[i]:bounds[i + 1]]:  # the segments that end here
                # the segment error (P̂_a⁻¹ P̂_b)⁻¹ Δ = P̂_b⁻¹ (P̂_a Δ) has the translation norm
                # ‖t(P̂_a Δ) − t_b‖ and the rotation trace Σ R_b ⊙ R(P̂_a Δ) = Σ R_a ⊙ (R_b R(Δ)ᵀ)
                rot_a, delta = kept_rot[slot_of_segment[k]], self.delta[k]
                moved_t = (rot_a.reshape(-1, 3) @ delta[:3, 3]).reshape(r, 3) + kept_pos[slot_of_segment[k]]
                t_sum += np.sqrt(((moved_t - pos[i]) ** 2).sum(axis=1)) / self.length[k]
                cos = 0.5 * ((rot_a * (rot.reshape(-1, 3) @ delta[:3, :3].T).reshape(r, 3, 3)).sum(axis=(1, 2)) - 1.0)
                r_sum += np.arccos(np.clip(cos, -1.0, 1.0)) / self.length[k]
            if i == n - 1:
                break
            # P̂*_i · R(P_i⁻¹ P_{i+1}) as one (3R × 3)·(3 × 3) product, then the error motion
            np.matmul(rot.reshape(-1, 3), m_rot[i], out=turned.reshape(-1, 3))
            np.matmul(turned, rot_errors[index[i]], out=nxt)
            pos[i + 1] = pos[i] + (rot.reshape(-1, 3) @ m_t[i]).reshape(r, 3)
            pos[i + 1] += np.einsum("rab,rb->ra", turned, t_errors[index[i]])
            rot, nxt = nxt, rot
        return t_sum, r_sum, pos


def _aligned_sq_errors(gt: np.ndarray, est: np.ndarray, alignment: str) -> np.ndarray:
    """Squared position errors (R, N) of positions ``est`` (R, N, 3) against ``gt`` (N, 3), both starting at
    the origin, after ``alignment`` fitted on each trajectory (batched :func:`kittiodom.eval.align.align`)."""
    n = gt.shape[0]
    if alignment == "scale":
        denom = (est * est).sum(axis=(1, 2))
        s = np.where(denom > 0, (gt[None] * est).sum(axis=(1, 2)) / np.where(denom > 0, denom, 1.0), 1.0)
        est = est * s[:, None, None]
    elif alignment in ("se3", "sim3") and n >= 3:
        mu_s, mu_t = est.mean(axis=1), gt.mean(axis=0)
        xs, xt = est - mu_s[:, None], gt - mu_t
        cov = np.einsum("nj,rnk->rjk", xt, xs) / n
        U, d, Vt = np.linalg.svd(cov)
        S = np.ones((len(est), 3))
        S[np.linalg.det(U) * np.linalg.det(Vt) < 0, 2] = -1.0
        R = U @ (S[:, :, None] * Vt)
        s = (d * S).sum(axis=1) / (xs**2).sum(axis=2).mean(axis=1) if alignment == "sim3" else np.ones(len(est))
        t = mu_t[None] - s[:, None] * np.einsum("rij,rj->ri", R, mu_s)
        est = s[:, None, None] * np.einsum("rij,rnj->rni", R, est) + t[:, None]
    return ((est - gt[None]) ** 2).sum(axis=2)


def _poses(x: np.ndarray | Trajectory, what: str) -> np.ndarray:
    if isinstance(x, Trajectory):
        if len(x.frames) > 1 and np.any(np.diff(x.frames) != 1):
            raise ValueError(f"the {what} must hold consecutive frames (the trajectory bootstrap resamples frame-to-frame "
                             "error motions); score a sparse estimate with the item bootstrap")
        x = x.poses
    poses = np.asarray(x, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) < 2:
        raise ValueError(f"the {what} must be (N, 4, 4) poses of N ≥ 2 consecutive frames, got shape {poses.shape}")
    return poses


def _sequences(x) -> list:
    """One sequence's poses (a Trajectory or an (N, 4, 4) array) as a list of one, or the list given."""
    if isinstance(x, Trajectory) or (isinstance(x, np.ndarray) and x.ndim == 3):
        return [x]
    return list(x)


def _trajectory_inputs(gt, estimates: list, names: list[str]) -> list[tuple[np.ndarray, list[np.ndarray]]]:
    """Per sequence: ground-truth poses and each method's estimated poses of the same frames."""
    gts = _sequences(gt)
    per_method = [_sequences(e) for e in estimates]
    out = []
    for i, g in enumerate(gts):
        g = _poses(g, "ground truth")
        ests = []
        for name, listed in zip(names, per_method, strict=True):
            if len(listed) != len(gts):
                raise ValueError(f"{len(gts)} ground-truth sequences but {len(listed)} for {name}")
            e = _poses(listed[i], name)
            if e.shape != g.shape:
                raise ValueError(f"sequence {i}: {name} has {len(e)} poses, the ground truth {len(g)}")
            ests.append(e)
        out.append((g, ests))
    return out


@dataclass(frozen=True)
class TrajectoryReplicates:
    """The trajectory bootstrap's draws for one method over one or more sequences, kept per sequence
    so that intervals of any subset of the sequences (one, all, micro or macro) come from the same draws.

    Per sequence i: ``point[stat][i]`` is the run's own ``(sum, count)`` (drift: ``t_err`` / ``r_err``
    summed over the devkit segments, count the segments; ``ate``: squared position errors summed over
    the frames, count the frames); ``sums[stat][i]`` (resamples,) the same sums of each replayed run.
    """

    config: BootstrapConfig
    point: dict[str, list[tuple[float, float]]]
    sums: dict[str, list[np.ndarray]]
    counts: dict[str, list[float]]

    def __len__(self) -> int:
        return len(self.point["t_rel"])

    def intervals(self, pooling: Pooling = "micro", sequences: Sequence[int] | None = None) -> dict[str, Interval]:
        """Basic intervals of ``t_rel_pct`` (%), ``r_rel_deg_per_100m`` and ``ate_m`` (m) over the
        sequences at positions ``sequences`` (default: all), pooled as :func:`drift_interval` says."""
        _check_pooling(pooling)
        which = list(range(len(self))) if sequences is None else list(sequences)
        if not which:
            raise ValueError("no sequence to pool")
        resamples = self.config.resamples
        out = {}
        for stat, key, scale, transform, n_key in (("t_rel", "t_rel_pct", _DRIFT_SCALE["t_rel"], None, "t_rel"),
                                                   ("r_rel", "r_rel_deg_per_100m", _DRIFT_SCALE["r_rel"], None, "t_rel"),
                                                   ("ate", "ate_m", 1.0, np.sqrt, "ate")):
            counts = [np.full(resamples, self.counts[n_key][i]) for i in which]
            reps = _means([self.sums[stat][i] for i in which], counts, pooling, transform)
            estimate = _means([np.array([self.point[stat][i][0]]) for i in which],
                              [np.array([self.point[stat][i][1]]) for i in which], pooling, transform)[0]
            interval = _interval(estimate * scale, _reflected(estimate * scale, reps * scale), self.config)
            out[key] = replace(interval, low=max(interval.low, 0.0))  # drift and ATE are never negative
        return out


def trajectory_replicates(
    gt: np.ndarray | Trajectory | Sequence[np.ndarray | Trajectory],
    est: np.ndarray | Trajectory | Sequence[np.ndarray | Trajectory],
    config: BootstrapConfig | None = None,
    alignment: str = "none",
    lengths: tuple[float, ...] = LENGTHS,
) -> TrajectoryReplicates:
    """The trajectory bootstrap's replayed runs of ``est`` (inputs as :func:`trajectory_intervals`),
    one random stream over the sequences in order, for :meth:`TrajectoryReplicates.intervals`."""
    config = config or BootstrapConfig()
    if alignment not in ALIGNMENTS:
        raise ValueError(f"unknown alignment {alignment!r}; choose one of {', '.join(ALIGNMENTS)}")
    rng = np.random.default_rng(config.seed)
    sums: dict[str, list[np.ndarray]] = {"t_rel": [], "r_rel": [], "ate": []}
    counts: dict[str, list[float]] = {"t_rel": [], "ate": []}
    point: dict[str, list[tuple[float, float]]] = {"t_rel": [], "r_rel": [], "ate": []}
    for g, (e,) in _trajectory_inputs(gt, [est], ["estimate"]):
        drive = _Drive.of(g, lengths)
        seg = segment_errors(g, e, lengths=lengths)
        n_seg = float(len(seg))
        point["t_rel"].append((float(np.sum(seg.t_err)), n_seg))
        point["r_rel"].append((float(np.sum(seg.r_err)), n_seg))
        gt_a, est_a, _ = align(nearest_rigid(g), nearest_rigid(e), alignment)
        point["ate"].append((ate_rmse(gt_a, est_a) ** 2 * len(g), float(len(g))))
        errors = drive.error_motions(e)
        rot_errors, t_errors = np.ascontiguousarray(errors[:, :3, :3]), np.ascontiguousarray(errors[:, :3, 3])
        starts, block_lengths = _block_starts(len(errors), config.block_frames, config.resamples, rng)
        t_sum, r_sum, ate_sum = (np.empty(config.resamples) for _ in range(3))
        step = drive.chunk(config.resamples)
        gt_positions = drive.gt[:, :3, 3]
        for lo in range(0, config.resamples, step):
            index = _circular_index(starts[lo:lo + step], block_lengths, len(errors))
            t, r, positions = drive.replay(rot_errors, t_errors, index.T)
            t_sum[lo:lo + step], r_sum[lo:lo + step] = t, r
            ate_sum[lo:lo + step] = _aligned_sq_errors(gt_positions, positions.transpose(1, 0, 2), alignment).sum(axis=1)
        sums["t_rel"].append(t_sum)
        sums["r_rel"].append(r_sum)
        sums["ate"].append(ate_sum)
        counts["t_rel"].append(n_seg)
        counts["ate"].append(float(len(g)))
    return TrajectoryReplicates(config, point, sums, counts)


def trajectory_intervals(
    gt: np.ndarray | Trajectory | Sequence[np.ndarray | Trajectory],
    est: np.ndarray | Trajectory | Sequence[np.ndarray | Trajectory],
    config: BootstrapConfig | None = None,
    pooling: Pooling = "micro",
    alignment: str = "none",
    lengths: tuple[float, ...] = LENGTHS,
) -> dict[str, Interval]:
    """Trajectory-bootstrap intervals of ``t_rel_pct`` (%), ``r_rel_deg_per_100m`` and ``ate_m`` (m).

    ``gt[i]`` / ``est[i]``: camera-0 poses (N, 4, 4) of the same N consecutive frames of sequence i,
    as scored (e.g. ``SequenceMetrics.gt_aligned`` / ``est_aligned``, or the poses as read for
    ``alignment="none"``). The estimates are those of :func:`kittiodom.eval.drift.segment_errors`
    (devkit arithmetic) and of :func:`kittiodom.eval.metrics.evaluate_sequence`'s ATE (true rotations,
    ``alignment`` fitted). Each resample draws circular blocks of ``config.block_frames`` per-frame
    error motions, rebuilds the trajectory on the ground-truth motions, recomputes the devkit
    segments and refits ``alignment`` for the ATE. ``pooling`` as in :func:`drift_interval`; for ATE
    ``micro`` is the RMSE over all frames, ``macro`` the mean of the sequences' RMSEs.
    """
    _check_pooling(pooling)
    return trajectory_replicates(gt, est, config, alignment, lengths).intervals(pooling)


def _circular_index(starts: np.ndarray, block_lengths: np.ndarray, span: int) -> np.ndarray:
    """(R, span) indices into a series of ``span`` items of the circular blocks starting at ``starts`` (R, k)."""
    offsets = np.concatenate([np.arange(n) for n in block_lengths])
    block_of = np.repeat(np.arange(len(block_lengths)), block_lengths)
    return (starts[:, block_of] + offsets[None]) % span


def paired_trajectories(
    gt: np.ndarray | Trajectory | Sequence[np.ndarray | Trajectory],
    a: np.ndarray | Trajectory | Sequence[np.ndarray | Trajectory],
    b: np.ndarray | Trajectory | Sequence[np.ndarray | Trajectory],
    config: BootstrapConfig | None = None,
    pooling: Pooling = "micro",
    lengths: tuple[float, ...] = LENGTHS,
) -> dict[str, PairedResult]:
    """Drift of method A minus method B, trajectory bootstrap: ``t_rel_pct`` and ``r_rel_deg_per_100m``.

    ``gt[i]``, ``a[i]``, ``b[i]``: camera-0 poses (N, 4, 4) of the same consecutive frames of
    sequence i, as scored. Both methods have the same devkit segments (the ground truth's), so all
    match. The estimate is the difference of the two devkit means (:func:`kittiodom.eval.drift.segment_errors`).
    The interval draws the same circular blocks of per-frame error motions for both methods and
    recomputes the difference; the p-value swaps the two methods' error motions in random whole
    blocks of ``config.block_frames`` frames (``resamples`` times) and recomputes the difference
    of the two hybrid trajectories: under "no difference" the methods are exchangeable block by
    block, and a swap flips the sign of that block's share of the difference.
    """
    config = config or BootstrapConfig()
    _check_pooling(pooling)
    boot_rng, swap_rng = np.random.default_rng(config.seed), np.random.default_rng([config.seed, 1])
    reps: dict[str, list[np.ndarray]] = {"t_rel": [], "r_rel": []}
    null: dict[str, list[np.ndarray]] = {"t_rel": [], "r_rel": []}
    point: dict[str, list[float]] = {"t_rel": [], "r_rel": []}
    counts = []
    for g, (ea, eb) in _trajectory_inputs(gt, [a, b], ["method A", "method B"]):
        drive = _Drive.of(g, lengths)
        sa, sb = segment_errors(g, ea, lengths=lengths), segment_errors(g, eb, lengths=lengths)
        point["t_rel"].append(float(np.sum(sa.t_err - sb.t_err)))
        point["r_rel"].append(float(np.sum(sa.r_err - sb.r_err)))
        counts.append(float(len(sa)))
        both = np.concatenate([drive.error_motions(ea), drive.error_motions(eb)])  # A's error motions, then B's
        both_rot, both_t = np.ascontiguousarray(both[:, :3, :3]), np.ascontiguousarray(both[:, :3, 3])
        span = len(both) // 2
        starts, block_lengths = _block_starts(span, config.block_frames, config.resamples, boot_rng)
        block_of = np.arange(span) // min(config.block_frames, span)
        swaps = swap_rng.integers(0, 2, size=(config.resamples, int(block_of[-1]) + 1)).astype(bool)
        boot = {k: np.empty(config.resamples) for k in ("t_rel", "r_rel")}
        flip = {k: np.empty(config.resamples) for k in ("t_rel", "r_rel")}
        step = drive.chunk(config.resamples)
        for lo in range(0, config.resamples, step):
            index = _circular_index(starts[lo:lo + step], block_lengths, span)
            ta, ra, _ = drive.replay(both_rot, both_t, index.T)
            tb, rb, _ = drive.replay(both_rot, both_t, index.T + span)
            boot["t_rel"][lo:lo + step], boot["r_rel"][lo:lo + step] = ta - tb, ra - rb
            swapped = swaps[lo:lo + step].T[block_of]  # (pairs, resamples): take B's error motion
            frame = np.arange(span)[:, None]
            ta, ra, _ = drive.replay(both_rot, both_t, frame + span * swapped)
            tb, rb, _ = drive.replay(both_rot, both_t, frame + span * ~swapped)
            flip["t_rel"][lo:lo + step], flip["r_rel"][lo:lo + step] = ta - tb, ra - rb
        for k in ("t_rel", "r_rel"):
            reps[k].append(boot[k])
            null[k].append(flip[k])
    out = {}
    n_segments = int(sum(counts))
    for stat in ("t_rel", "r_rel"):
        scale = _DRIFT_SCALE[stat]
        full = [np.full(config.resamples, n) for n in counts]
        estimate = _means([np.array([s]) for s in point[stat]], [np.array([n]) for n in counts], pooling)[0]
        boot_stat = _reflected(estimate * scale, _means(reps[stat], full, pooling) * scale)
        null_stat = _means(null[stat], full, pooling)
        out[DRIFT_KEYS[stat]] = PairedResult(DRIFT_KEYS[stat], float(estimate * scale),
                                             _interval(estimate * scale, boot_stat, config),
                                             float(_p_value(estimate, null_stat)), n_segments, boot_stat)
    return out
