"""Gaps are gaps: scans that skip frames keep their frame numbers, nothing is registered across a
gap, and every score (drift segments, RTE/RRE pairs, ATE, path length) lies within one unbroken
piece. On the real scans 94, 95, 198, 199 of KITTI 00, as a scan folder and as a sparse KITTI root."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import KITTI

from kittiodom import kitti
from kittiodom.app.cli import main
from kittiodom.errors import InputError
from kittiodom.eval.metrics import evaluate_sequence
from kittiodom.folder_dataset import FolderDataset
from kittiodom.trajectory import Trajectory
from kittiodom.transforms import from_rt

FRAMES = (94, 95, 198, 199)
GT00 = kitti.read_poses(KITTI / "poses" / "00.txt")


@pytest.fixture(autouse=True)
def _quiet(monkeypatch):
    monkeypatch.setenv("KITTIODOM_NO_PROGRESS", "1")


def scan_folder(folder: Path, poses: str = "per-scan", names=None) -> Path:
    """The four real scans under their KITTI names, with calib.txt and ground truth."""
    folder.mkdir(parents=True)
    for f, name in zip(FRAMES, names or [f"{f:06d}" for f in FRAMES], strict=True):
        shutil.copy(KITTI / "sequences" / "00" / "velodyne" / f"{f:06d}.bin", folder / f"{name}.bin")
    shutil.copy(KITTI / "sequences" / "00" / "calib.txt", folder / "calib.txt")
    if poses == "per-scan":
        kitti.write_poses(folder / "poses.txt", GT00.poses[list(FRAMES)])
    elif poses == "per-frame":
        shutil.copy(KITTI / "poses" / "00.txt", folder / "poses.txt")
    return folder


def evaluate(dataset: str, out: Path, *extra: str) -> dict:
    assert main(["evaluate", "--estimator", "icp", "--dataset", dataset, "--out", str(out), "--no-plots", "--quiet",
                 *extra]) == 0
    return json.loads((out / "metrics.json").read_text())["sequences"]["00"]


def piece_path_m() -> float:
    return sum(float(np.linalg.norm(GT00.poses[b, :3, 3] - GT00.poses[a, :3, 3])) for a, b in ((94, 95), (198, 199)))


def test_folder_frames_are_the_numbers_of_the_names(tmp_path):
    seq = FolderDataset(scan_folder(tmp_path / "s")).sequence("00")
    assert seq.scan_frames.tolist() == list(FRAMES)
    assert seq.scan_file(198).name == "000198.bin"
    assert seq.ground_truth.frames.tolist() == list(FRAMES)  # one pose per scan: the scans' frames
    np.testing.assert_array_equal(seq.ground_truth.poses, GT00.poses[list(FRAMES)])
    full = FolderDataset(scan_folder(tmp_path / "f", poses="per-frame")).sequence("00")
    assert full.ground_truth.is_dense and len(full.ground_truth) == len(GT00)  # one pose per frame number
    np.testing.assert_allclose(full.times[list(FRAMES)], [9.4, 9.5, 19.8, 19.9])
    named = FolderDataset(scan_folder(tmp_path / "n", names=["a", "b", "c", "d"])).sequence("00")
    assert named.scan_frames.tolist() == [0, 1, 2, 3]  # names that are not numbers: frames in name order


def test_two_names_of_one_frame_number_are_refused(tmp_path):
    folder = scan_folder(tmp_path / "s", poses="none")
    shutil.copy(folder / "000094.bin", folder / "94.bin")
    with pytest.raises(InputError, match="scans 000094.bin and 94.bin name the same frame number"):
        FolderDataset(folder).sequence("00").scan_frames  # noqa: B018


@pytest.mark.parametrize("layout", ["folder per-scan poses", "folder per-frame poses", "sparse KITTI root"])
def test_a_gap_splits_the_scores(tmp_path, layout):
    """95 → 198 is never registered; path length, RTE/RRE and ATE come from the two pieces alone,
    and equal the pieces evaluated one by one."""
    if layout == "sparse KITTI root":
        spec = str(KITTI)
    else:
        spec = f"folder:{scan_folder(tmp_path / 's', poses=layout.split()[1])}"
    m = evaluate(spec, tmp_path / "out", "--sequences", "00")
    assert m["pieces"] == 2 and m["skipped_pairs"] == 1 and m["frames"] == 4
    assert m["path_length_m"] == pytest.approx(piece_path_m(), rel=1e-7)  # not the 103 m across the gap
    assert [w["code"] for w in m["warnings"]] == ["short-drive", "gaps"]
    assert kitti.read_poses(tmp_path / "out" / "00.txt").frames.tolist() == list(FRAMES)
    assert kitti.read_poses(tmp_path / "out" / "gt" / "00.txt").frames.tolist() == list(FRAMES)
    # the same ICP results, poses anchored 100 m apart: equal to rounding
    a = evaluate(str(KITTI), tmp_path / "a", "--sequences", "00", "--frames", "94:96")
    b = evaluate(str(KITTI), tmp_path / "b", "--sequences", "00", "--frames", "198:200")
    assert m["rte_m"] == pytest.approx((a["rte_m"] + b["rte_m"]) / 2, rel=1e-5)
    assert m["rre_deg"] == pytest.approx((a["rre_deg"] + b["rre_deg"]) / 2, rel=1e-5)
    assert m["ate_m"] == pytest.approx(np.sqrt((a["ate_m"] ** 2 + b["ate_m"] ** 2) / 2), rel=1e-5)


def test_an_estimate_file_with_one_pose_per_scan_scores_those_frames(tmp_path):
    """KISS-ICP on a scan folder writes one pose per scan: they are the scans' frames."""
    folder = scan_folder(tmp_path / "s")
    est = tmp_path / "est"
    est.mkdir()
    kitti.write_poses(est / "00_poses_kitti.txt", np.linalg.inv(GT00.poses[94]) @ GT00.poses[list(FRAMES)])
    assert main(["evaluate", "--estimator", f"file:{est}", "--dataset", f"folder:{folder}", "--out",
                 str(tmp_path / "out"), "--no-plots", "--quiet"]) == 0
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())["sequences"]["00"]
    assert m["pieces"] == 2 and m["rte_m"] < 1e-6 and m["ate_m"] < 1e-6


def test_drift_segments_never_cross_a_break():
    """On all of 00 with a break at frame 2000: the pooled segments are those of the two halves
    scored alone, each within its half."""
    rng = np.random.default_rng(0)
    steps = np.linalg.inv(GT00.poses[:-1]) @ GT00.poses[1:]
    noise = np.array([from_rt(np.eye(3), rng.normal(0, 0.01, 3)) for _ in steps])
    poses = [np.eye(4)]
    for T, n in zip(steps, noise, strict=True):
        poses.append(poses[-1] @ T @ n)
    est = Trajectory.dense(GT00.poses[0] @ np.array(poses))
    whole = evaluate_sequence(GT00, est, breaks=[2000])
    first = evaluate_sequence(Trajectory.dense(GT00.poses[:2000]), Trajectory.dense(est.poses[:2000]))
    second = evaluate_sequence(Trajectory.dense(GT00.poses[2000:]), Trajectory.dense(est.poses[2000:]))
    assert len(whole.segments) == len(first.segments) + len(second.segments) > 0
    assert whole.values["t_rel_pct"] == pytest.approx(
        np.mean(np.concatenate([first.segments.t_err, second.segments.t_err])) * 100, rel=1e-12)
    starts = whole.segments.first_frame
    assert np.all((starts < 2000) | (starts >= 2000))
    assert starts[starts >= 2000].min() == 2000
    assert whole.values["path_length_m"] == pytest.approx(
        first.values["path_length_m"] + second.values["path_length_m"], rel=1e-12)
    assert len(whole.rte_m) == len(GT00) - 2  # the pair 1999 → 2000 is not scored
    unbroken = evaluate_sequence(GT00, est)
    assert unbroken.values["t_rel_pct"] != whole.values["t_rel_pct"]
