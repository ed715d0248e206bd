"""The pip-installable odometry systems (genz-icp, small-gicp, kiss-slam) behind the estimator interface.

Each system's tests skip when its package is missing (``pip install 'kittiodom[systems]'``; CI
installs them with ``KITTIODOM_TEST_DEPS=1``); the listing and the error without a package are
tested by hiding the package (``importlib.util.find_spec``), installed or not.
"""

from __future__ import annotations

import csv
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from kittiodom.app.cli import main
from kittiodom.dataset import KittiOdometry
from kittiodom.errors import InputError
from kittiodom.estimators.registry import OPTIONAL, create
from kittiodom.transforms import inverse, rotation_angle, translation_norm

DATA = Path(__file__).parent / "data"
KITTI = DATA / "kitti"
VELO = KITTI / "sequences" / "00" / "velodyne"
SYSTEMS = tuple(OPTIONAL)
MODULES = {name: module for name, (_, module, _) in OPTIONAL.items()}


def installed(name: str) -> bool:
    return importlib.util.find_spec(MODULES[name]) is not None


def needs(name: str):
    return pytest.mark.skipif(not installed(name), reason=f"{name} is not installed (pip install 'kittiodom[{name}]')")


def errors(T: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    E = inverse(T_gt) @ T
    return float(translation_norm(E)), float(np.degrees(rotation_angle(E)))


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    """40 frames along KITTI 00 at 500 azimuth steps (about 30 m): the short simulated drive."""
    root = tmp_path_factory.mktemp("systems-sim")
    assert main(["simulate", "--out", str(root), "--frames", "0:40", "--azimuth-steps", "500", "--workers", "1",
                 "--no-progress"]) == 0
    return root


# RTE / ATE bounds (m) on the drive, a little above what each scored when measured (see docs/systems.md):
# genz-icp 0.0073 / 0.028, small-gicp 0.0087 / 0.185, VGICP 0.0094 / 0.19, kiss-slam 0.213 / 4.6
# (kiss-icp's own figure on these sparse 500-step scans), constant-velocity 0.665 / 16.7.
BOUNDS = {"genz-icp": (0.02, 0.1), "small-gicp": (0.02, 0.4), "vgicp": (0.02, 0.4), "kiss-slam": (0.3, 6.0)}


def test_every_installed_system_beats_constant_velocity_on_a_simulated_drive(drive, tmp_path, capsys):
    present = [name for name in SYSTEMS if installed(name)]
    if not present:
        pytest.skip("no optional system is installed")
    args = ["evaluate", "--dataset", str(drive), "--sequences", "00", "--out", str(tmp_path / "ev"), "--quiet"]
    for name in present:
        args += ["--estimator", name]
    if "small-gicp" in present:
        args += ["--estimator", "small-gicp", "--param", "registration_type=VGICP", "--label", "vgicp"]
    args += ["--estimator", "constant-velocity"]
    code = main(args)
    table = capsys.readouterr().out
    assert code == 0, table
    with open(tmp_path / "ev" / "comparison.csv", newline="") as f:
        rows = {r["estimator"]: r for r in csv.DictReader(f) if r["sequence"] == "00"}
    floor_rte, floor_ate = float(rows["constant-velocity"]["rte_m"]), float(rows["constant-velocity"]["ate_m"])
    for label in [*present, *(["vgicp"] if "small-gicp" in present else [])]:
        rte, ate = float(rows[label]["rte_m"]), float(rows[label]["ate_m"])
        assert int(rows[label]["frames"]) == 40
        assert rte < floor_rte / 2 and ate < floor_ate / 2, (label, rte, ate, floor_rte, floor_ate)
        assert rte <= BOUNDS[label][0] and ate <= BOUNDS[label][1], (label, rte, ate)
        assert (tmp_path / "ev" / label / "00.txt").is_file()


@needs("small-gicp")
@pytest.mark.parametrize("registration_type", ["GICP", "VGICP"])
@pytest.mark.parametrize("frame", [94, 198])
def test_register_small_gicp_on_real_kitti_pairs(frame, registration_type, capsys):
    T_gt = KittiOdometry(KITTI)["00"].labels("velodyne")[frame]
    code = main(["register", "--estimator", "small-gicp", "--param", f"registration_type={registration_type}", "--json",
                 str(VELO / f"{frame:06d}.bin"), str(VELO / f"{frame + 1:06d}.bin")])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    t_err, r_err = errors(np.array(out["T"]), T_gt)
    assert t_err <= 0.03 and r_err <= 0.1, f"{registration_type} {frame}: {t_err * 100:.2f} cm, {r_err:.3f} deg"
    assert out["fitness"] > 0.9 and out["info"]["converged"]
    assert out["T"][0][3] < -0.4  # T maps frame i onto i+1: the inverse of the forward ego-motion


@pytest.mark.parametrize("name", ["genz-icp", "kiss-slam"])
def test_sequence_pipelines_refuse_pairwise_registration(name, capsys):
    if not installed(name):
        pytest.skip(f"{name} is not installed")
    code = main(["register", "--estimator", name, str(VELO / "000094.bin"), str(VELO / "000095.bin")])
    err = capsys.readouterr().err
    assert code == 2 and "sequence pipeline" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(("name", "params", "message"), [
    ("small-gicp", {"registration_type": "NDT"}, "choose one of GICP, VGICP, ICP, PLANE_ICP"),
    ("small-gicp", {"num_neighbors": "3"}, "num_neighbors must be an integer >= 5"),
    ("small-gicp", {"downsampling_resolution": "inf"}, "must be a finite number >= 0.01, <= 10"),
    ("genz-icp", {"min_range": "200"}, "need min_range < max_range"),
    ("genz-icp", {"planarity_threshold": "0"}, "planarity_threshold must be a finite number > 0"),
    ("kiss-slam", {"overlap_threshold": "2"}, "overlap_threshold must be a finite number > 0, <= 1"),
    ("kiss-slam", {"splitting_distnce": "50"}, "unknown parameter 'splitting_distnce'"),
])
def test_invalid_parameters_are_refused_in_one_line(name, params, message):
    if not installed(name):
        pytest.skip(f"{name} is not installed")
    with pytest.raises(InputError) as exc:
        create(name, params)
    assert message in str(exc.value) and "\n" not in str(exc.value) and f"estimator {name!r}" in str(exc.value)


@pytest.fixture
def hidden(monkeypatch):
    """Every optional system's package looks absent to the registry."""
    real = importlib.util.find_spec
    hide = set(MODULES.values())
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a, **k: None if name.split(".")[0] in hide else real(name, *a, **k))


def test_missing_systems_are_listed_with_their_install_command(hidden, capsys):
    assert main(["estimators"]) == 0
    lines = capsys.readouterr().out.splitlines()
    for name in SYSTEMS:
        line = next(ln for ln in lines if ln.split()[0] == name)
        assert line.split(None, 1)[1] == f"(not installed: pip install 'kittiodom[{name}]')"
    assert any(ln.split()[0] == "kiss-icp" for ln in lines)  # the rest is listed as before
    assert main(["estimators", "--json"]) == 0
    entries = {e["name"]: e for e in json.loads(capsys.readouterr().out)}
    assert entries["small-gicp"]["installed"] is False
    assert entries["small-gicp"]["install"] == "pip install 'kittiodom[small-gicp]'"


def test_evaluate_without_the_package_names_the_install_command(hidden, tiny_kitti_root, tmp_path, capsys):
    root = tiny_kitti_root({"00": None}, scans=True)
    code = main(["evaluate", "--estimator", "genz-icp", "--dataset", str(root), "--sequences", "00",
                 "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert err == ("error: estimator 'genz-icp' needs the genz-icp package, which is not installed: "
                   "pip install 'kittiodom[genz-icp]'")


def test_installed_systems_are_listed_with_their_package_version(capsys):
    from importlib.metadata import version

    assert main(["estimators", "--json"]) == 0
    entries = {e["name"]: e for e in json.loads(capsys.readouterr().out)}
    for name in SYSTEMS:
        if installed(name):
            assert entries[name]["package"] == f"{name} {version(name)}" and entries[name]["pairwise"] == (
                name == "small-gicp")
        else:
            assert entries[name]["installed"] is False


@needs("genz-icp")
def test_genz_defaults_are_its_kitti_preset():
    yaml = pytest.importorskip("yaml")
    from importlib.resources import files

    from kittiodom.estimators.genz import KITTI_PRESET, GenZConfig, genz_config

    preset = yaml.safe_load(files("genz_icp.config").joinpath("pretuned", "kitti.yaml").read_text())
    flat = {key: value for section in preset.values() for key, value in section.items()}
    assert flat == KITTI_PRESET
    library = genz_config(GenZConfig()).model_dump()
    assert library["mapping"]["voxel_size"] == 0.6 and library["data"]["min_range"] == 5.0


@needs("kiss-slam")
def test_kiss_slam_defaults_are_its_own():
    from kiss_slam.config import load_config

    from kittiodom.estimators.kissslam import KissSLAMSettings, kiss_slam_config

    ours = kiss_slam_config(KissSLAMSettings()).model_dump()
    theirs = load_config(None).model_dump()
    theirs["odometry"]["preprocessing"]["deskew"] = False  # as kiss-icp's KITTI loader (no per-point times)
    assert ours == theirs


@needs("kiss-slam")
def test_kiss_slam_final_poses_replace_its_odometry(drive, monkeypatch):
    """The runner calls finish() once after the last frame; its poses, covering every frame from the
    identity, are the trajectory; without a closure they stay the odometry's (frame to frame)."""
    from kittiodom.estimators.kissslam import KissSLAMEstimator
    from kittiodom.estimators.runner import run_sequence
    from kittiodom.labels import lidar_to_camera

    calls, original = [], KissSLAMEstimator.finish
    monkeypatch.setattr(KissSLAMEstimator, "finish", lambda self: calls.append(original(self)) or calls[-1])
    seq = KittiOdometry(drive)["00"]
    est = create("kiss-slam", {"max_num_threads": "1"})
    result = run_sequence(est, seq, seq.scan_frames[:15], show_progress=False)
    (Q,) = calls
    assert Q.shape == (15, 4, 4) and np.allclose(Q[0], np.eye(4))
    assert np.abs(lidar_to_camera(Q, seq.Tr) - result.trajectory.poses).max() < 1e-6
    odometry = run_sequence(create("kiss-icp", {"max_num_threads": "1"}), seq, seq.scan_frames[:15],
                            show_progress=False).trajectory.poses
    assert np.abs(odometry - result.trajectory.poses)[:, :3, 3].max() < 0.05  # no closure on 15 frames
    assert est.finish() is None  # the pipeline is gone: a new sequence starts afresh


@needs("small-gicp")
def test_small_gicp_is_deterministic(drive):
    from kittiodom.estimators.runner import run_sequence

    seq = KittiOdometry(drive)["00"]
    a, b = (run_sequence(create("small-gicp"), seq, seq.scan_frames[:6], show_progress=False).trajectory.poses
            for _ in range(2))
    assert np.array_equal(a, b)


def test_no_system_is_imported_to_build_the_command_line_or_find_estimators():
    import subprocess
    import sys

    code = ("import sys; from kittiodom.app.cli import build_parser; from kittiodom.estimators import registry; "
            "build_parser(); registry.available(); registry.not_installed(); "
            "print([m for m in ('genz_icp', 'small_gicp', 'kiss_slam', 'map_closures') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@needs("kiss-slam")
def test_kiss_slam_revised_poses_reach_the_trajectory(drive, monkeypatch):
    """What finish() returns after the last frame is the run's trajectory (loop closures move past frames)."""
    from kittiodom.estimators.kissslam import KissSLAMEstimator
    from kittiodom.estimators.runner import run_sequence
    from kittiodom.labels import lidar_to_camera

    revised, original = {}, KissSLAMEstimator.finish

    def finish(self):
        Q = original(self)
        Q[5:, 1, 3] += 1.0  # as if a closure had moved frames 5.. one metre to the left
        revised["Q"] = Q
        return Q

    monkeypatch.setattr(KissSLAMEstimator, "finish", finish)
    seq = KittiOdometry(drive)["00"]
    result = run_sequence(create("kiss-slam"), seq, seq.scan_frames[:10], show_progress=False)
    assert np.allclose(result.trajectory.poses, lidar_to_camera(revised["Q"], seq.Tr))


@needs("genz-icp")
@pytest.mark.parametrize("frame", [94, 198])
def test_genz_icp_two_steps_on_real_kitti_pairs(frame):
    """A sequence pipeline registers a real pair as the first two frames of a sequence (within 3 cm / 0.1°)."""
    from kittiodom.estimators.base import Frame

    seq = KittiOdometry(KITTI)["00"]
    est = create("genz-icp")
    assert est.step(Frame(frame, seq.scan(frame))) is None
    t_err, r_err = errors(est.step(Frame(frame + 1, seq.scan(frame + 1))).transformation, seq.labels("velodyne")[frame])
    assert t_err <= 0.03 and r_err <= 0.1, f"{frame}: {t_err * 100:.2f} cm, {r_err:.3f} deg"
