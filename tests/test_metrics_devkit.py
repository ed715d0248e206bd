"""``kittiodom.eval.metrics`` against the plain devkit / toolbox port (tests/devkit_port.py) on real trajectories.

Every figure must agree to 1e-9 relative: the drift (and its segments, per-length and per-speed
curves), ATE, RTE/RRE, for every shared trajectory and every alignment. Then a few properties
with a known answer (perfect, scaled, rigidly moved estimates).
"""

from __future__ import annotations

import functools

import devkit_port as dp
import numpy as np
import pytest
from conftest import KITTI, TRAJECTORIES

from kittiodom.eval.metrics import evaluate_sequence
from kittiodom.kitti import read_poses
from kittiodom.trajectory import Trajectory

RTOL = 1e-9
CASES = [
    ("kitti00_orb_slam2.txt", "00"),
    ("kitti00_s_ptam.txt", "00"),
    ("example_0/09.txt", "09"),  # 13 columns, frames 2..1590 (monocular, no metric scale)
    ("example_0/10.txt", "10"),  # 13 columns, frames 4..1200
    ("example_1/09.txt", "09"),
    ("example_1/10.txt", "10"),
]
ALIGNMENTS = ["none", "se3", "sim3", "scale"]
PARAMS = [pytest.param(t, s, a, id=f"{t.replace('.txt', '')}-{a}") for t, s in CASES for a in ALIGNMENTS]


@functools.cache
def _port(traj: str, seq: str, alignment: str) -> dict:
    gt = dp.load_poses(KITTI / "poses" / f"{seq}.txt")
    est = dp.load_poses(TRAJECTORIES / traj)
    return dp.evaluate(gt, est, alignment)


@functools.cache
def _ours(traj: str, seq: str, alignment: str):
    return evaluate_sequence(read_poses(KITTI / "poses" / f"{seq}.txt"), read_poses(TRAJECTORIES / traj), alignment)


@pytest.mark.parametrize("traj, seq, alignment", PARAMS)
def test_drift_matches_devkit(traj, seq, alignment):
    port, ours = _port(traj, seq, alignment), _ours(traj, seq, alignment)
    err = port["errors"]
    assert len(err) > 400
    assert ours.values["segments"] == len(err)
    seg = ours.segments
    np.testing.assert_array_equal(seg.first_frame, [e[0] for e in err])
    np.testing.assert_array_equal(seg.length, [e[3] for e in err])
    np.testing.assert_allclose(seg.speed, [e[4] for e in err], rtol=RTOL)
    np.testing.assert_allclose(seg.t_err, [e[2] for e in err], rtol=RTOL)
    # the rotation error is an arccos near 1: tiny angles carry about 1e-15 rad/m of rounding
    np.testing.assert_allclose(seg.r_err, [e[1] for e in err], rtol=RTOL, atol=1e-14)
    np.testing.assert_allclose(ours.values["t_rel_pct"], port["t_rel_pct"], rtol=RTOL)
    np.testing.assert_allclose(ours.values["r_rel_deg_per_100m"], port["r_rel_deg_per_100m"], rtol=RTOL)


@pytest.mark.parametrize("traj, seq, alignment", PARAMS)
def test_drift_curves_match_devkit(traj, seq, alignment):
    port, ours = _port(traj, seq, alignment), _ours(traj, seq, alignment)
    for mine, theirs in ((ours.segments.by_length(), port["by_length"]), (ours.segments.by_speed(), port["by_speed"])):
        assert len(theirs) >= 3
        assert [(c, n) for c, _, _, n in mine] == [(c, n) for c, _, _, n in theirs]
        np.testing.assert_allclose([m[1:3] for m in mine], [t[1:3] for t in theirs], rtol=RTOL)
    assert [row[0] for row in port["by_length"]] == [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0]


@pytest.mark.parametrize("traj, seq, alignment", PARAMS)
def test_ate_rte_rre_match_port(traj, seq, alignment):
    port, ours = _port(traj, seq, alignment), _ours(traj, seq, alignment)
    for key in ("ate_m", "rte_m", "rte_rmse_m", "rre_deg", "rre_rmse_deg"):
        np.testing.assert_allclose(ours.values[key], port[key], rtol=RTOL, err_msg=key)
    assert ours.values["frames"] == port["frames"]
    np.testing.assert_allclose(ours.alignment["scale"], port["scale"], rtol=RTOL)
    np.testing.assert_array_equal(ours.pair_frames, port["pair_frames"])
    np.testing.assert_allclose(ours.rte_m, port["rte"], rtol=1e-7, atol=1e-12)
    # single tiny angles are ill-conditioned in acos (about 1e-8 rad of rounding): absolute check
    np.testing.assert_allclose(ours.rre_deg, port["rre"], rtol=1e-7, atol=1e-6)


def _frame_errors_before(gt, est, consecutive, inv_gt, inv_est):
    """``kittiodom.eval.rpe.frame_errors`` as it was written before it called
    ``kittiodom.labels.relative_errors`` (the reference for bit-identity)."""
    from kittiodom.transforms import rotation_angle

    d_gt_inv, d_est = inv_gt[1:] @ gt[:-1], inv_est[:-1] @ est[1:]
    if consecutive is not None:
        d_gt_inv, d_est = d_gt_inv[consecutive], d_est[consecutive]
    E = d_gt_inv @ d_est
    return np.sqrt((E[:, :3, 3] ** 2).sum(axis=1)), np.degrees(rotation_angle(E))


@pytest.mark.parametrize("traj, seq", CASES)
def test_frame_errors_bit_identical_to_the_former_formula(traj, seq):
    from kittiodom.eval.rpe import frame_errors

    gt, est = read_poses(KITTI / "poses" / f"{seq}.txt"), read_poses(TRAJECTORIES / traj)
    g, e = gt.poses[est.frames], est.poses
    inv_g, inv_e = np.linalg.inv(g), np.linalg.inv(e)
    for consecutive in (None, np.diff(est.frames) == 1):
        ours = frame_errors(g, e, consecutive)
        ours_given = frame_errors(g, e, consecutive, inv_gt=inv_g, inv_est=inv_e)
        before = _frame_errors_before(g, e, consecutive, inv_g, inv_e)
        for a, b, c in zip(ours, ours_given, before, strict=True):
            assert a.tobytes() == b.tobytes() == c.tobytes()


@pytest.mark.parametrize("traj, seq", CASES)
def test_alignment_ordering(traj, seq):
    """Least squares: more freedom never raises the ATE; se3 leaves the drift unchanged."""
    ate = {a: _ours(traj, seq, a).values["ate_m"] for a in ALIGNMENTS}
    assert ate["se3"] <= ate["none"] + 1e-9
    assert ate["sim3"] <= ate["se3"] + 1e-9
    assert ate["sim3"] <= ate["scale"] + 1e-9
    np.testing.assert_allclose(
        _ours(traj, seq, "se3").values["t_rel_pct"], _ours(traj, seq, "none").values["t_rel_pct"], rtol=RTOL
    )


def test_monocular_estimate_needs_scale():
    """example_0 has no metric scale: unaligned drift is huge, scale/sim3 brings it to a few %."""
    none = _ours("example_0/09.txt", "09", "none").values["t_rel_pct"]
    sim3 = _ours("example_0/09.txt", "09", "sim3")
    assert none > 50
    assert sim3.values["t_rel_pct"] < 5
    assert 15 < sim3.alignment["scale"] < 30


# ----------------------------------------------------------------------------------------------
# known answers


@functools.lru_cache(maxsize=1)
def _gt00() -> Trajectory:
    return read_poses(KITTI / "poses" / "00.txt")


def _scaled(poses: np.ndarray, s: float) -> np.ndarray:
    out = poses.copy()
    out[:, :3, 3] *= s
    return out


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(angle: float) -> np.ndarray:
    """About camera y (down): a heading change."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def test_perfect_estimate_scores_zero():
    gt = _gt00()
    m = evaluate_sequence(gt, Trajectory(gt.poses.copy(), gt.frames), "none")
    v = m.values
    assert v["t_rel_pct"] < 1e-10 and v["ate_m"] < 1e-10 and v["rte_m"] < 1e-10
    # acos of 1 − rounding: at most ~1e-8 rad per segment
    assert v["r_rel_deg_per_100m"] < 1e-5 and v["rre_deg"] < 1e-5
    assert v["segments"] == 3283 and v["frames"] == 4541
    np.testing.assert_allclose(v["path_length_m"], 3724.187, atol=1e-3)


def test_scaled_estimate_drift_equals_scale_error():
    """A straight drive at 1 m/s (0.1 m a frame): drift of a 3 %-scaled estimate is 3 %."""
    n = 9000
    gt = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    gt[:, 2, 3] = 0.1 * np.arange(n)  # camera z forward
    for s in (1.03, 0.97):
        m = evaluate_sequence(Trajectory.dense(gt), Trajectory.dense(_scaled(gt, s)), "none")
        # the end frame lies at most one 0.1 m step past the nominal length: ≤ 0.1 % relative
        np.testing.assert_allclose(m.values["t_rel_pct"], abs(s - 1) * 100, rtol=1.5e-3)
        np.testing.assert_allclose(m.segments.t_err, abs(s - 1), rtol=1.5e-3)
        assert m.values["r_rel_deg_per_100m"] < 1e-5
        np.testing.assert_allclose(m.values["rte_m"], abs(s - 1) * 0.1, rtol=1e-9)
        assert [c for c, *_ in m.segments.by_speed()] == [2.0]  # 1 m/s falls in the 2 ± 2 m/s bin
        # scale alignment undoes it
        a = evaluate_sequence(Trajectory.dense(gt), Trajectory.dense(_scaled(gt, s)), "scale")
        np.testing.assert_allclose(a.alignment["scale"], 1 / s, rtol=1e-12)
        assert a.values["t_rel_pct"] < 1e-9 and a.values["ate_m"] < 1e-9


def test_scaled_real_estimate_scale_alignment_recovers_it():
    gt = _gt00()
    est = Trajectory.dense(_scaled(gt.poses, 1.05))
    none = evaluate_sequence(gt, est, "none").values
    # each segment error is 5 % of its chord, and chords are at most the path length (turns: less)
    assert 2.0 < none["t_rel_pct"] <= 5.0 + 1e-9
    assert none["r_rel_deg_per_100m"] < 1e-5
    a = evaluate_sequence(gt, est, "scale")
    np.testing.assert_allclose(a.alignment["scale"], 1 / 1.05, rtol=1e-9)
    assert a.values["t_rel_pct"] < 1e-8 and a.values["ate_m"] < 1e-8


def _positions_rotated(poses: np.ndarray, R: np.ndarray, s: float = 1.0, t: np.ndarray | None = None) -> np.ndarray:
    """Move the positions rigidly (x ↦ s·R·x + t), keep the orientations.

    Re-anchoring at the first frame would remove a transform of the whole poses, so only the
    positions are moved; ``se3``/``sim3`` fit positions, hence ATE must vanish after alignment.
    """
    out = poses.copy()
    out[:, :3, 3] = s * poses[:, :3, 3] @ R.T + (0 if t is None else t)
    return out


def test_se3_on_rigidly_moved_estimate_gives_zero_ate():
    gt = _gt00()
    R = _rot_y(0.3) @ _rot_z(0.02)
    est = Trajectory.dense(_positions_rotated(gt.poses, R, t=np.array([5.0, -2.0, 10.0])))
    none = evaluate_sequence(gt, est, "none")
    assert none.values["ate_m"] > 50
    se3 = evaluate_sequence(gt, est, "se3")
    assert se3.values["ate_m"] < 1e-4  # gt[0] is identity only to 1e-7 (file digits): ~1e-5 m left
    np.testing.assert_allclose(se3.alignment["scale"], 1.0)
    np.testing.assert_allclose(se3.alignment["transform"][:3, :3], R.T, atol=1e-9)


def test_sim3_recovers_scale():
    gt = _gt00()
    R = _rot_y(-2.0) @ _rot_z(0.05)
    est = Trajectory.dense(_positions_rotated(gt.poses, R, s=0.25))
    sim3 = evaluate_sequence(gt, est, "sim3")
    np.testing.assert_allclose(sim3.alignment["scale"], 4.0, rtol=1e-6)
    assert sim3.values["ate_m"] < 1e-4
    se3 = evaluate_sequence(gt, est, "se3")
    assert se3.values["ate_m"] > 100  # rotation alone cannot fix a factor 4
    # the port agrees on the recovered scale
    _, _, s = dp.align({i: p for i, p in enumerate(gt.poses)}, {i: p for i, p in enumerate(est.poses)}, "sim3")
    np.testing.assert_allclose(s, 4.0, rtol=1e-6)


def test_sparse_estimate_uses_only_segments_with_both_ends():
    """An estimate of every other frame scores on the segments whose two ends it has."""
    gt = _gt00()
    frames = np.arange(0, len(gt), 2)
    est = Trajectory(_scaled(gt.poses[frames], 1.02), frames)
    m = evaluate_sequence(gt, est, "none")
    full = evaluate_sequence(gt, Trajectory.dense(gt.poses), "none")
    assert 0 < m.values["segments"] < full.values["segments"]
    assert m.values["frames"] == len(frames)
    assert np.isnan(m.values["rte_m"]) and len(m.rte_m) == 0  # no two adjacent frames
    port = dp.evaluate(
        dict(enumerate(gt.poses)), dict(zip(frames.tolist(), _scaled(gt.poses[frames], 1.02), strict=True)), "none"
    )
    assert m.values["segments"] == port["segments"]
    np.testing.assert_array_equal(m.segments.first_frame, [e[0] for e in port["errors"]])
    np.testing.assert_allclose(m.values["t_rel_pct"], port["t_rel_pct"], rtol=RTOL)
    np.testing.assert_allclose(m.values["ate_m"], port["ate_m"], rtol=RTOL)
