"""Frame-to-frame label convention (docs/conventions.md), checked on the real scans of sequence 00.

``T_{i,i+1} = Q_{i+1}⁻¹ Q_i`` maps points of scan i onto scan i+1; its inverse is the ego-motion
(about 0.47 m forward and −1.24° of yaw for 94→95).
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from conftest import KITTI

from kittiodom.calibration import official_tr
from kittiodom.dataset import KittiOdometry
from kittiodom.labels import (
    camera_to_lidar,
    ego_motion,
    frame_to_frame,
    integrate,
    lidar_to_camera,
    relative_errors,
    residual,
)
from kittiodom.transforms import from_vector, inverse, is_rigid, mean_transform, rotation_angle, to_vector


@pytest.fixture(scope="module")
def seq00():
    return KittiOdometry(KITTI)["00"]


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[:, :3].astype(np.float64)))


def _median_nn(source: np.ndarray, target: o3d.geometry.PointCloud, T: np.ndarray) -> float:
    cloud = _cloud(source)
    cloud.transform(T)
    return float(np.median(np.asarray(cloud.compute_point_cloud_distance(target))))


def _random_rigid(rng: np.random.Generator, n: int, angle: float = 0.3, shift: float = 2.0) -> np.ndarray:
    v = np.concatenate([rng.uniform(-angle, angle, (n, 3)), rng.uniform(-shift, shift, (n, 3))], axis=1)
    return from_vector(v)


def test_ego_motion_94_95_is_forward_with_right_turn(seq00):
    M = ego_motion(seq00.lidar_poses)[94]
    np.testing.assert_allclose(M[:3, 3], [0.474, -0.015, 0.009], atol=2e-3)
    alpha, beta, gamma = np.degrees(to_vector(M)[:3])
    assert gamma == pytest.approx(-1.24, abs=0.02)
    assert abs(alpha) < 0.2 and abs(beta) < 0.2
    T = seq00.labels("velodyne")[94]
    # KITTI rotations are orthonormal to ~2e-7 only (7 digits), hence not 1e-12
    np.testing.assert_allclose(T @ M, np.eye(4), atol=1e-6)
    np.testing.assert_allclose(T, inverse(M), atol=1e-6)
    # the label's translation points backwards: the world moves towards the car
    assert T[0, 3] < -0.45
    # same thing written out from the definitions: Q_i = Tr⁻¹ P_i Tr, T = Q_95⁻¹ Q_94
    P, Tr = seq00.poses, seq00.Tr
    Q94, Q95 = np.linalg.inv(Tr) @ P[94] @ Tr, np.linalg.inv(Tr) @ P[95] @ Tr
    np.testing.assert_allclose(T, np.linalg.inv(Q95) @ Q94, atol=1e-6)


@pytest.mark.parametrize("frame", [94, 198])
def test_label_maps_scan_i_onto_scan_i_plus_1(seq00, frame):
    """Nearest-neighbour distances (Open3D): T moves scan i onto scan i+1; T⁻¹ does not."""
    T = seq00.labels("velodyne")[frame]
    source = seq00.scan(frame)[::5]
    target = _cloud(seq00.scan(frame + 1))
    with_T = _median_nn(source, target, T)
    with_inverse = _median_nn(source, target, inverse(T))
    unmoved = _median_nn(source, target, np.eye(4))
    assert with_T < 0.06  # metres
    assert with_T < 0.5 * unmoved and with_T < 0.35 * with_inverse


@pytest.mark.parametrize("frame", [94, 198])
def test_icp_from_identity_finds_the_label(seq00, frame):
    """Open3D point-to-plane ICP of (source=i, target=i+1) converges to T_{i,i+1}."""
    source, target = (_cloud(seq00.scan(f)).voxel_down_sample(0.3) for f in (frame, frame + 1))
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
    result = o3d.pipelines.registration.registration_icp(
        source,
        target,
        1.0,
        np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=50),
    )
    D = inverse(seq00.labels("velodyne")[frame]) @ result.transformation
    assert np.linalg.norm(D[:3, 3]) < 0.05
    assert np.degrees(rotation_angle(D)) < 0.2


def test_camera_frame_label_points_along_camera_z(seq00):
    """In camera-0 coordinates (z forward) the 94→95 ego-motion is ≈ 0.47 m along +z."""
    M_cam = ego_motion(seq00.poses)[94]
    assert M_cam[2, 3] == pytest.approx(0.474, abs=5e-3)
    assert abs(M_cam[0, 3]) < 0.03 and abs(M_cam[1, 3]) < 0.03
    # yaw is about camera y (down): a right turn is +β... the sign follows from the frames
    beta = np.degrees(to_vector(M_cam)[1])
    assert beta == pytest.approx(1.24, abs=0.03)


def test_camera_and_velodyne_labels_convert(seq00):
    Tr = seq00.Tr
    T_velo, T_cam = seq00.labels("velodyne"), seq00.labels("camera")
    np.testing.assert_allclose(lidar_to_camera(T_velo, Tr), T_cam, atol=1e-6)
    np.testing.assert_allclose(camera_to_lidar(T_cam, Tr), T_velo, atol=1e-6)
    np.testing.assert_allclose(camera_to_lidar(lidar_to_camera(T_velo[:50], Tr), Tr), T_velo[:50], atol=1e-12)
    # rotation angle and translation length do not depend on the frame (conjugation)
    np.testing.assert_allclose(rotation_angle(T_velo), rotation_angle(T_cam), atol=1e-6)
    with pytest.raises(ValueError):
        seq00.labels("lidar")


def test_lidar_poses_definition(seq00):
    Tr = official_tr("00")
    np.testing.assert_allclose(seq00.lidar_poses[1000], np.linalg.inv(Tr) @ seq00.poses[1000] @ Tr, atol=1e-12)


def test_six_vector_round_trip(seq00):
    T = seq00.labels("velodyne")
    np.testing.assert_allclose(from_vector(to_vector(T)), T, atol=1e-6)  # file rotations keep 7 digits
    rng = np.random.default_rng(0)
    v = np.concatenate([rng.uniform(-1.2, 1.2, (500, 3)), rng.normal(0, 5, (500, 3))], axis=1)
    np.testing.assert_allclose(to_vector(from_vector(v)), v, atol=1e-12)
    assert is_rigid(from_vector(v)).all()
    assert to_vector(from_vector(v.reshape(50, 10, 6))).shape == (50, 10, 6)


def test_six_vector_is_extrinsic_xyz():
    """``[α, β, γ]`` means R = Rz(γ) · Ry(β) · Rx(α) (rotations about fixed x, then y, then z)."""
    a, b, c = 0.1, -0.25, 0.4
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    Rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    T = from_vector([a, b, c, 1.0, 2.0, 3.0])
    np.testing.assert_allclose(T[:3, :3], Rz @ Ry @ Rx, atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], [1.0, 2.0, 3.0])


def test_integrate_inverts_frame_to_frame(seq00):
    Q = seq00.lidar_poses
    rebuilt = integrate(frame_to_frame(Q), Q0=Q[0])
    assert rebuilt.shape == Q.shape
    # general inverses undo each other to rounding error over the 3.7 km (~5e-12 m measured); the
    # rigid inverse Rᵀ would drift by centimetres, as the files' rotations are orthonormal to ~2e-7 only
    np.testing.assert_allclose(rebuilt[:, :3, :3], Q[:, :3, :3], atol=1e-9)
    assert np.abs(rebuilt[:, :3, 3] - Q[:, :3, 3]).max() < 1e-6
    # exact on rigid transforms
    rng = np.random.default_rng(3)
    T = _random_rigid(rng, 200, 0.05, 1.0)
    np.testing.assert_allclose(frame_to_frame(integrate(T)), T, atol=1e-9)
    np.testing.assert_allclose(integrate(T)[0], np.eye(4))


def test_integrate_matches_the_convention_step():
    """Q_{i+1} = Q_i · T_{i,i+1}⁻¹: one forward step of 1 m along x."""
    T = np.eye(4)
    T[0, 3] = -1.0  # the world moves back by 1 m: the car moved forward
    Q = integrate(np.stack([T, T]))
    np.testing.assert_allclose(Q[:, 0, 3], [0.0, 1.0, 2.0])


def test_residual_composition_reproduces_ground_truth():
    rng = np.random.default_rng(7)
    T_gt = _random_rigid(rng, 32)
    preds = [_random_rigid(rng, 32, 0.1, 0.5) for _ in range(3)]
    R = residual(T_gt, preds)
    np.testing.assert_allclose(R @ preds[2] @ preds[1] @ preds[0], T_gt, atol=1e-12)
    # recursion R_k = R_{k-1} · T̂_k⁻¹, with R_0 = T_gt
    np.testing.assert_allclose(residual(T_gt, []), T_gt)
    np.testing.assert_allclose(residual(T_gt, preds[:2]) @ inverse(preds[2]), R, atol=1e-12)
    # predictions that compose to the truth leave the identity
    first = preds[0]
    exact_second = T_gt @ inverse(first)
    np.testing.assert_allclose(residual(T_gt, [first, exact_second]), np.broadcast_to(np.eye(4), (32, 4, 4)), atol=1e-12)


def test_residual_on_real_pair_moves_source_closer(seq00):
    """After one coarse prediction, the residual label maps the moved source onto the target."""
    T_gt = seq00.labels("velodyne")[94]
    coarse = from_vector(to_vector(T_gt) * np.array([0.5, 0.5, 0.5, 0.8, 0.8, 0.8]))
    R = residual(T_gt, [coarse])
    source = seq00.scan(94)[::5].copy()
    moved = source.copy()
    moved[:, :3] = (source[:, :3].astype(np.float64) @ coarse[:3, :3].T + coarse[:3, 3]).astype(np.float32)
    target = _cloud(seq00.scan(95))
    assert _median_nn(moved, target, R) == pytest.approx(_median_nn(source, target, T_gt), abs=1e-4)


def test_relative_errors_definition(seq00):
    """``E = T_gt · T̂⁻¹``: RTE its translation norm (m), RRE its angle (deg); zero for a perfect
    estimate; ``M_est = T̂⁻¹`` given directly gives the same; batched over leading axes."""
    labels = frame_to_frame(seq00.lidar_poses[:50])
    rte, _ = relative_errors(labels, M_est=np.linalg.inv(labels))
    assert rte.max() < 1e-12
    T = from_vector(to_vector(labels))  # orthonormal: T_est is inverted with Rᵀ
    rte, rre = relative_errors(T, T)
    assert rte.shape == rre.shape == (49,) and rte.max() < 1e-12 and rre.max() < 1e-5
    # an estimate off by a known rotation about z and a shift, applied on the estimated ego-motion
    c, s = np.cos(0.01), np.sin(0.01)
    D = np.array([[c, -s, 0.0, 0.3], [s, c, 0.0, -0.4], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    T_est = np.linalg.inv(np.linalg.inv(T) @ D)  # M̂ = M · D, so E = M⁻¹ M̂ = D
    rte, rre = relative_errors(T, T_est)
    np.testing.assert_allclose(rte, 0.5, rtol=1e-9)
    np.testing.assert_allclose(rre, np.degrees(0.01), rtol=1e-6)
    rte_m, rre_m = relative_errors(T, M_est=np.linalg.inv(T_est))
    np.testing.assert_allclose(rte_m, rte, rtol=1e-9)
    np.testing.assert_allclose(rre_m, rre, rtol=1e-6)
    rte2, _ = relative_errors(T.reshape(7, 7, 4, 4), T_est.reshape(7, 7, 4, 4))
    np.testing.assert_array_equal(rte2.ravel(), rte)
    with pytest.raises(TypeError):
        relative_errors(T, T_est, M_est=T_est)


def test_mean_transform_of_estimates_scattered_around_a_motion_is_that_motion(seq00):
    T = seq00.labels()[94]
    rng = np.random.default_rng(0)
    deltas = from_vector(np.c_[rng.normal(0, 0.005, (6, 3)), rng.normal(0, 0.1, (6, 3))])
    # each perturbation and its inverse: symmetric scatter around T
    estimates = np.concatenate([deltas @ T, inverse(deltas) @ T])
    mean = mean_transform(estimates)
    assert is_rigid(mean[None])[0]
    assert np.degrees(rotation_angle(inverse(T) @ mean)) < 0.01
    np.testing.assert_allclose(mean[:3, 3], estimates[:, :3, 3].mean(0))
    np.testing.assert_allclose(mean_transform(np.stack([T, T])), T, atol=1e-6)  # KITTI poses are rigid to ~1e-6
