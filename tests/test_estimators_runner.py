"""Bad input and broken estimators: the error names the frame; ``--keep-going`` records and goes on."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from kittiodom import kitti
from kittiodom.app.cli import main
from kittiodom.dataset import KittiOdometry
from kittiodom.errors import InputError
from kittiodom.estimators import registry
from kittiodom.estimators.base import Estimator, Frame, Registration, TrajectorySource
from kittiodom.estimators.runner import EstimatorFailure, run_sequence

DATA = Path(__file__).parent / "data" / "kitti"
BAD_FRAME = 3
N_FRAMES = 6
POINT_TO_POINT = {"method": "point-to-point"}
"""ICP on the scattered synthetic clouds below: too sparse for normals (point-to-plane refuses them)."""


class RaisingEstimator(Estimator):
    name = "test-raising"
    description = "raises on frame 3"
    pairwise = False

    def step(self, frame: Frame):
        if frame.index == BAD_FRAME:
            raise RuntimeError("numerical trouble")
        return None if frame.index == 0 else Registration(np.eye(4))


class NonRigidEstimator(Estimator):
    name = "test-nonrigid"
    description = "returns a scaled matrix on frame 3"
    pairwise = False

    def step(self, frame: Frame):
        scaled = np.diag([2.0, 2.0, 2.0, 1.0])
        return None if frame.index == 0 else Registration(scaled if frame.index == BAD_FRAME else np.eye(4))


class NaNEstimator(Estimator):
    name = "test-nan"
    description = "returns NaN on frame 3"
    pairwise = False

    def step(self, frame: Frame):
        if frame.index == 0:
            return None
        T = np.eye(4)
        if frame.index == BAD_FRAME:
            T[0, 3] = np.nan
        return Registration(T)


class PairwiseOnFrameIds(Estimator):
    """Pairwise: ``preprocess`` keeps only the frame id; ``register`` returns ``bad()`` on frame 3."""

    @staticmethod
    def bad():
        raise NotImplementedError

    def preprocess(self, points):
        return self.current_frame

    def register(self, source, target, init=None):
        return self.bad() if target == BAD_FRAME else Registration(np.eye(4))


class BareMatrixEstimator(PairwiseOnFrameIds):
    name = "test-bare-matrix"
    description = "returns a bare matrix instead of a Registration on frame 3"
    bad = staticmethod(lambda: np.eye(4))


class WrongShapeEstimator(PairwiseOnFrameIds):
    name = "test-wrong-shape"
    description = "returns a 3x3 matrix on frame 3"
    bad = staticmethod(lambda: Registration(np.eye(3)))


@pytest.fixture()
def root(tmp_path) -> Path:
    """A KITTI root with sequence 00 frames 0..5: real GT poses, small synthetic scans."""
    root = tmp_path / "kitti"
    (root / "poses").mkdir(parents=True)
    seq_dir = root / "sequences" / "00"
    (seq_dir / "velodyne").mkdir(parents=True)
    shutil.copy(DATA / "sequences" / "00" / "calib.txt", seq_dir / "calib.txt")
    gt = KittiOdometry(DATA)["00"].poses[:N_FRAMES]
    kitti.write_poses(root / "poses" / "00.txt", gt)
    # one cloud for every frame: ICP registers it fully (unrelated random clouds share too few points
    # within 1 m to register, which the estimators rightly report as a failed frame)
    cloud = np.random.default_rng(0).uniform(-20, 20, (500, 4)).astype(np.float32)
    for i in range(N_FRAMES):
        kitti.write_scan(seq_dir / "velodyne" / f"{i:06d}.bin", cloud)
    return root


def corrupt(root: Path, frame: int = BAD_FRAME) -> Path:
    path = root / "sequences" / "00" / "velodyne" / f"{frame:06d}.bin"
    path.write_bytes(path.read_bytes()[:-5])  # not a multiple of 16 bytes
    return path


@pytest.mark.parametrize(
    ("cls", "message"),
    [(RaisingEstimator, "numerical trouble"), (NonRigidEstimator, "non-rigid"), (NaNEstimator, "non-finite"),
     (WrongShapeEstimator, "not 4x4"), (BareMatrixEstimator, "returned ndarray, not a Registration")],
)
def test_broken_estimator_names_the_frame(root, cls, message):
    seq = KittiOdometry(root)["00"]
    with pytest.raises(EstimatorFailure, match=rf"frame {BAD_FRAME}: .*{message}"):
        run_sequence(cls(), seq, show_progress=False)
    result = run_sequence(cls(), seq, keep_going=True, show_progress=False)
    assert [f["frame"] for f in result.failures] == [BAD_FRAME]
    assert result.failures[0]["stage"] == "estimate" and message in result.failures[0]["error"]
    assert len(result.trajectory) == N_FRAMES
    assert np.isfinite(result.trajectory.poses).all()


def test_run_sequence_takes_estimators_only(root):
    seq = KittiOdometry(root)["00"]
    source = registry.create(f"file:{root}")
    assert isinstance(source, TrajectorySource)
    with pytest.raises(TypeError, match="'file' is a trajectory source"):
        run_sequence(source, seq, show_progress=False)


def test_scan_failing_to_load_mid_sequence(root):
    path = corrupt(root)
    seq = KittiOdometry(root)["00"]
    with pytest.raises(InputError) as info:
        run_sequence(registry.create("icp", POINT_TO_POINT), seq, show_progress=False)
    assert str(path) in str(info.value) or path.name in str(info.value)
    result = run_sequence(registry.create("icp", POINT_TO_POINT), seq, keep_going=True, show_progress=False)
    assert [(f["frame"], f["stage"]) for f in result.failures] == [(BAD_FRAME, "load"), (BAD_FRAME + 1, "estimate")]
    assert len(result.trajectory) == N_FRAMES  # the lost frame and the one after it are filled by constant velocity
    assert np.isfinite(result.trajectory.poses).all()


def test_kiss_icp_restarts_after_a_lost_scan(root):
    corrupt(root)
    seq = KittiOdometry(root)["00"]
    result = run_sequence(registry.create("kiss-icp"), seq, keep_going=True, show_progress=False)
    assert {f["frame"] for f in result.failures} == {BAD_FRAME, BAD_FRAME + 1}  # lost scan, then restart
    assert np.isfinite(result.trajectory.poses).all()


@pytest.fixture()
def broken_builtin(monkeypatch):
    monkeypatch.setitem(registry.BUILTIN, "test-raising", f"{__name__}:RaisingEstimator")
    return "test-raising"


def test_evaluate_cli_stops_and_names_the_frame(root, tmp_path, broken_builtin, capsys):
    out = tmp_path / "out"
    code = main(["evaluate", "--estimator", broken_builtin, "--dataset", str(root), "--sequences", "00",
                 "--out", str(out), "--no-plots", "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert f"frame {BAD_FRAME}" in err and "numerical trouble" in err
    assert not out.exists()


def test_evaluate_cli_keep_going_counts_failed_frames(root, tmp_path, broken_builtin):
    out = tmp_path / "out"
    code = main(["evaluate", "--estimator", broken_builtin, "--dataset", str(root), "--sequences", "00",
                 "--out", str(out), "--no-plots", "--quiet", "--keep-going"])
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["sequences"]["00"]["failed_frames"] == 1
    failures = json.loads((out / "failures.json").read_text())
    assert [(f["sequence"], f["frame"], f["stage"]) for f in failures] == [("00", BAD_FRAME, "estimate")]


def test_evaluate_cli_unknown_estimator_and_parameter(root, tmp_path, capsys):
    args = ["--dataset", str(root), "--sequences", "00", "--out", str(tmp_path / "o"), "--no-plots", "--quiet"]
    assert main(["evaluate", "--estimator", "kiss", *args]) == 2
    err = capsys.readouterr().err
    assert "unknown estimator 'kiss'" in err and "kiss-icp" in err and "constant-velocity" in err
    assert main(["evaluate", "--estimator", "icp", "--param", "iterations=5", *args]) == 2
    err = capsys.readouterr().err
    assert "unknown parameter 'iterations'" in err and "max_iterations" in err


def test_evaluate_cli_corrupt_scan(root, tmp_path, capsys):
    path = corrupt(root)
    args = ["evaluate", "--estimator", "icp", "--param", "method=point-to-point", "--dataset", str(root), "--sequences",
            "00", "--no-plots", "--quiet"]
    assert main([*args, "--out", str(tmp_path / "stop")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "16" in err
    assert not (tmp_path / "stop").exists()
    assert main([*args, "--out", str(tmp_path / "go"), "--keep-going"]) == 0
    metrics = json.loads((tmp_path / "go" / "metrics.json").read_text())["sequences"]["00"]
    assert metrics["failed_frames"] == 2 and metrics["frames"] == N_FRAMES  # the lost scan and the pair after it
    failures = json.loads((tmp_path / "go" / "failures.json").read_text())
    assert [(f["frame"], f["stage"]) for f in failures] == [(BAD_FRAME, "load"), (BAD_FRAME + 1, "estimate")]
