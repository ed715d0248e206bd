"""``kittiodom.eval.intervals``: measured coverage, paired comparisons on real trajectories, determinism.

Coverage: synthetic estimates of frames 0–1499 of the real KITTI 00 ground truth, each ground-truth
frame-to-frame motion composed with a small random motion (yaw about the camera's y axis and a
translation, AR(1) over frames); the true value of each statistic is its mean over a separate set
of draws. The figures printed in ``docs/statistics.md`` are those of :func:`measure_coverage`.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from conftest import KITTI, TRAJECTORIES

from kittiodom.eval import intervals as iv
from kittiodom.eval.ate import ate_rmse
from kittiodom.eval.drift import segment_errors
from kittiodom.eval.metrics import evaluate_sequence
from kittiodom.eval.rpe import frame_errors
from kittiodom.kitti import read_poses
from kittiodom.trajectory import Trajectory

FRAMES = 1500
SIGMA_YAW = 5e-4
"""rad per frame (0.03°)."""
SIGMA_T = 0.01
"""m per frame and axis."""
PHI = 0.5
"""AR(1) coefficient of the noise from one frame to the next."""
TRUTH_DRAWS = 400
DRAWS = 200
"""Draws for the item bootstrap; the trajectory bootstrap (costlier) uses the first TRAJECTORY_DRAWS."""
TRAJECTORY_DRAWS = 100
RESAMPLES = 200
BLOCK = 25
"""Frames a block: 60 blocks in the 1500 frames (the noise's dependence is a few frames). Coverage grows with
the blocks a sequence holds: with the default 100 (15 blocks here) it is about 92 %, see docs/statistics.md."""


def noisy_estimates(gt: np.ndarray, draws: int, rng: np.random.Generator) -> np.ndarray:
    """(draws, N, 4, 4) estimates ``P̂_{i+1} = P̂_i · (P_i⁻¹ P_{i+1}) · N_i`` with AR(1) noise motions ``N_i``."""
    n = len(gt) - 1
    white = rng.standard_normal((draws, n, 4))
    noise = np.empty_like(white)
    noise[:, 0] = white[:, 0]
    for i in range(1, n):
        noise[:, i] = PHI * noise[:, i - 1] + np.sqrt(1 - PHI**2) * white[:, i]
    yaw, shift = SIGMA_YAW * noise[..., 0], SIGMA_T * noise[..., 1:]
    steps = np.zeros((draws, n, 4, 4))
    steps[..., 0, 0] = steps[..., 2, 2] = np.cos(yaw)
    steps[..., 0, 2], steps[..., 2, 0] = np.sin(yaw), -np.sin(yaw)
    steps[..., 1, 1] = steps[..., 3, 3] = 1.0
    steps[..., :3, 3] = shift
    steps = (np.linalg.inv(gt[:-1]) @ gt[1:])[None] @ steps
    est = np.empty((draws, n + 1, 4, 4))
    est[:, 0] = gt[0]
    for i in range(n):
        est[:, i + 1] = est[:, i] @ steps[:, i]
    return est


def _scores(gt: np.ndarray, est: np.ndarray) -> dict:
    seg = segment_errors(gt, est)
    rte, rre = frame_errors(gt, est)
    return {"segments": seg, "rte": rte, "rre": rre, "t_rel_pct": seg.t_rel_pct, "r_rel_deg_per_100m": seg.r_rel_deg_per_100m,
            "rte_m": float(rte.mean()), "rre_deg": float(rre.mean()), "ate_m": ate_rmse(gt, est)}


@functools.cache
def measure_coverage() -> dict[str, float]:
    """Share of draws whose 95 % interval holds the true value, per scheme and statistic."""
    gt = read_poses(KITTI / "poses" / "00.txt").poses[:FRAMES]
    rng = np.random.default_rng(2024)
    keys = ("t_rel_pct", "r_rel_deg_per_100m", "rte_m", "rre_deg", "ate_m")
    truth_scores = [_scores(gt, e) for _ in range(TRUTH_DRAWS // 200) for e in noisy_estimates(gt, 200, rng)]
    truth = {k: float(np.mean([s[k] for s in truth_scores])) for k in keys}
    est = noisy_estimates(gt, DRAWS, rng)
    scores = [_scores(gt, e) for e in est]
    config = iv.BootstrapConfig(resamples=RESAMPLES, block_frames=BLOCK, seed=7)
    pairs = np.arange(FRAMES - 1)
    hits: dict[str, list[bool]] = {}
    for k, s in enumerate(scores):
        item = {"t_rel_pct": iv.interval_t_rel([s["segments"]], config),
                "r_rel_deg_per_100m": iv.interval_r_rel([s["segments"]], config),
                "rte_m": iv.interval_pair_mean([s["rte"]], [pairs], config),
                "rre_deg": iv.interval_pair_mean([s["rre"]], [pairs], config),
                "ate_m": iv.interval_ate([gt[:, :3, 3]], [est[k, :, :3, 3]], config=config)}
        for key, interval in item.items():
            hits.setdefault(f"item {key}", []).append(interval.contains(truth[key]))
        if k < TRAJECTORY_DRAWS:
            for key, interval in iv.trajectory_intervals(gt, est[k], config).items():
                hits.setdefault(f"trajectory {key}", []).append(interval.contains(truth[key]))
    return {name: float(np.mean(h)) for name, h in hits.items()}


@pytest.mark.parametrize("name", ["trajectory t_rel_pct", "trajectory r_rel_deg_per_100m", "trajectory ate_m", "item rte_m",
                                  "item rre_deg"])
def test_the_95_percent_interval_covers_the_true_value(name):
    assert 0.90 <= measure_coverage()[name] <= 0.99


@pytest.mark.parametrize("name", ["item t_rel_pct", "item r_rel_deg_per_100m", "item ate_m"])
def test_the_item_bootstrap_of_drift_and_ate_covers_far_less_than_95_percent(name):
    # the documented limitation (docs/statistics.md): segments overlap for up to ~1000 frames and
    # ATE accumulates the drift of the whole run, further than any block of a 1500-frame drive
    assert measure_coverage()[name] < 0.8


# ---------------------------------------------------------------------------------------------
# Real trajectories: ORB-SLAM2 and S-PTAM on KITTI 00


@functools.cache
def _real(name: str):
    return evaluate_sequence(read_poses(KITTI / "poses" / "00.txt"), read_poses(TRAJECTORIES / f"kitti00_{name}.txt"))


def test_orb_slam2_drifts_less_than_s_ptam_beyond_the_interval():
    orb, sptam = _real("orb_slam2"), _real("s_ptam")
    assert orb.values["t_rel_pct"] < sptam.values["t_rel_pct"]
    config = iv.BootstrapConfig(resamples=1000)
    for statistic, key in (("t_rel", "t_rel_pct"), ("r_rel", "r_rel_deg_per_100m")):
        result = iv.paired_difference([orb.segments], [sptam.segments], config, statistic)
        assert result.estimate == pytest.approx(orb.values[key] - sptam.values[key], rel=1e-12)
        assert result.interval.high < 0 and result.holds() and result.holds(0.99)
        assert result.p_value == pytest.approx(1 / 1001)
        assert result.n_segments == orb.values["segments"] == 3283
    rte = iv.paired_frame_difference(orb, sptam, config, "rte")
    assert rte.estimate == pytest.approx(orb.values["rte_m"] - sptam.values["rte_m"])
    assert rte.holds() and rte.p_value < 0.01 and rte.n_segments == 4540


def test_a_trajectory_against_itself_differs_by_nothing():
    orb = _real("orb_slam2")
    config = iv.BootstrapConfig(resamples=300)
    for result in (iv.paired_difference([orb.segments], [orb.segments], config),
                   iv.paired_difference([orb.segments], [orb.segments], config, "r_rel", "macro"),
                   iv.paired_frame_difference(orb, orb, config, "rre")):
        assert result.estimate == 0.0
        assert result.interval.contains(0.0) and not result.holds()
        assert result.p_value == 1.0
    gt, est = read_poses(KITTI / "poses" / "00.txt"), read_poses(TRAJECTORIES / "kitti00_orb_slam2.txt")
    for result in iv.paired_trajectories(gt, est, est, iv.BootstrapConfig(resamples=20)).values():
        assert result.estimate == 0.0 and result.interval.contains(0.0) and result.p_value == 1.0


def test_only_segments_both_methods_have_are_compared():
    orb, sptam = _real("orb_slam2").segments, _real("s_ptam").segments
    keep = orb.first_frame >= 1000
    cut = type(orb)(*(getattr(orb, f)[keep] for f in ("first_frame", "length", "speed", "t_err", "r_err")))
    result = iv.paired_difference(cut, sptam, iv.BootstrapConfig(resamples=100))
    assert result.n_segments == int(keep.sum())
    assert result.estimate == pytest.approx(100 * float(np.mean(orb.t_err[keep] - sptam.t_err[keep])))


def test_micro_pools_segments_and_macro_averages_sequences():
    orb, sptam = _real("orb_slam2").segments, _real("s_ptam").segments
    short = type(orb)(*(getattr(orb, f)[:500] for f in ("first_frame", "length", "speed", "t_err", "r_err")))
    config = iv.BootstrapConfig(resamples=200)
    micro = iv.interval_t_rel([short, sptam], config)
    macro = iv.interval_t_rel([short, sptam], config, pooling="macro")
    assert micro.estimate == pytest.approx(100 * np.concatenate([short.t_err, sptam.t_err]).mean())
    assert macro.estimate == pytest.approx((short.t_rel_pct + sptam.t_rel_pct) / 2)
    for interval in (micro, macro):
        assert interval.low < interval.estimate < interval.high


def test_intervals_on_one_run_bracket_its_estimates():
    orb = _real("orb_slam2")
    config = iv.BootstrapConfig(resamples=300)
    for interval, key in ((iv.interval_t_rel(orb.segments, config), "t_rel_pct"),
                          (iv.interval_r_rel(orb.segments, config), "r_rel_deg_per_100m"),
                          (iv.interval_rte(orb, config), "rte_m"), (iv.interval_rre(orb, config), "rre_deg"),
                          (iv.interval_ate(orb.gt_aligned.positions, orb.est_aligned.positions, config=config), "ate_m")):
        # ATE: the aligned poses of SequenceMetrics keep the rotations as read, ate_m true rotations
        assert interval.estimate == pytest.approx(orb.values[key], rel=1e-9 if key != "ate_m" else 1e-5)
        assert interval.low < interval.estimate < interval.high
        assert (interval.level, interval.resamples) == (0.95, 300)


@pytest.mark.parametrize("alignment", ["none", "se3", "sim3", "scale"])
def test_trajectory_bootstrap_estimates_are_the_metrics_and_its_intervals_bracket_them(alignment):
    gt = read_poses(KITTI / "poses" / "00.txt").poses[:700]
    est = noisy_estimates(gt, 2, np.random.default_rng(1))
    est[1, :, :3, 3] *= 1.02  # a scale error, for the alignments that fit one
    config = iv.BootstrapConfig(resamples=40)
    metrics = [evaluate_sequence(Trajectory.dense(gt), Trajectory.dense(e), alignment) for e in est]
    scored = [(m.gt_aligned, m.est_aligned) for m in metrics]
    for pooling in ("micro", "macro"):
        result = iv.trajectory_intervals([g for g, _ in scored], [e for _, e in scored], config, pooling, alignment)
        for key in ("t_rel_pct", "r_rel_deg_per_100m", "ate_m"):
            values = [m.values[key] for m in metrics]
            if pooling == "macro":
                expected = float(np.mean(values))
            elif key == "ate_m":
                expected = float(np.sqrt(np.mean(np.square(values))))
            else:
                expected = float(np.mean(np.concatenate([100 * m.segments.t_err if key == "t_rel_pct" else m.segments.r_err
                                                         * np.degrees(1.0) * 100 for m in metrics])))
            assert result[key].estimate == pytest.approx(expected, rel=1e-6), key
            assert 0 <= result[key].low < result[key].estimate < result[key].high


# ---------------------------------------------------------------------------------------------
# Determinism, configuration, formatting


def test_the_same_seed_gives_the_same_interval_and_another_seed_another():
    seg = _real("s_ptam").segments
    a = iv.interval_t_rel([seg], iv.BootstrapConfig(resamples=200, seed=3))
    assert a == iv.interval_t_rel([seg], iv.BootstrapConfig(resamples=200, seed=3))
    assert a != iv.interval_t_rel([seg], iv.BootstrapConfig(resamples=200, seed=4))
    gt = read_poses(KITTI / "poses" / "00.txt").poses[:600]
    est = noisy_estimates(gt, 1, np.random.default_rng(0))[0]
    config = iv.BootstrapConfig(resamples=30, seed=5)
    assert iv.trajectory_intervals(gt, est, config) == iv.trajectory_intervals(gt, est, config)


@pytest.mark.parametrize("kwargs, message", [
    ({"level": 1.0}, "level"), ({"level": 0}, "level"), ({"level": "0.9"}, "level"), ({"resamples": 0}, "resamples"),
    ({"resamples": 10.5}, "resamples"), ({"block_frames": 0}, "block_frames"), ({"block_frames": True}, "block_frames"),
    ({"seed": -1}, "seed"),
])
def test_config_rejects_values_out_of_range(kwargs, message):
    with pytest.raises(ValueError, match=message):
        iv.BootstrapConfig(**kwargs)


def test_unknown_choices_and_empty_inputs_are_errors():
    seg = _real("orb_slam2").segments
    with pytest.raises(ValueError, match="pooling"):
        iv.interval_t_rel(seg, pooling="mean")
    with pytest.raises(ValueError, match="statistic"):
        iv.drift_interval(seg, statistic="ate")
    empty = type(seg)(*(np.zeros(0) for _ in range(5)))
    with pytest.raises(ValueError, match="nothing to resample"):
        iv.interval_t_rel([empty])
    with pytest.raises(ValueError, match="in common"):
        iv.paired_difference(seg, type(seg)(seg.first_frame + 5, seg.length, seg.speed, seg.t_err, seg.r_err))


def test_interval_format():
    interval = iv.Interval(1.1312, 1.0475, 1.2249, 0.95, 2000)
    assert interval.format() == "1.13 [1.05, 1.22]"
    assert interval.format(3) == "1.131 [1.048, 1.225]"
