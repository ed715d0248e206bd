"""`kittiodom simulate`: layout, round trip, resume, bad input, exact geometry, moving vehicles."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from kittiodom import kitti
from kittiodom.app.cli import main
from kittiodom.calibration import DEFAULT_TR
from kittiodom.dataset import KittiOdometry
from kittiodom.errors import InputError
from kittiodom.labels import camera_to_lidar, frame_to_frame
from kittiodom.sim import SensorConfig, SimConfig, WorldConfig, load_poses, prepare_world, procedural_drive, simulate
from kittiodom.sim import classes as C
from kittiodom.transforms import inverse, rotation_angle

DATA = Path(__file__).parent / "data" / "kitti"
FAST = SensorConfig(azimuth_steps=300)
CLEAN = dataclasses.replace(FAST, range_noise_std=0.0, dropout=0.0, weak_return_range=0.0)


def _files(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_mtime_ns, p.stat().st_size) for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> tuple[Path, SimConfig]:
    out = tmp_path_factory.mktemp("sim") / "out"
    config = SimConfig(frames=(0, 6), seed=3, sensor=FAST)
    simulate(out, config, workers=1, progress=False)
    return out, config


def test_layout_and_round_trip(small):
    out, config = small
    seq = KittiOdometry(out)["00"]
    assert len(seq) == 6 and list(seq.scan_frames) == list(range(6))
    np.testing.assert_allclose(seq.Tr, DEFAULT_TR, atol=1e-12)
    np.testing.assert_allclose(seq.times, np.arange(6) * 0.1)
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-9)
    # camera poses are Tr Q Tr⁻¹ of the procedural drive's velodyne poses
    np.testing.assert_allclose(seq.lidar_poses, procedural_drive(6, config.seed), atol=1e-8)
    for i in range(6):
        pts = seq.scan(i)
        raw = np.fromfile(seq.scan_file(i), dtype=np.float32).reshape(-1, 4)
        np.testing.assert_array_equal(pts, raw)
        assert len(pts) > 0.5 * 64 * FAST.azimuth_steps
        assert np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 1))
        r = np.linalg.norm(pts[:, :3], axis=1)
        assert r.min() >= FAST.min_range - 0.1 and r.max() <= FAST.max_range + 0.1
        labels = seq.semantic_labels(i)
        assert labels.shape == (len(pts),)
        assert set(np.unique(labels)) <= set(C.NAMES) - {C.UNLABELED}
        assert {C.ROAD, C.SIDEWALK, C.BUILDING}.issubset(set(np.unique(labels)))


def test_rerun_is_a_no_op_and_resume_rewrites_only_missing(small, tmp_path):
    out, config = small
    before = _files(out)
    simulate(out, config, workers=1, progress=False)
    assert _files(out) == before
    # an interrupted run: one scan missing, one label cut short, a stray temporary file
    velo, labels = out / "sequences/00/velodyne", out / "sequences/00/labels"
    scan2 = (velo / "000002.bin").read_bytes()
    lab4 = (labels / "000004.label").read_bytes()
    (velo / "000002.bin").unlink()
    (labels / "000004.label").write_bytes(lab4[:-8])
    (velo / ".000003.bin.tmp-kittiodom-x").write_bytes(b"junk")
    simulate(out, config, workers=1, progress=False)
    assert (velo / "000002.bin").read_bytes() == scan2  # deterministic per frame
    assert (labels / "000004.label").read_bytes() == lab4
    after = _files(out)
    unchanged = [k for k in before if "000002" not in k and "000004" not in k and "simulation.json" not in k]
    assert all(after[k] == before[k] for k in unchanged)
    assert not (velo / ".000003.bin.tmp-kittiodom-x").exists()  # a killed run's leftover is removed


def test_output_folder_is_marked_and_an_unmarked_or_older_one_is_refused(small, tmp_path):
    from kittiodom.atomic import OUTPUT_MARKER, output_kind

    out, config = small
    assert output_kind(out) == "simulate"
    manifest = json.loads((out / "sequences/00/simulation.json").read_text())
    assert manifest["provenance"]["kind"] == "kittiodom-simulate" and manifest["complete"]
    copy = tmp_path / "before_marker"
    shutil.copytree(out, copy)
    (copy / OUTPUT_MARKER).unlink()  # a folder written before the marker
    with pytest.raises(InputError, match="not a kittiodom simulate output"):
        simulate(copy, config, workers=1, progress=False)
    older = tmp_path / "older"
    shutil.copytree(out, older)
    del manifest["provenance"]  # as written before the provenance header
    (older / "sequences/00/simulation.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError, match="use a fresh --out"):
        simulate(older, config, workers=1, progress=False)
    other = tmp_path / "report_like"
    other.mkdir()
    (other / OUTPUT_MARKER).write_text('{"kind": "report"}')
    with pytest.raises(InputError, match="kittiodom report"):
        simulate(other, config, progress=False)


def test_other_config_or_foreign_folder_is_an_error(small, tmp_path):
    out, config = small
    before = _files(out)
    with pytest.raises(InputError, match="another configuration.*seed"):
        simulate(out, dataclasses.replace(config, seed=4), progress=False)
    assert _files(out) == before
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="something else"):
        simulate(foreign, config, progress=False)
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
    kitti_like = tmp_path / "kitti"
    (kitti_like / "sequences/00/velodyne").mkdir(parents=True)
    (kitti_like / "sequences/00/velodyne/000000.bin").write_bytes(b"")
    with pytest.raises(InputError, match="not a kittiodom simulate output"):  # unmarked: not simulate's
        simulate(kitti_like, config, progress=False)


@pytest.mark.parametrize(
    ("content", "frames", "message"),
    [
        ("1 0 0 0 0 1 0 0 0 0 1\n", (0, 1), "expected 12 or 13 values"),
        ("2 0 0 0 0 1 0 0 0 0 1 0\n", (0, 1), "not rigid"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 30\n", (0, 2), "jumps 30.0 m"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 0.5\n", (0, 5), "outside the trajectory"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 0 -1 0 0 1 0 0.5\n", (0, 2), "tilts more than 60"),
    ],
)
def test_bad_trajectory_is_a_clear_error_and_writes_nothing(tmp_path, capsys, content, frames, message):
    poses = tmp_path / "poses.txt"
    poses.write_text(content)
    out = tmp_path / "out"
    code = main(["simulate", "--out", str(out), "--trajectory", str(poses), "--frames", f"{frames[0]}:{frames[1]}",
                 "--azimuth-steps", "100", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error: ") and str(poses) in err and message in err
    assert not out.exists()


def test_cli_writes_a_sequence(tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["simulate", "--out", str(out), "--frames", "0:3", "--sequence-id", "7", "--azimuth-steps", "120",
                 "--workers", "1", "--no-progress"])
    assert code == 0 and "wrote" in capsys.readouterr().out
    seq = KittiOdometry(out)["07"]
    assert len(seq) == 3 and seq.has_scans


@pytest.mark.parametrize(("frames", "message"), [("5:2", "empty frame range '5:2'"), ("3", "expected START:STOP")])
def test_bad_frame_range_is_a_one_line_error(tmp_path, capsys, frames, message):
    out = tmp_path / "out"
    assert main(["simulate", "--out", str(out), "--frames", frames, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --frames: ") and message in err and err.count("\n") == 1
    assert not out.exists()


def test_procedural_drive_from_a_later_frame_starts_at_the_identity(tmp_path):
    drive = procedural_drive(43, seed=2)
    Q, _ = load_poses(SimConfig(frames=(40, 43), seed=2, sensor=FAST))
    np.testing.assert_allclose(Q[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(frame_to_frame(Q), frame_to_frame(drive[40:43]), atol=1e-9)
    assert np.linalg.norm(drive[40, :3, 3]) > 10  # the un-anchored pose is far from the origin
    seq_dir = simulate(tmp_path / "out", SimConfig(frames=(40, 43), seed=2, sensor=dataclasses.replace(
        FAST, azimuth_steps=60)), workers=1, progress=False)
    seq = KittiOdometry(seq_dir.parents[1])["00"]
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-12)  # KITTI: P_0 = I
    np.testing.assert_allclose(seq.labels("velodyne"), frame_to_frame(drive[40:43]), atol=1e-8)


def test_real_trajectory_is_rebased_to_first_written_frame(tmp_path):
    poses_file, calib = DATA / "poses/07.txt", DATA / "sequences/07/calib.txt"
    config = SimConfig(frames=(100, 112), trajectory=poses_file, calib=calib, sensor=dataclasses.replace(FAST, azimuth_steps=100))
    simulate(tmp_path / "out", config, workers=1, progress=False)
    seq = KittiOdometry(tmp_path / "out")["00"]
    P = kitti.read_poses(poses_file).poses[100:112]
    np.testing.assert_allclose(seq.poses, inverse(P[0]) @ P, atol=1e-6)
    np.testing.assert_allclose(seq.Tr, kitti.read_tr(calib), atol=1e-12)
    assert len(seq.scan_frames) == 12


def test_workers_give_identical_files(tmp_path):
    config = SimConfig(frames=(0, 4), seed=1, sensor=FAST)
    a = simulate(tmp_path / "a", config, workers=1, progress=False)
    b = simulate(tmp_path / "b", config, workers=2, progress=False)
    for name in ("velodyne/000003.bin", "labels/000003.label", "../../poses/00.txt", "calib.txt"):
        assert (a / name).read_bytes() == (b / name).read_bytes()


def test_procedural_drive_has_turns_a_stop_and_speed_changes():
    Q = procedural_drive(700)
    assert Q.shape == (700, 4, 4)
    speed = np.linalg.norm(np.diff(Q[:, :3, 3], axis=0), axis=1) * 10.0
    assert speed.max() <= 15.0 and speed.max() >= 12.0
    stopped = speed < 0.01
    assert stopped.sum() >= 10  # a stop of a second or more
    yaw_rate = np.arctan2(Q[1:, 1, 0], Q[1:, 0, 0]) - np.arctan2(Q[:-1, 1, 0], Q[:-1, 0, 0])
    yaw_rate = (yaw_rate + np.pi) % (2 * np.pi) - np.pi
    assert np.degrees(yaw_rate[yaw_rate > 0].sum()) > 60 and np.degrees(-yaw_rate[yaw_rate < 0].sum()) > 60
    assert np.allclose(np.linalg.det(Q[:, :3, :3]), 1.0)
    assert not np.allclose(procedural_drive(1500, seed=1)[-1], procedural_drive(1500, seed=2)[-1])


def test_seeds_change_the_world_and_the_same_seed_repeats_it():
    a = prepare_world(SimConfig(frames=(0, 50), seed=0, sensor=FAST))[2]
    b = prepare_world(SimConfig(frames=(0, 50), seed=0, sensor=FAST))[2]
    c = prepare_world(SimConfig(frames=(0, 50), seed=1, sensor=FAST))[2]
    np.testing.assert_array_equal(a.static.vertices, b.static.vertices)
    assert a.static.vertices.shape != c.static.vertices.shape or not np.allclose(a.static.vertices, c.static.vertices)


def _world_points(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return points[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]


def test_clean_points_lie_on_the_surfaces_they_hit():
    import open3d as o3d

    from kittiodom.sim.scanner import Scanner, make_scene

    config = SimConfig(frames=(0, 120), seed=2, sensor=dataclasses.replace(CLEAN, azimuth_steps=500),
                       world=WorldConfig(moving_vehicles_per_100m=6.0))
    Q, _, world = prepare_world(config)
    scanner = Scanner(world, config.sensor, config.seed)
    static_scene = make_scene(world.static)
    moving_seen = 0
    for k in (10, 60, 110):
        t = k * 0.1
        pts, labels = scanner.scan(k, Q[k], t)
        xyz = _world_points(pts, Q[k])
        moving = np.isin(labels & 0xFFFF, [C.MOVING_CAR, C.MOVING_PERSON])
        d_static = static_scene.compute_distance(o3d.core.Tensor(xyz[~moving].astype(np.float32))).numpy()
        assert np.percentile(d_static, 99.9) < 2e-3 and d_static.max() < 1e-2
        if moving.any():
            moving_seen += int(moving.sum())
            now, _ = world.vehicles_at(t)
            later, _ = world.vehicles_at(t + 1.0)
            d_now = make_scene(now).compute_distance(o3d.core.Tensor(xyz[moving].astype(np.float32))).numpy()
            d_later = make_scene(later).compute_distance(o3d.core.Tensor(xyz[moving].astype(np.float32))).numpy()
            assert np.percentile(d_now, 99.9) < 2e-3
            assert np.median(d_later) > 0.3  # the vehicles have moved on a second later
    assert moving_seen > 0


def test_moving_vehicles_follow_the_road_at_constant_speed():
    config = SimConfig(frames=(0, 200), seed=0, sensor=FAST, world=WorldConfig(moving_vehicles_per_100m=4.0))
    world = prepare_world(config)[2]
    v = world.vehicles
    assert np.all(v.speed < 0) and np.all(v.d > 0)  # opposing traffic, left of the ego lane
    seen = 0
    for t in (0.0, 5.0, 5.1, 12.0):
        idx, R, pos = world.vehicle_poses(t)
        seen += len(idx)
        expected = world.path.to_world(v.s0[idx] + v.speed[idx] * t, v.d[idx], np.zeros(len(idx)))
        np.testing.assert_allclose(pos, expected, atol=1e-9)
        np.testing.assert_allclose(np.linalg.det(R), 1.0)
    assert seen >= 8
    idx, R, pos = world.pedestrian_poses(5.0)
    p = world.pedestrians
    assert len(idx) >= 2 and np.all(np.abs(p.speed) <= 1.6) and np.all(np.abs(p.d) > 4.0)  # on the pavements
    later = world.pedestrian_poses(6.0)
    common, i0, i1 = np.intersect1d(idx, later[0], return_indices=True)
    assert np.all(np.linalg.norm(later[2][i1] - pos[i0], axis=1) < 1.7)
    idx0, _, p0 = world.vehicle_poses(5.0)
    idx1, _, p1 = world.vehicle_poses(5.1)
    common, i0, i1 = np.intersect1d(idx0, idx1, return_indices=True)
    step = np.linalg.norm(p1[i1] - p0[i0], axis=1)
    # 0.1 s of driving along the road (shorter on the inside of a turn)
    assert np.all(step > 0.5 * np.abs(v.speed[common]) * 0.1) and np.all(step < 1.05 * np.abs(v.speed[common]) * 0.1)


@pytest.mark.parametrize(("seed", "i"), [(0, 30), (1, 150)])  # a straight, and a left turn at 5 m/s
def test_clean_pair_registers_to_ground_truth_with_icp(seed, i):
    import open3d as o3d

    from kittiodom.sim.scanner import Scanner

    config = SimConfig(frames=(0, 300), seed=seed, sensor=dataclasses.replace(CLEAN, azimuth_steps=1000),
                       world=WorldConfig(moving_vehicles_per_100m=0.0, pedestrians_per_100m=0.0))
    Q, _, world = prepare_world(config)
    scanner = Scanner(world, config.sensor, config.seed)
    source, _ = scanner.scan(i, Q[i], i * 0.1)
    target, _ = scanner.scan(i + 1, Q[i + 1], (i + 1) * 0.1)
    T_gt = inverse(Q[i + 1]) @ Q[i]  # maps frame-i points into frame i+1
    assert np.linalg.norm(T_gt[:3, 3]) > 0.3

    src, tgt = (o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p[:, :3].astype(np.float64))) for p in (source, target))
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.5, max_nn=20))
    est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    crit = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=60, relative_fitness=1e-9, relative_rmse=1e-9)
    T = np.eye(4)
    for max_distance in (1.0, 0.15, 0.05, 0.02):
        T = o3d.pipelines.registration.registration_icp(src, tgt, max_distance, T, est, crit).transformation
    E = inverse(T_gt) @ T
    assert np.linalg.norm(E[:3, 3]) <= 0.01
    assert np.degrees(rotation_angle(E)) <= 0.02


def test_lidar_poses_from_written_camera_poses(small):
    out, _ = small
    P = kitti.read_poses(out / "poses/00.txt").poses
    np.testing.assert_allclose(camera_to_lidar(P, DEFAULT_TR)[0], np.eye(4), atol=1e-9)
    assert os.path.getsize(out / "sequences/00/calib.txt") > 0


def test_two_sequences_share_one_root(tmp_path):
    root = tmp_path / "root"
    simulate(root, SimConfig(sequence_id="00", frames=(0, 2), sensor=FAST), progress=False)
    simulate(root, SimConfig(sequence_id="01", frames=(0, 3), seed=5, sensor=FAST), progress=False)
    data = KittiOdometry(root)
    assert data.sequence_ids() == ["00", "01"]
    assert len(data["00"]) == 2 and len(data["01"]) == 3
    with pytest.raises(InputError, match="invalid sequence id"):
        simulate(root, SimConfig(sequence_id="123", frames=(0, 2), sensor=FAST), progress=False)
