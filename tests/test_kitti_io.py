"""KITTI file formats and folder layout: round trips, sparse frames, and clear errors on bad input."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import KITTI, TRAJECTORIES

from kittiodom import kitti
from kittiodom.calibration import official_tr
from kittiodom.dataset import KittiOdometry, parse_sequences
from kittiodom.errors import InputError
from kittiodom.trajectory import Trajectory

GOOD_LINE = "1 0 0 0.5 0 1 0 -0.25 0 0 1 2.0"


@pytest.fixture(scope="module")
def gt00() -> Trajectory:
    return kitti.read_poses(KITTI / "poses" / "00.txt")


# ----------------------------------------------------------------------------------------------
# poses


def test_read_real_ground_truth(gt00):
    assert len(gt00) == 4541 and gt00.is_dense
    assert gt00.poses.dtype == np.float64 and gt00.poses.shape == (4541, 4, 4)
    np.testing.assert_array_equal(gt00.poses[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (4541, 4)))
    first_line = (KITTI / "poses" / "00.txt").read_text().splitlines()[100].split()
    np.testing.assert_array_equal(gt00.poses[100, :3, :].ravel(), np.array(first_line, dtype=float))


def test_read_real_13_column_file():
    traj = kitti.read_poses(TRAJECTORIES / "example_0" / "09.txt")
    assert len(traj) == 1589 and not traj.is_dense
    np.testing.assert_array_equal(traj.frames, np.arange(2, 1591))
    row = (TRAJECTORIES / "example_0" / "09.txt").read_text().splitlines()[0].split()
    np.testing.assert_array_equal(traj.poses[0, :3, :].ravel(), np.array(row[1:], dtype=float))


def test_poses_round_trip_12_columns(tmp_path, gt00):
    path = tmp_path / "poses" / "00.txt"
    kitti.write_poses(path, gt00.poses[:300])
    assert len(path.read_text().splitlines()[0].split()) == 12
    back = kitti.read_poses(path)
    assert back.is_dense and len(back) == 300
    np.testing.assert_allclose(back.poses, gt00.poses[:300], rtol=1e-12, atol=1e-15)


def test_poses_round_trip_13_columns(tmp_path, gt00):
    frames = np.array([3, 4, 10, 94, 95, 4000])
    path = tmp_path / "sparse.txt"
    kitti.write_poses(path, Trajectory(gt00.poses[frames], frames))
    lines = path.read_text().splitlines()
    assert [int(line.split()[0]) for line in lines] == frames.tolist()
    assert all(len(line.split()) == 13 for line in lines)
    back = kitti.read_poses(path)
    np.testing.assert_array_equal(back.frames, frames)
    np.testing.assert_allclose(back.poses, gt00.poses[frames], rtol=1e-12, atol=1e-15)
    # forcing the index on a dense trajectory, and leaving it off
    kitti.write_poses(path, Trajectory.dense(gt00.poses[:5]), with_index=True)
    assert path.read_text().splitlines()[4].split()[0] == "4"
    assert kitti.read_poses(path).is_dense


def test_write_poses_leaves_no_temporary_files(tmp_path, gt00):
    kitti.write_poses(tmp_path / "a.txt", gt00.poses[:3])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]


def _write_lines(path, lines):
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize(
    "bad_line, line_no, words",
    [
        ("1 0 0 0.5 0 1 0 -0.25 0 0 1", 3, ["expected", "11"]),  # wrong column count
        ("1 0 0 0.5 0 1 0 -0.25 0 0 1 2.0 7 8", 3, ["14"]),
        ("1 0 0 0.5 0 1 0 abc 0 0 1 2.0", 3, ["abc"]),  # non-numeric
        ("1 0 0 nan 0 1 0 -0.25 0 0 1 2.0", 3, ["nan"]),
        ("1 0 0 inf 0 1 0 -0.25 0 0 1 2.0", 3, ["infinite"]),
        ("2 0 0 0.5 0 1 0 -0.25 0 0 1 2.0", 3, ["rigid"]),  # scaled rotation
        ("-1 0 0 0.5 0 1 0 -0.25 0 0 1 2.0", 3, ["rigid"]),  # reflection (det -1)
        ("1 0.1 0 0.5 0 1 0 -0.25 0 0 1 2.0", 3, ["rigid"]),  # not orthogonal
    ],
)
def test_bad_pose_line_names_file_and_line(tmp_path, bad_line, line_no, words):
    path = _write_lines(tmp_path / "07.txt", [GOOD_LINE, GOOD_LINE, bad_line, GOOD_LINE])
    with pytest.raises(InputError) as info:
        kitti.read_poses(path)
    message = str(info.value)
    assert message.startswith(f"{path}:{line_no}: "), message
    assert "\n" not in message
    for word in words:
        assert word.lower() in message.lower(), message
    assert info.value.path == path and info.value.line == line_no


def test_bad_first_line_and_empty_and_missing(tmp_path):
    path = _write_lines(tmp_path / "a.txt", ["1 2 3", GOOD_LINE])
    with pytest.raises(InputError, match=r"a\.txt:1: .*12 or 13.*3"):
        kitti.read_poses(path)
    (tmp_path / "empty.txt").write_text("\n\n")
    with pytest.raises(InputError, match=r"empty\.txt: empty"):
        kitti.read_poses(tmp_path / "empty.txt")
    with pytest.raises(InputError, match=r"nope\.txt: .*not found"):
        kitti.read_poses(tmp_path / "nope.txt")


def test_bad_13_column_indices(tmp_path):
    path = _write_lines(tmp_path / "s.txt", [f"0 {GOOD_LINE}", f"2 {GOOD_LINE}", f"2 {GOOD_LINE}"])
    with pytest.raises(InputError, match=r"s\.txt:3: .*increase"):
        kitti.read_poses(path)
    path = _write_lines(tmp_path / "s.txt", [f"0 {GOOD_LINE}", f"1.5 {GOOD_LINE}"])
    with pytest.raises(InputError, match=r"s\.txt:2: .*integer"):
        kitti.read_poses(path)


def test_trailing_blank_lines_are_fine(tmp_path):
    path = tmp_path / "p.txt"
    path.write_text(f"{GOOD_LINE}\n{GOOD_LINE}\n\n\n")
    assert len(kitti.read_poses(path)) == 2


# ----------------------------------------------------------------------------------------------
# calib, times


def test_calib_round_trip(tmp_path):
    Tr = official_tr("05")
    P0 = np.arange(12, dtype=float).reshape(3, 4)
    path = tmp_path / "calib.txt"
    kitti.write_calib(path, Tr, {"P0": np.vstack([P0, [0, 0, 0, 1]])})
    calib = kitti.read_calib(path)
    np.testing.assert_allclose(calib["P0"][:3], P0)
    np.testing.assert_allclose(kitti.read_tr(path), Tr, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("seq", [f"{n:02d}" for n in range(11)])
def test_real_calib_matches_official_tr(seq):
    np.testing.assert_allclose(kitti.read_tr(KITTI / "sequences" / seq / "calib.txt"), official_tr(seq), atol=1e-15)


def test_bad_calib(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text("P0: 1 2 3\nTr: 1 0 0 x 0 1 0 0 0 0 1 0\n")
    with pytest.raises(InputError, match=r"calib\.txt:2: "):
        kitti.read_calib(path)
    path.write_text("P0: 1 2 3\n")
    with pytest.raises(InputError, match=r"calib\.txt: .*Tr"):
        kitti.read_tr(path)
    path.write_text("Tr: 2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(InputError, match=r"calib\.txt: .*rigid"):
        kitti.read_tr(path)
    with pytest.raises(InputError, match=r"missing\.txt: .*not found"):
        kitti.read_calib(tmp_path / "missing.txt")


def test_times_round_trip(tmp_path):
    times = np.arange(50) * 0.103621 + 1.5e-3
    kitti.write_times(tmp_path / "times.txt", times)
    np.testing.assert_allclose(kitti.read_times(tmp_path / "times.txt"), times, rtol=1e-6)
    (tmp_path / "bad.txt").write_text("0.0\n0.1\n0.2 0.3\n")
    with pytest.raises(InputError, match=r"bad\.txt:3: "):
        kitti.read_times(tmp_path / "bad.txt")


# ----------------------------------------------------------------------------------------------
# scans, labels


def test_real_scan_reads_and_memory_maps():
    path = KITTI / "sequences" / "00" / "velodyne" / "000094.bin"
    pts = kitti.read_scan(path)
    assert pts.dtype == np.float32 and pts.shape == (path.stat().st_size // 16, 4)
    assert 100_000 < len(pts) < 130_000
    assert np.isfinite(pts).all()
    r = np.linalg.norm(pts[:, :3], axis=1)
    assert 0.5 < np.median(r) < 40 and r.max() < 130  # metres, HDL-64E
    assert 0.0 <= pts[:, 3].min() and pts[:, 3].max() <= 1.0  # reflectance
    mm = kitti.read_scan(path, mmap=True)
    assert isinstance(mm, np.memmap)
    np.testing.assert_array_equal(mm, pts)


def test_scan_round_trip(tmp_path):
    pts = np.random.default_rng(0).normal(size=(1000, 4)).astype(np.float32)
    path = tmp_path / "velodyne" / "000007.bin"
    kitti.write_scan(path, pts)
    assert path.stat().st_size == 16_000
    np.testing.assert_array_equal(kitti.read_scan(path), pts)
    np.testing.assert_array_equal(kitti.read_scan(path, mmap=True), pts)
    # float64 input is stored as float32
    kitti.write_scan(path, pts.astype(np.float64))
    np.testing.assert_array_equal(kitti.read_scan(path), pts)
    with pytest.raises(ValueError):
        kitti.write_scan(path, pts[:, :3])


@pytest.mark.parametrize("mmap", [False, True])
def test_corrupt_scan_names_the_file(tmp_path, mmap):
    path = tmp_path / "000001.bin"
    path.write_bytes(b"\0" * (16 * 10 + 7))
    with pytest.raises(InputError) as info:
        kitti.read_scan(path, mmap=mmap)
    assert str(info.value).startswith(f"{path}: ") and "167" in str(info.value) and "16" in str(info.value)
    with pytest.raises(InputError, match=r"000002\.bin: .*not found"):
        kitti.read_scan(tmp_path / "000002.bin")


def test_labels_round_trip_and_semantic_ids(tmp_path, tiny_kitti_root):
    root = tiny_kitti_root({"00": 200}, scans=True)
    n = len(kitti.read_scan(root / "sequences" / "00" / "velodyne" / "000094.bin", mmap=True))
    rng = np.random.default_rng(1)
    labels = (rng.integers(0, 2**16, n, dtype=np.uint32) << 16) | rng.integers(0, 260, n, dtype=np.uint32)
    seq = KittiOdometry(root)["00"]
    kitti.write_label(seq.label_file(94), labels)
    np.testing.assert_array_equal(kitti.read_label(seq.label_file(94)), labels)
    ids = seq.semantic_labels(94)
    np.testing.assert_array_equal(ids, labels & 0xFFFF)
    assert ids.max() < 260
    seq.label_file(95).write_bytes(b"\0" * 6)
    with pytest.raises(InputError, match=r"000095\.label: "):
        seq.semantic_labels(95)


# ----------------------------------------------------------------------------------------------
# the folder layout


def test_sparse_scan_frames_of_the_sample(kitti_root):
    seq = KittiOdometry(kitti_root)["00"]
    np.testing.assert_array_equal(seq.scan_frames, [94, 95, 198, 199])
    assert seq.has_poses and seq.has_scans and len(seq) == 4541
    assert seq.scan(198).shape[1] == 4
    assert seq.scan_file(199).name == "000199.bin"
    with pytest.raises(InputError, match=r"000096\.bin"):
        seq.scan(96)
    np.testing.assert_allclose(seq.Tr, official_tr("00"))
    assert seq.labels("velodyne").shape == (4540, 4, 4) == seq.labels("camera").shape
    np.testing.assert_allclose(seq.times[:3], [0.0, 0.1, 0.2])  # no times.txt in the sample


def test_sequence_with_poses_but_no_scans(kitti_root):
    seq = KittiOdometry(kitti_root)["09"]
    assert seq.has_poses and not seq.has_scans
    assert len(seq.scan_frames) == 0 and len(seq) == 1591
    assert seq.lidar_poses.shape == (1591, 4, 4)
    np.testing.assert_allclose(seq.Tr, official_tr("09"))


def test_sequence_with_scans_but_no_poses(tmp_path, tiny_kitti_root):
    root = tiny_kitti_root({"00": 10}, scans=True)
    (root / "poses" / "00.txt").unlink()
    times = np.arange(200) * 0.1
    kitti.write_times(root / "sequences" / "00" / "times.txt", times)
    seq = KittiOdometry(root)["00"]
    assert not seq.has_poses and len(seq) == 200  # last scan 199
    np.testing.assert_allclose(seq.times, times, rtol=1e-6)
    with pytest.raises(InputError, match="no ground truth"):
        _ = seq.poses


def test_dataset_errors(tmp_path, kitti_root):
    with pytest.raises(InputError, match="not found"):
        KittiOdometry(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="not a KITTI odometry root"):
        KittiOdometry(tmp_path / "empty")
    with pytest.raises(InputError, match=r"sequence 11 not found"):
        KittiOdometry(kitti_root)["11"]
    assert KittiOdometry(kitti_root).sequence_ids() == [f"{n:02d}" for n in range(11)]


def test_missing_calib_names_the_file(tiny_kitti_root):
    root = tiny_kitti_root({"09": 20})
    (root / "sequences" / "09" / "calib.txt").unlink()
    with pytest.raises(InputError, match=r"09/calib\.txt: .*not found"):
        _ = KittiOdometry(root)["09"].Tr


@pytest.mark.parametrize(
    "specs, expected",
    [
        (["09", "10"], ["09", "10"]),
        (["00-10"], [f"{n:02d}" for n in range(11)]),
        (["9", "10"], ["09", "10"]),
        (["00-02", "05", "01"], ["00", "01", "02", "05"]),
        ("00,02,05-07", ["00", "02", "05", "06", "07"]),
        (["09-10"], ["09", "10"]),
        (["21"], ["21"]),
    ],
)
def test_parse_sequences(specs, expected):
    assert parse_sequences(specs) == expected


@pytest.mark.parametrize("specs", [["10-08"], ["x"], ["1-"], ["001"], [], [""]])
def test_parse_sequences_rejects(specs):
    with pytest.raises(InputError):
        parse_sequences(specs)
