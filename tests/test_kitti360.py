"""``--dataset kitti360:ROOT``: the KITTI-360 layout, written here from the real scans 94, 95, 198, 199 of
KITTI 00 and their real ground truth in KITTI-360's formats (``cam0_to_world.txt``, or ``poses.txt`` with
``calib_cam_to_pose.txt``, with or without a rectifying rotation), must give what the sparse KITTI root
of the same scans gives: the same camera-0 ground truth, trajectory and RTE / RRE / ATE, the gap
95 → 198 scored as a gap."""

from __future__ import annotations

import datetime
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import KITTI

from kittiodom import kitti
from kittiodom.app.cli import main
from kittiodom.errors import InputError
from kittiodom.folder_dataset import dataset_root, open_dataset, select_sequences
from kittiodom.kitti360_dataset import Kitti360Dataset, Kitti360Sequence, read_datetimes
from kittiodom.transforms import from_vector

FRAMES = (94, 95, 198, 199)
DRIVE = "2013_05_28_drive_0000_sync"
GT00 = kitti.read_poses(KITTI / "poses" / "00.txt")
TR = kitti.read_tr(KITTI / "sequences" / "00" / "calib.txt")
R_RECT = from_vector(np.array([0.0032, -0.0071, 0.0001, 0.0, 0.0, 0.0]))
"""A rectifying rotation of the size of KITTI-360's (a fraction of a degree)."""
CAM_TO_POSE = from_vector(np.array([-1.48, 0.03, -1.60, 1.55, 0.30, -0.45]))
"""Camera 0 → the IMU/GPS pose frame: camera looking forward, the pose frame x forward, z up."""
START = datetime.datetime(2013, 5, 28, 8, 46, 2, 748043)


@pytest.fixture(autouse=True)
def _quiet(monkeypatch):
    monkeypatch.setenv("KITTIODOM_NO_PROGRESS", "1")


def _numbers(values) -> str:
    return " ".join(repr(float(v)) for v in np.ravel(values))  # 17 significant digits: read back exactly


def _stamp(i: int) -> str:
    """Frame i's date-time, 0.1037 s a frame plus :func:`_nanos` ns, with nine fraction digits as KITTI-360 writes them."""
    t = START + datetime.timedelta(microseconds=103_700 * i)
    return t.strftime("%Y-%m-%d %H:%M:%S.%f") + f"{_nanos(i):03d}"


def _nanos(i: int) -> int:
    return (i * 7) % 1000


def _seconds(frames) -> list[float]:
    """The times ``_stamp`` gives the frames, in seconds since frame 0."""
    return [0.1037 * f + 1e-9 * _nanos(f) for f in frames]


def kitti360_root(root: Path, gt: str = "cam0", rect: bool = False, scans=FRAMES, posed=FRAMES,
                  timestamps: int | None = 200) -> Path:
    """A KITTI-360 root with drive 0000: the real scans ``scans`` of KITTI 00 (a frame past 199 gets scan 199),
    ground truth of the frames ``posed`` in ``cam0_to_world.txt`` (``gt="cam0"``) or ``poses.txt`` with
    ``calib_cam_to_pose.txt`` (``gt="imu"``), calibration from KITTI 00's ``Tr``; ``rect``: a ``perspective.txt``
    with a non-identity ``R_rect_00`` (the files then hold unrectified camera-0 transforms)."""
    velodyne = root / "data_3d_raw" / DRIVE / "velodyne_points"
    (velodyne / "data").mkdir(parents=True)
    for f in scans:
        shutil.copy(KITTI / "sequences" / "00" / "velodyne" / f"{min(f, 199):06d}.bin", velodyne / "data" / f"{f:010d}.bin")
    if timestamps:
        (velodyne / "timestamps.txt").write_text("".join(_stamp(i) + "\n" for i in range(timestamps)))
    calib = root / "calibration"
    calib.mkdir()
    R = R_RECT if rect else np.eye(4)
    # Tr = R_rect · cam_to_velo⁻¹  ⇒  cam_to_velo = Tr⁻¹ · R_rect
    (calib / "calib_cam_to_velo.txt").write_text(_numbers((np.linalg.inv(TR) @ R)[:3]) + "\n")
    (calib / "calib_cam_to_pose.txt").write_text("".join(
        f"image_0{k}: {_numbers((CAM_TO_POSE if k == 0 else np.eye(4))[:3])}\n" for k in range(4)))
    if rect:
        (calib / "perspective.txt").write_text(
            "calib_time: 09-Jan-2012 14:00:15\nS_00: 1.392000e+03 5.120000e+02\n"
            f"R_rect_00: {_numbers(R[:3, :3])}\nP_rect_00: {_numbers(np.eye(4)[:3])}\n")
    poses = root / "data_poses" / DRIVE
    poses.mkdir(parents=True)
    P = GT00.poses[list(posed)]
    if gt == "cam0":
        (poses / "cam0_to_world.txt").write_text("".join(f"{f} {_numbers(p)}\n" for f, p in zip(posed, P, strict=True)))
    else:  # P = W · cam_to_pose · R_rect⁻¹  ⇒  W = P · R_rect · cam_to_pose⁻¹
        W = P @ R @ np.linalg.inv(CAM_TO_POSE)
        (poses / "poses.txt").write_text("".join(f"{f} {_numbers(w[:3])}\n" for f, w in zip(posed, W, strict=True)))
    return root


def evaluate(dataset: str, out: Path, *extra: str) -> dict:
    assert main(["evaluate", "--estimator", "icp", "--dataset", dataset, "--out", str(out), "--no-plots", "--quiet",
                 *extra]) == 0
    return json.loads((out / "metrics.json").read_text())["sequences"]


@pytest.mark.parametrize("gt,rect", [("cam0", False), ("imu", False), ("cam0", True), ("imu", True)])
def test_the_drive_reads_as_kitti_00(tmp_path, gt, rect):
    seq = Kitti360Dataset(kitti360_root(tmp_path / "k360", gt, rect)).sequence("0000")
    assert isinstance(seq, Kitti360Sequence) and seq.id == "0000"
    assert seq.scan_frames.tolist() == list(FRAMES)
    assert seq.scan_file(198).name == "0000000198.bin"
    assert seq.poses_file.name == ("cam0_to_world.txt" if gt == "cam0" else "poses.txt")
    assert seq.ground_truth.frames.tolist() == list(FRAMES)  # sparse, the frame ids of the file
    np.testing.assert_allclose(seq.ground_truth.poses, GT00.poses[list(FRAMES)], rtol=0, atol=1e-9)
    np.testing.assert_allclose(seq.Tr, TR, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(seq.scan(95), kitti.read_scan(KITTI / "sequences" / "00" / "velodyne" / "000095.bin"))
    assert len(seq) == 200


def test_times_and_ids(tmp_path):
    root = kitti360_root(tmp_path / "k360")
    (root / "data_3d_raw" / "2013_05_28_drive_0002_sync").mkdir()
    seq = open_dataset(f"kitti360:{root}").sequence("00")
    assert seq.times[0] == 0.0
    np.testing.assert_allclose(seq.times[list(FRAMES)], _seconds(FRAMES), rtol=0, atol=1e-12)
    frames, times = seq.timed_frames()
    assert frames.tolist() == list(FRAMES) and np.array_equal(times, seq.times[list(FRAMES)])
    nanos = tmp_path / "t.txt"
    nanos.write_text("2013-05-28 23:59:59.999999999\n2013-05-29 00:00:00.000000001\n")
    assert read_datetimes(nanos)[1] == pytest.approx(2e-9, abs=1e-15)  # across midnight, to the nanosecond
    dataset = open_dataset(f"kitti360:{root}")
    assert dataset_root(f"kitti360:{root}") == root
    assert dataset.sequence_ids() == ["0000", "0002"]
    assert select_sequences(dataset, None) == ["0000", "0002"]
    assert select_sequences(dataset, ["00"]) == select_sequences(dataset, "0") == ["0000"]
    assert select_sequences(dataset, [DRIVE, "2"]) == ["0000", "0002"]
    assert select_sequences(dataset, ["00-01"]) == ["0000"]  # a range: the drives present in it
    assert select_sequences(dataset, ["00-10", "0000"]) == ["0000", "0002"]
    with pytest.raises(InputError, match="drive 0001 not found .*drives here: 0000, 0002"):
        select_sequences(dataset, ["01"])
    with pytest.raises(InputError, match="no drive in 03-09"):
        select_sequences(dataset, ["03-09"])
    untimed = Kitti360Dataset(kitti360_root(tmp_path / "u", timestamps=None)).sequence("0000")
    np.testing.assert_allclose(untimed.times[list(FRAMES)], [9.4, 9.5, 19.8, 19.9])


def test_a_pose_without_a_scan_and_a_scan_without_a_pose(tmp_path):
    """KITTI-360 leaves poses out where the car stands still: poses of frames without scans (96, 97) are
    never used; a scan without a pose (200) is not run, so it is a gap; one in the middle (95) splits a piece."""
    seq = Kitti360Dataset(kitti360_root(tmp_path / "a", "imu", True, scans=(*FRAMES, 200),
                                        posed=(94, 95, 96, 97, 198, 199), timestamps=201)).sequence("0000")
    assert seq.all_scan_frames.tolist() == [*FRAMES, 200]
    assert seq.scan_frames.tolist() == list(FRAMES)
    assert seq.unposed_scan_frames.tolist() == [200]
    assert seq.ground_truth.frames.tolist() == [94, 95, 96, 97, 198, 199]
    middle = Kitti360Dataset(kitti360_root(tmp_path / "b", posed=(94, 198, 199))).sequence("0000")
    assert middle.scan_frames.tolist() == [94, 198, 199] and middle.unposed_scan_frames.tolist() == [95]
    none = Kitti360Dataset(kitti360_root(tmp_path / "c", posed=(0, 1, 2))).sequence("0000")
    with pytest.raises(InputError, match=r"none of the 4 scans \(frames 94–199\) has a pose"):
        none.scan_frames  # noqa: B018


@pytest.fixture(scope="module")
def kitti_run(tmp_path_factory) -> tuple[dict, Path]:
    """ICP on the sparse KITTI root (the same four scans, tests/data/kitti)."""
    out = tmp_path_factory.mktemp("kitti") / "out"
    return evaluate(str(KITTI), out, "--sequences", "00")["00"], out


@pytest.mark.parametrize("layout", ["cam0_to_world", "poses.txt, R_rect, unposed scan"])
def test_evaluate_gives_the_sparse_kitti_root_result(tmp_path, kitti_run, layout):
    if layout == "cam0_to_world":
        root = kitti360_root(tmp_path / "k360")
    else:
        root = kitti360_root(tmp_path / "k360", "imu", True, scans=(*FRAMES, 200), posed=(94, 95, 96, 198, 199),
                             timestamps=201)
    out = tmp_path / "out"
    m = evaluate(f"kitti360:{root}", out, "--sequences", "0000", "--save-format", "kitti", "tum")["0000"]
    ref, ref_out = kitti_run
    assert m["pieces"] == ref["pieces"] == 2 and m["skipped_pairs"] == 1 and m["frames"] == 4
    for key in ("rte_m", "rte_rmse_m", "rre_deg", "rre_rmse_deg", "ate_m", "path_length_m"):
        # Tr = R_rect · (Tr⁻¹ R_rect)⁻¹ and the composed poses are 1e-16 off KITTI's: translations agree to ~1e-12
        # relative; an RRE of 0.03° is the acos of a number 1.4e-7 below 1, so it moves by ~5e-11° (≤ 2e-9 relative)
        assert m[key] == pytest.approx(ref[key], rel=1e-9, abs=1e-10 if key.startswith("rre") else 1e-12), key
    assert [w["code"] for w in m["warnings"]] == [w["code"] for w in ref["warnings"]] == ["short-drive", "gaps"]
    for name in ("{}.txt", "gt/{}.txt"):
        ours, theirs = kitti.read_poses(out / name.format("0000")), kitti.read_poses(ref_out / name.format("00"))
        assert ours.frames.tolist() == theirs.frames.tolist() == list(FRAMES)
        np.testing.assert_allclose(ours.poses, theirs.poses, rtol=0, atol=1e-12)
    assert (out / "gt" / "0000.txt").read_bytes() == (ref_out / "gt" / "00.txt").read_bytes()  # the same ground truth
    stamps = np.loadtxt(out / "0000.tum")[:, 0]
    np.testing.assert_allclose(stamps, _seconds(FRAMES), rtol=0, atol=1e-9)


def _edit(path: Path, line: int, text: str | None) -> None:
    """Replace line ``line`` (1-based) of ``path`` by ``text`` (``None``: delete the file)."""
    if text is None:
        path.unlink()
        return
    lines = path.read_text().splitlines()
    lines[line - 1] = text
    path.write_text("\n".join(lines) + "\n")


POSE = "data_poses/" + DRIVE
BAD = {
    "cam0 wrong count": ("cam0", f"{POSE}/cam0_to_world.txt", 2, "95 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0", ":2: expected 17 values"),
    "cam0 not a number": ("cam0", f"{POSE}/cam0_to_world.txt", 3, "198 1 0 0 0 0 1 0 0 0 0 1 x3 0 0 0 1",
                          ":3: not a number: 'x3'"),
    "cam0 nan": ("cam0", f"{POSE}/cam0_to_world.txt", 1, "94 1 0 0 0 0 1 0 0 0 0 1 nan 0 0 0 1", ":1: NaN or infinite"),
    "cam0 frame order": ("cam0", f"{POSE}/cam0_to_world.txt", 2, "94 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1",
                         ":2: frame id 94 does not increase"),
    "cam0 frame id": ("cam0", f"{POSE}/cam0_to_world.txt", 2, "95.5 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1",
                      ":2: frame id '95.5' is not a non-negative integer"),
    "cam0 last row": ("cam0", f"{POSE}/cam0_to_world.txt", 2, "95 1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1",
                      ":2: the matrix's last row is 0 0 1 1, not 0 0 0 1"),
    "cam0 not rigid": ("cam0", f"{POSE}/cam0_to_world.txt", 4, "199 2 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1",
                       ":4: pose is not a rigid transform"),
    "poses wrong count": ("imu", f"{POSE}/poses.txt", 1, "94 1 0 0 0 0 1 0 0 0 0 1", ":1: expected 13 values"),
    "cam_to_pose no image_00": ("imu", "calibration/calib_cam_to_pose.txt", 1, "image_04: 1 0 0 0 0 1 0 0 0 0 1 0",
                                ": no 'image_00:' line"),
    "cam_to_pose short line": ("imu", "calibration/calib_cam_to_pose.txt", 2, "image_01: 1 0 0 0 0 1 0 0 0 0 1",
                               ":2: expected 12 values after 'image_01:', found 11"),
    "cam_to_pose missing": ("imu", "calibration/calib_cam_to_pose.txt", 1, None, ": calibration file not found"),
    "cam_to_velo short": ("cam0", "calibration/calib_cam_to_velo.txt", 1, "1 0 0 0 0 1 0 0 0 0 1",
                          ":1: expected 12 values (a 3x4 matrix, row-major), found 11"),
    "cam_to_velo inf": ("cam0", "calibration/calib_cam_to_velo.txt", 1, "1 0 0 0 0 1 0 0 0 0 1 inf",
                        ":1: NaN or infinite"),
    "cam_to_velo missing": ("cam0", "calibration/calib_cam_to_velo.txt", 1, None, ": calibration file not found"),
    "R_rect short": ("rect", "calibration/perspective.txt", 3, "R_rect_00: 1 0 0 0 1 0 0 0",
                     ":3: expected 9 values after 'R_rect_00:', found 8"),
    "timestamps malformed": ("cam0", f"data_3d_raw/{DRIVE}/velodyne_points/timestamps.txt", 5, "2013-05-28 08:46:03,5",
                             ":5: expected a date-time like"),
    "timestamps bad date": ("cam0", f"data_3d_raw/{DRIVE}/velodyne_points/timestamps.txt", 7,
                            "2013-13-28 08:46:03.000000000", ":7: not a valid date-time"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_file_is_one_line_naming_the_file_and_line(tmp_path, capsys, case):
    gt, rel, line, text, expected = BAD[case]
    root = kitti360_root(tmp_path / "k360", "imu" if gt == "imu" else "cam0", rect=gt == "rect")
    _edit(root / rel, line, text)
    capsys.readouterr()
    assert main(["evaluate", "--estimator", "icp", "--dataset", f"kitti360:{root}", "--out", str(tmp_path / "out"),
                 "--no-plots", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert f"{root / rel}{expected}" in err[0], err[0]


@pytest.mark.parametrize("spec,expected", [
    ("missing", "dataset folder not found"),
    ("kitti", "not a KITTI-360 root (no data_3d_raw/ or data_poses/ inside)"),
    ("short times", "100 timestamps, but there is a scan of frame 199 (line i is frame i)"),
    ("drive", "drive 0003 not found"),
])
def test_a_bad_root_is_one_line(tmp_path, capsys, spec, expected):
    root = {"missing": tmp_path / "nowhere", "kitti": KITTI}.get(spec) or kitti360_root(
        tmp_path / "k360", timestamps=100 if spec == "short times" else 200)
    capsys.readouterr()
    assert main(["evaluate", "--estimator", "icp", "--dataset", f"kitti360:{root}", "--out", str(tmp_path / "out"),
                 "--no-plots", "--quiet", *(["--sequences", "03"] if spec == "drive" else [])]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err
