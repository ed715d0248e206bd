"""TUM trajectories: reading (errors like KITTI files), writing, association by timestamp, and
``evaluate --format tum`` / ``--save-format tum`` on real trajectories."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import TRAJECTORIES

from kittiodom import kitti, tum
from kittiodom.app.cli import main
from kittiodom.errors import InputError

ORB = TRAJECTORIES / "kitti00_orb_slam2.txt"
KEYS = ("t_rel_pct", "r_rel_deg_per_100m", "ate_m", "rte_m", "rte_rmse_m", "rre_deg", "rre_rmse_deg", "segments")


def _times(n: int) -> np.ndarray:
    """KITTI-like scan times: ~0.1036 s apart, not evenly."""
    i = np.arange(n)
    return 0.1036 * i + 0.0004 * np.sin(i)


@pytest.fixture
def root_00(tmp_path, tiny_kitti_root):
    root = tiny_kitti_root({"00": None})
    kitti.write_times(root / "sequences" / "00" / "times.txt", _times(4541))
    return root


def _evaluate(results: Path, root: Path, out: Path, *extra: str) -> int:
    return main(["evaluate", "--estimator", f"file:{results}", "--dataset", str(root), "--sequences", "00",
                 "--out", str(out), "--no-plots", "--quiet", *extra])


def _metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())["sequences"]["00"]


def _projected(poses: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(poses[:, :3, :3])
    out = poses.copy()
    out[:, :3, :3] = U @ Vt
    return out


def _write_lines(path: Path, lines: list[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


# --- reading and writing ---------------------------------------------------------------------


def test_write_read_round_trip(tmp_path):
    traj = kitti.read_poses(ORB)
    poses = _projected(traj.poses)
    times = _times(len(poses))
    tum.write_tum(tmp_path / "a.tum", times, poses)
    back = tum.read_tum(tmp_path / "a.tum")
    np.testing.assert_array_equal(back.times, times)  # timestamps and positions are written losslessly
    np.testing.assert_array_equal(back.poses[:, :3, 3], poses[:, :3, 3])
    np.testing.assert_allclose(back.poses, poses, atol=1e-14)


def test_comments_blank_lines_and_order(tmp_path):
    lines = ["# timestamp tx ty tz qx qy qz qw", "", "2.0 1 2 3 0 0 0 1", "1.0 4 5 6 0 0 0.7071068 0.7071068"]
    t = tum.read_tum(_write_lines(tmp_path / "x.tum", lines))
    np.testing.assert_array_equal(t.times, [1.0, 2.0])
    np.testing.assert_array_equal(t.lines, [4, 3])
    np.testing.assert_allclose(t.poses[0, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-7)


GOOD = "0.5 1 2 3 0 0 0 1"
BAD = {
    "columns": ("0.6 1 2 3 0 0 1", 3, "expected 8 values"),
    "number": ("0.6 1 2 x3 0 0 0 1", 3, "not a number: 'x3'"),
    "nan": ("0.6 1 nan 3 0 0 0 1", 3, "NaN or infinite"),
    "quaternion": ("0.6 1 2 3 0 0 0 2", 3, "not a unit quaternion"),
    "zero_quaternion": ("0.6 1 2 3 0 0 0 0", 3, "not a unit quaternion"),
    "repeated_time": ("0.5 1 2 3 0 0 0 1", 3, "repeats"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_malformed_lines_name_file_and_line(tmp_path, case):
    line, number, message = BAD[case]
    path = _write_lines(tmp_path / "x.tum", ["# header", GOOD, line, "0.7 1 2 3 0 0 0 1"])
    with pytest.raises(InputError) as exc:
        tum.read_tum(path)
    assert str(exc.value).startswith(f"{path}:{number}: ") and message in str(exc.value), exc.value


def test_empty_file(tmp_path):
    with pytest.raises(InputError, match="empty TUM"):
        tum.read_tum(_write_lines(tmp_path / "x.tum", ["# only a comment"]))


def test_associate_nearest_within_tolerance_and_one_pose_per_frame():
    times = np.array([0.0, 0.1, 0.2, 0.3])
    stamps = np.array([-0.02, 0.004, 0.098, 0.101, 0.25, 0.305, 0.5])
    np.testing.assert_array_equal(tum.associate(stamps, times, 0.01), [-1, 0, -1, 1, -1, 3, -1])


# --- evaluate --------------------------------------------------------------------------------


def test_kitti_to_tum_and_back_scores_identically(tmp_path, root_00):
    """A trajectory written as TUM by ``--save-format tum`` and read back with ``--format tum``
    scores as the KITTI file does. TUM stores a quaternion, so the KITTI rotation blocks (9 rounded
    numbers, not exactly orthonormal) come back projected onto the nearest rotation: the exact
    comparison is with that projected KITTI file; against the raw file the drift agrees to 1e-5."""
    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / "00.txt").write_text(ORB.read_text())
    assert _evaluate(raw, root_00, tmp_path / "o1", "--save-format", "kitti", "tum") == 0
    assert (tmp_path / "o1" / "00.tum").is_file() and (tmp_path / "o1" / "gt" / "00.tum").is_file()
    assert _evaluate(tmp_path / "o1", root_00, tmp_path / "o2", "--format", "tum") == 0
    projected = tmp_path / "projected"
    kitti.write_poses(projected / "00.txt", _projected(kitti.read_poses(ORB).poses))
    assert _evaluate(projected, root_00, tmp_path / "o3") == 0
    back, ref, orig = _metrics(tmp_path / "o2"), _metrics(tmp_path / "o3"), _metrics(tmp_path / "o1")
    for key in KEYS:
        np.testing.assert_allclose(back[key], ref[key], rtol=1e-9, err_msg=key)
    for key in ("t_rel_pct", "ate_m", "rte_m"):
        np.testing.assert_allclose(back[key], orig[key], rtol=1e-5, err_msg=key)
    assert back["association"]["matched"] == 4541 and back["association"]["unmatched"] == 0
    gt_tum = tum.read_tum(tmp_path / "o1" / "gt" / "00.tum")
    np.testing.assert_array_equal(gt_tum.times, kitti.read_times(root_00 / "sequences" / "00" / "times.txt"))


def test_jittered_missing_unsorted_and_stray_poses(tmp_path, root_00, capsys):
    """Timestamps jittered by up to ±4 ms, a third of the poses missing, lines shuffled and five
    poses at times no frame has: the rest score exactly as the sparse KITTI file of the same frames."""
    rng = np.random.default_rng(0)
    poses = _projected(kitti.read_poses(ORB).poses)
    times = kitti.read_times(root_00 / "sequences" / "00" / "times.txt")
    keep = np.sort(rng.choice(len(poses), size=3000, replace=False))
    keep[0] = 0
    stamps = times[keep] + rng.uniform(-0.004, 0.004, len(keep))
    stray_t = times[[100, 200, 300, 400, 500]] + 0.05
    text = tum.format_tum(np.concatenate([stamps, stray_t]), np.concatenate([poses[keep], poses[:5]])).splitlines()
    rng.shuffle(text)
    _write_lines(tmp_path / "tum" / "00.txt", text)
    assert _evaluate(tmp_path / "tum", root_00, tmp_path / "o", "--format", "tum") == 0
    err = capsys.readouterr().err
    assert "5 of 3005 poses match no frame" in err
    got = _metrics(tmp_path / "o")
    assert got["association"]["unmatched"] == 5 and got["association"]["matched"] == 3000
    assert got["association"]["max_time_diff_s"] <= 0.004 + 1e-12
    assert [w["code"] for w in got["warnings"]] == ["other-time-span"]
    kitti.write_poses(tmp_path / "sparse" / "00.txt", kitti.Trajectory(poses[keep], keep))
    assert _evaluate(tmp_path / "sparse", root_00, tmp_path / "ref") == 0
    ref = _metrics(tmp_path / "ref")
    assert got["frames"] == ref["frames"] == 3000
    for key in KEYS:
        np.testing.assert_allclose(got[key], ref[key], rtol=1e-8, err_msg=key)  # summation order of the shuffled file


def test_tolerance_and_too_few_matches(tmp_path, root_00, capsys):
    poses = _projected(kitti.read_poses(ORB).poses)
    tum.write_tum(tmp_path / "late" / "00.tum", _times(len(poses)) + 0.02, poses)  # every pose 20 ms late
    out = tmp_path / "o"
    assert _evaluate(tmp_path / "late", root_00, out, "--format", "tum") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"error: {tmp_path / 'late' / '00.tum'}: only 0 of 4541")
    assert not out.exists()
    assert _evaluate(tmp_path / "late", root_00, out, "--format", "tum", "--max-time-diff", "0.03") == 0
    assert _metrics(out)["association"]["matched"] == 4541


def test_malformed_tum_through_evaluate(tmp_path, root_00, capsys):
    lines = tum.format_tum(_times(4541), _projected(kitti.read_poses(ORB).poses)).splitlines()
    lines[41] = lines[41].rsplit(" ", 1)[0]
    path = _write_lines(tmp_path / "bad" / "00.txt", lines)
    assert _evaluate(tmp_path / "bad", root_00, tmp_path / "o", "--format", "tum") == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: {path}:42: expected 8 values (timestamp tx ty tz qx qy qz qw), found 7"
    assert not (tmp_path / "o").exists()


def test_evo_reads_a_written_tum_file(tmp_path, root_00):
    """evo (optional, not a dependency) reads what ``--save-format tum`` writes."""
    file_interface = pytest.importorskip("evo.tools.file_interface")
    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / "00.txt").write_text(ORB.read_text())
    assert _evaluate(raw, root_00, tmp_path / "o", "--save-format", "tum") == 0
    traj = file_interface.read_tum_trajectory_file(str(tmp_path / "o" / "00.tum"))
    ours = tum.read_tum(tmp_path / "o" / "00.tum")
    np.testing.assert_array_equal(traj.timestamps, ours.times)
    np.testing.assert_allclose(traj.poses_se3, ours.poses, atol=1e-12)
    assert not (tmp_path / "o" / "00.txt").exists()
