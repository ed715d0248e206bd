"""The road plane fit and the ground tilt of kittiodom.estimators.deep.ground_plane, on made-up planes and on the
real KITTI 00 pairs 94→95 and 198→199 (ground truth in tests/data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kittiodom.dataset import KittiOdometry
from kittiodom.errors import InputError
from kittiodom.estimators.deep.ground_plane import GroundPlaneConfig, fit_plane, level_rotation, road_plane, with_ground_tilt
from kittiodom.sampling import SamplingConfig, sample_frames

KITTI = Path(__file__).parent / "data" / "kitti"


def _plane_points(normal: np.ndarray, offset: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """Points of the plane ``normal·p = offset`` over a 40 m x 10 m patch around the sensor."""
    normal = normal / np.linalg.norm(normal)
    xy = rng.uniform([-40, -5], [40, 5], size=(n, 2))
    z = (offset - xy @ normal[:2]) / normal[2]
    return np.column_stack([xy, z])


def _angle(A: np.ndarray, B: np.ndarray) -> float:
    """Angle (degrees) of the rotation between two 3x3 rotations."""
    return float(np.degrees(Rotation.from_matrix(A.T @ B).magnitude()))


def test_the_fit_finds_a_tilted_plane_among_kerbs_and_cars():
    rng = np.random.default_rng(0)
    normal = Rotation.from_euler("xy", [0.7, -1.3], degrees=True).apply([0.0, 0.0, 1.0])
    road = _plane_points(normal, -1.73, 4000, rng)
    clutter = road[:1000] + [0.0, 0.0, 0.15] + rng.uniform(0, 1.0, (1000, 1)) * [0.0, 0.0, 1.0]
    n, d = fit_plane(np.concatenate([road, clutter]))
    assert np.degrees(np.arccos(min(1.0, n @ normal))) < 0.01
    assert d == pytest.approx(-1.73, abs=0.005)
    assert n[2] > 0
    for points in (road[::-1], -road):
        assert fit_plane(points)[0][2] > 0, "the normal points up"
    assert fit_plane(np.zeros((2, 3))) is None
    assert fit_plane(np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)])) is None, "collinear"


def test_level_rotation_turns_the_normal_up_by_the_smallest_rotation():
    for normal in ([0.0, 0.0, 1.0], [0.02, -0.01, 1.0], [0.3, 0.4, 0.8]):
        n = np.asarray(normal) / np.linalg.norm(normal)
        L = level_rotation(n)
        np.testing.assert_allclose(L @ n, [0, 0, 1], atol=1e-12)
        assert _angle(np.eye(3), L) == pytest.approx(np.degrees(np.arccos(n[2])), abs=1e-9)


def test_the_ground_tilt_replaces_the_estimates_roll_and_pitch_and_keeps_its_yaw():
    rng = np.random.default_rng(1)
    n_source = Rotation.from_euler("xy", [0.4, -0.9], degrees=True).apply([0.0, 0.0, 1.0])
    # the true motion: a turn of 2.5° about the road's normal, then a tilt of the sensor
    turn = Rotation.from_rotvec(np.radians(2.5) * n_source)
    R_true = (Rotation.from_euler("xy", [0.2, -0.3], degrees=True) * turn).as_matrix()
    T_true = np.eye(4)
    T_true[:3, :3], T_true[:3, 3] = R_true, [0.95, 0.02, -0.01]
    n_target = R_true @ n_source  # the road is fixed in the world: its normal turns with the sensor
    Ls = level_rotation(road_plane(_plane_points(n_source, -1.73, 3000, rng))[0])
    Lt = level_rotation(road_plane(_plane_points(n_target, -1.73, 3000, rng))[0])
    # an estimate with the true turn about the road's normal but a wrong roll and pitch
    wrong = Lt.T @ Rotation.from_euler("xy", [0.25, -0.2], degrees=True).as_matrix() @ Lt @ R_true
    wrong = wrong @ (Ls.T @ Rotation.from_euler("y", 0.15, degrees=True).as_matrix() @ Ls)
    T_est = T_true.copy()
    T_est[:3, :3] = wrong
    assert _angle(R_true, wrong) > 0.2
    out, levelled = with_ground_tilt(T_est, Ls, Lt, max_tilt=1.0)
    assert levelled
    assert _angle(R_true, out[:3, :3]) < 0.002, "the yaw of the tilted estimate differs to second order only"
    assert np.linalg.det(out[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_array_equal(out[:3, 3], T_est[:3, 3])
    # a large yaw keeps a proper rotation and its yaw
    big = T_true.copy()
    big[:3, :3] = (Rotation.from_rotvec(np.radians(170.0) * n_target) * Rotation.from_matrix(R_true)).as_matrix()
    out, levelled = with_ground_tilt(big, Ls, Lt, max_tilt=1.0)
    assert levelled and _angle(big[:3, :3], out[:3, :3]) < 1e-6
    # planes that disagree by more than max_tilt are not trusted
    steep = level_rotation(Rotation.from_euler("y", 3.0, degrees=True).apply(n_target))
    same, levelled = with_ground_tilt(T_est, Ls, steep, max_tilt=1.0)
    assert not levelled and same is T_est


def test_a_pavement_beside_the_road_does_not_tilt_the_plane():
    """Points 15 cm above the road on one side of the strip (a pavement) are not road."""
    rng = np.random.default_rng(3)
    normal = Rotation.from_euler("x", 0.5, degrees=True).apply([0.0, 0.0, 1.0])
    road = _plane_points(normal, -1.73, 6000, rng)
    road[road[:, 1] < -3.0, 2] += 0.15
    n, _ = road_plane(road)
    assert np.degrees(np.arccos(min(1.0, n @ normal))) < 0.01
    n_plain, _ = fit_plane(road)
    assert np.degrees(np.arccos(min(1.0, n_plain @ normal))) > 0.3, "a fit to the whole strip is tilted"


@pytest.mark.parametrize("frame", [94, 198])
def test_on_real_kitti_pairs_the_road_planes_give_the_true_roll_and_pitch(frame):
    """The true motion's yaw with the planes' tilt is closer to the truth than the yaw alone."""
    seq = KittiOdometry(KITTI).sequence("00")
    T_true = seq.labels()[frame]
    levels = []
    for f in (frame, frame + 1):
        scan = sample_frames(seq.scan(f), SamplingConfig.parse("2k+1k"), [0], keep_ground=True)[0]
        assert len(scan.ground_points) == scan.n_ground > 40000
        levels.append(level_rotation(road_plane(scan.ground_points)[0]))
    yaw = Rotation.from_matrix(T_true[:3, :3]).as_euler("zyx")[0]
    yaw_only = T_true.copy()
    yaw_only[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    out, levelled = with_ground_tilt(yaw_only, *levels, max_tilt=1.0)
    assert levelled
    before, after = _angle(T_true[:3, :3], yaw_only[:3, :3]), _angle(T_true[:3, :3], out[:3, :3])
    assert after < 0.5 * before and after < 0.05, (before, after)


def test_bad_ground_gives_no_plane_and_bad_settings_are_refused():
    rng = np.random.default_rng(2)
    far = _plane_points(np.array([0.0, 0.0, 1.0]), -1.73, 500, rng) + [0.0, 20.0, 0.0]
    assert road_plane(far) is None, "every point lies outside the ±5 m strip"
    assert road_plane(np.zeros((0, 3))) is None
    # a thin line of points has no plane; nor has a steep one (a wall taken for ground)
    line = np.column_stack([np.linspace(5, 30, 400), rng.normal(0, 1e-6, 400), np.full(400, -1.73)])
    assert road_plane(line.astype(np.float32)) is None
    wall = _plane_points(Rotation.from_euler("x", 30.0, degrees=True).apply([0.0, 0.0, 1.0]), -1.73, 2000, rng)
    assert road_plane(wall) is None
    # points that are not finite are left out
    flat = _plane_points(np.array([0.0, 0.0, 1.0]), -1.73, 2000, rng)
    flat[::10, 2] = np.nan
    flat[1::10, 0] = np.inf
    n, d = road_plane(flat)
    np.testing.assert_allclose(n, [0, 0, 1], atol=1e-9)
    assert d == pytest.approx(-1.73)
    with pytest.raises(ValueError, match="point up"):
        level_rotation(np.array([0.0, 0.0, -1.0]))
    for bad in ({"min_range": 50.0, "max_range": 40.0}, {"min_points": 2}, {"seed_half_width": 6.0},
                {"band": 0.0}, {"max_normal_angle": 95.0}):
        with pytest.raises(InputError, match="GroundPlaneConfig: .*(ground plane|must be)"):
            GroundPlaneConfig(**bad)
