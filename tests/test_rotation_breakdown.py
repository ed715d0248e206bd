"""scripts/rotation_breakdown.py on the real KITTI 00 ground truth and estimates built from it."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from kittiodom.kitti import read_poses, write_poses
from kittiodom.trajectory import Trajectory

ROOT = Path(__file__).resolve().parents[1]
POSES = ROOT / "tests" / "data" / "kitti" / "poses"
FRAMES = 600


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "rotation_breakdown.py"), *args],
                          capture_output=True, text=True, timeout=120)


def _estimate(P: np.ndarray, yaw_scale: float, yaw_noise_deg: float = 0.0) -> np.ndarray:
    """Poses whose frame-to-frame yaw is scaled (and given white noise of that standard deviation,
    seeded) and whose pitch and roll changes are dropped."""
    dT = np.linalg.inv(P[:-1]) @ P[1:]
    angles = Rotation.from_matrix(dT[:, :3, :3]).as_euler("YXZ")
    yaw = yaw_scale * angles[:, 0] + np.radians(yaw_noise_deg) * np.random.default_rng(0).standard_normal(len(dT))
    dT[:, :3, :3] = Rotation.from_euler("YXZ", np.c_[yaw, np.zeros((len(dT), 2))]).as_matrix()
    out = [P[0]]
    for step in dT:
        out.append(out[-1] @ step)
    return np.array(out)


def test_breakdown_finds_a_shrunk_yaw_and_unlearned_pitch_and_roll(tmp_path):
    truth = read_poses(POSES / "00.txt").poses[:FRAMES]
    (tmp_path / "gt").mkdir()
    (tmp_path / "est").mkdir()
    write_poses(tmp_path / "gt" / "00.txt", truth)
    write_poses(tmp_path / "est" / "00.txt", _estimate(truth, 0.8))
    run = _run(str(tmp_path / "est"), "--gt", str(tmp_path / "gt"), "--csv", str(tmp_path / "out.csv"))
    assert run.returncode == 0, run.stderr
    assert "yaw_slope" in run.stdout
    row = pd.read_csv(tmp_path / "out.csv", dtype={"sequence": str}).set_index("sequence").loc["00"]
    assert row["pairs"] == FRAMES - 1
    assert abs(row["yaw_slope"] - 0.8) < 0.01 and row["yaw_corr"] > 0.999
    for axis in ("pitch", "roll"):  # not estimated at all: the error is the true change
        assert abs(row[f"{axis}_mean_abs_error_deg"] - row[f"{axis}_mean_abs_true_deg"]) < 1e-6
    # with the truth put in for the wrong parts the error shrinks; with both it would vanish
    assert row["rre_true_yaw_deg"] < row["rre_deg"] and row["rre_true_pitch_roll_deg"] < row["rre_deg"]
    assert row["rre_true_pitch_roll_deg"] > 0.01


def test_an_estimate_with_gaps_is_scored_on_its_consecutive_frames(tmp_path):
    truth = read_poses(POSES / "00.txt")
    frames = np.r_[0:100, 200:300]
    (tmp_path / "est").mkdir()
    write_poses(tmp_path / "est" / "00.txt", truth.select(frames))
    run = _run(str(tmp_path / "est"), "--gt", str(POSES), "--csv", str(tmp_path / "out.csv"))
    assert run.returncode == 0, run.stderr
    row = pd.read_csv(tmp_path / "out.csv", dtype={"sequence": str}).set_index("sequence").loc["00"]
    # the frames 99 -> 200 jump is not a pair; the true poses make every error zero
    assert row["pairs"] == 198 and row["rre_deg"] < 1e-6 and abs(row["yaw_slope"] - 1.0) < 1e-6


def test_bad_input_is_one_line(tmp_path):
    truth = read_poses(POSES / "00.txt").poses[:FRAMES]
    (tmp_path / "est").mkdir()
    (tmp_path / "gt").mkdir()
    write_poses(tmp_path / "est" / "00.txt", truth)
    write_poses(tmp_path / "gt" / "00.txt", truth[:100])
    run = _run(str(tmp_path / "est"), "--gt", str(tmp_path / "gt"))
    assert run.returncode == 2 and run.stderr.count("\n") == 1
    assert "00.txt" in run.stderr and f"frames up to {FRAMES - 1}, the ground truth 100 poses" in run.stderr
    run = _run(str(tmp_path), "--gt", str(POSES))
    assert run.returncode == 2 and "no SEQ.txt poses" in run.stderr and run.stderr.count("\n") == 1
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "00.txt").write_text("1 0 0\n")
    run = _run(str(tmp_path / "bad"), "--gt", str(POSES))
    assert run.returncode == 2 and "00.txt:1: expected 12 or 13 values, found 3" in run.stderr
    assert run.stderr.count("\n") == 1


def test_drift_is_split_between_the_turns_and_the_translation():
    """The estimate's under-turning is all of its drift: with the true yaw put in only the dropped
    pitch and roll are left, with the true rotation nothing; the true translation cures nothing."""
    spec = importlib.util.spec_from_file_location("rotation_breakdown", ROOT / "scripts" / "rotation_breakdown.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    drift_breakdown = script.drift_breakdown
    from kittiodom.eval.metrics import evaluate_sequence
    from kittiodom.trajectory import Trajectory

    truth = read_poses(POSES / "00.txt").poses[:1200]
    estimate = Trajectory.dense(_estimate(truth, 0.8))
    out = drift_breakdown(estimate, Trajectory.dense(truth))
    scored = evaluate_sequence(Trajectory.dense(truth), estimate).values
    assert abs(out["t_rel_pct"] - scored["t_rel_pct"]) < 1e-6 * scored["t_rel_pct"]
    assert abs(out["r_rel_deg_per_100m"] - scored["r_rel_deg_per_100m"]) < 1e-6 * scored["r_rel_deg_per_100m"]
    assert out["t_rel_pct"] > 5.0
    assert out["t_rel_true_rotation_pct"] < 1e-6
    assert 0 < out["t_rel_true_yaw_pct"] < 0.2 * out["t_rel_pct"]
    assert abs(out["t_rel_true_translation_pct"] - out["t_rel_pct"]) < 0.1 * out["t_rel_pct"]
    # the shrunk yaw has no scatter: the line alone is all of the yaw's drift, the scatter none of it
    assert abs(out["t_rel_yaw_shrink_only_pct"] - out["t_rel_pct"]) < 0.05 * out["t_rel_pct"]
    assert abs(out["t_rel_yaw_scatter_only_pct"] - out["t_rel_true_yaw_pct"]) < 0.05 * out["t_rel_true_yaw_pct"]
    # and the other way round: an unbiased yaw with scatter drifts by its scatter only
    noisy = _estimate(truth, 1.0, yaw_noise_deg=0.3)
    out = drift_breakdown(Trajectory.dense(noisy), Trajectory.dense(truth))
    assert out["t_rel_pct"] > 2 * out["t_rel_true_yaw_pct"]
    assert abs(out["t_rel_yaw_scatter_only_pct"] - out["t_rel_pct"]) < 0.1 * out["t_rel_pct"]
    assert abs(out["t_rel_yaw_shrink_only_pct"] - out["t_rel_true_yaw_pct"]) < 0.2 * out["t_rel_true_yaw_pct"]
    with np.testing.assert_raises(ValueError):
        drift_breakdown(Trajectory(estimate.poses[::2], np.arange(0, 1200, 2)), Trajectory.dense(truth))


def test_two_estimates_mixed_put_each_drift_where_it_comes_from(tmp_path):
    truth = read_poses(POSES / "00.txt").poses[:FRAMES]
    slow = truth.copy()  # the true turns, every frame-to-frame translation 10 % short
    steps = np.linalg.inv(truth[:-1]) @ truth[1:]
    steps[:, :3, 3] *= 0.9
    for i, step in enumerate(steps):
        slow[i + 1] = slow[i] @ step
    for name, poses in (("gt", truth), ("turns", _estimate(truth, 0.8)), ("slow", slow)):
        (tmp_path / name).mkdir()
        write_poses(tmp_path / name / "00.txt", poses)
    run = _run(str(tmp_path / "turns"), "--gt", str(tmp_path / "gt"), "--compare", str(tmp_path / "slow"),
               "--csv", str(tmp_path / "out.csv"))
    assert run.returncode == 0, run.stderr
    row = pd.read_csv(tmp_path / "out.csv", dtype={"sequence": str}).set_index("sequence").loc["00"]
    # 10 % short steps with the true turns: each segment's end misses by 10 % of the straight line
    # between its ends, which is shorter than the path on a road with corners
    assert 5.0 < row["other_t_rel_pct"] < 10.0
    # the other's true turns with this estimate's true translations: no drift at all
    assert row["t_rel_other_rotation_pct"] < 1e-6
    # the shrunk turns drift whatever the translation; short steps change that drift
    assert row["t_rel_pct"] > 5 and abs(row["t_rel_other_translation_pct"] - row["t_rel_pct"]) > 0.5

    (tmp_path / "gappy").mkdir()
    write_poses(tmp_path / "gappy" / "00.txt", Trajectory(truth[:300], np.r_[0:150, 200:350]))
    run = _run(str(tmp_path / "turns"), "--gt", str(tmp_path / "gt"), "--compare", str(tmp_path / "gappy"))
    assert run.returncode == 2 and run.stderr.count("\n") == 1
    assert "gappy/00.txt" in run.stderr and "every frame in both" in run.stderr
