"""scripts/average_trajectories.py on the real KITTI 00 ground truth and estimates perturbed from it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from kittiodom.kitti import read_poses, write_poses
from kittiodom.labels import frame_to_frame, integrate

ROOT = Path(__file__).resolve().parents[1]
POSES = ROOT / "tests" / "data" / "kitti" / "poses"
FRAMES = 300


def _run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "average_trajectories.py"), *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def _perturbed(P: np.ndarray, yaw: float, shift: np.ndarray) -> np.ndarray:
    """Poses whose every motion is turned by ``yaw`` rad more about the camera's y and moved by ``shift`` m."""
    T = frame_to_frame(P)
    T[:, :3, :3] = Rotation.from_rotvec([0.0, yaw, 0.0]).as_matrix() @ T[:, :3, :3]
    T[:, :3, 3] += shift
    return integrate(T, P[0])


def test_the_average_of_opposite_errors_is_the_truth_and_one_estimate_averages_to_itself(tmp_path):
    truth = read_poses(POSES / "00.txt").poses[:FRAMES]
    shift = np.array([0.05, -0.02, 0.1])
    for name, yaw, sign in (("a", 0.004, 1), ("b", -0.004, -1)):
        (tmp_path / name).mkdir()
        write_poses(tmp_path / name / "00.txt", _perturbed(truth, yaw, sign * shift))
    (tmp_path / "t").mkdir()
    write_poses(tmp_path / "t" / "00.txt", truth)
    res = _run(tmp_path / "out", tmp_path / "a", tmp_path / "b")
    assert res.returncode == 0, res.stderr
    averaged = read_poses(tmp_path / "out" / "00.txt").poses
    a = read_poses(tmp_path / "a" / "00.txt").poses
    assert np.abs(a[-1, :3, 3] - truth[-1, :3, 3]).max() > 5.0  # each input drifts by metres
    # the mean motion is the truth's to second order in the 0.23° turn; the chain stays within 2 cm
    err = np.linalg.inv(frame_to_frame(truth)) @ frame_to_frame(averaged)
    assert np.degrees(Rotation.from_matrix(err[:, :3, :3]).magnitude()).max() < 1e-6
    assert np.abs(err[:, :3, 3]).max() < 1e-4
    assert np.abs(averaged[:, :3, 3] - truth[:, :3, 3]).max() < 0.02
    assert _run(tmp_path / "same", tmp_path / "t", tmp_path / "t").returncode == 0
    assert np.allclose(read_poses(tmp_path / "same" / "00.txt").poses, truth, atol=1e-9)


def test_inputs_with_other_frames_give_one_line_and_no_output(tmp_path):
    truth = read_poses(POSES / "00.txt").poses[:FRAMES]
    for name, n in (("a", FRAMES), ("b", FRAMES - 1)):
        (tmp_path / name).mkdir()
        write_poses(tmp_path / name / "00.txt", truth[:n])
    res = _run(tmp_path / "out", tmp_path / "a", tmp_path / "b")
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and str(tmp_path / "b" / "00.txt") in res.stderr and "other frames" in res.stderr
    assert not (tmp_path / "out").exists()
    res = _run(tmp_path / "out", tmp_path / "a")
    assert res.returncode == 2 and "two or more" in res.stderr
