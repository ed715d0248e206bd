"""``kittiodom register``: two scans in, T out (text or JSON), clear errors on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from kittiodom.app.cli import main
from kittiodom.dataset import KittiOdometry
from kittiodom.estimators.base import Estimator
from kittiodom.transforms import inverse, rotation_angle, translation_norm

DATA = Path(__file__).parent / "data"
VELO = DATA / "kitti" / "sequences" / "00" / "velodyne"
SMALL_GICP = DATA / "pairs" / "small_gicp"


def errors(T, T_gt):
    E = inverse(T_gt) @ T
    return float(translation_norm(E)), float(np.degrees(rotation_angle(E)))


@pytest.fixture(scope="module")
def T_94_95():
    return KittiOdometry(DATA / "kitti")["00"].labels("velodyne")[94]


def run_cli(args, capsys):
    code = main(["register", *args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize("estimator", ["icp", "constant-velocity"])
def test_register_kitti_bins_prints_T(estimator, T_94_95, capsys):
    code, out, _ = run_cli(["--estimator", estimator, str(VELO / "000094.bin"), str(VELO / "000095.bin")], capsys)
    assert code == 0
    T = np.array([[float(v) for v in line.split()] for line in out.strip().splitlines()])
    assert T.shape == (4, 4)
    t_err, r_err = errors(T, T_94_95)
    if estimator == "icp":
        assert t_err <= 0.05 and r_err <= 0.2
    else:  # the floor: about KITTI's mean forward motion
        assert T[0, 3] == pytest.approx(-0.958) and t_err < 0.6


def test_register_json(T_94_95, capsys):
    code, out, _ = run_cli(["--json", "--param", "voxel_size=0.4", str(VELO / "000094.bin"), str(VELO / "000095.bin")],
                           capsys)
    assert code == 0
    result = json.loads(out)
    T = np.array(result["T"])
    assert result["estimator"] == "icp" and result["params"]["voxel_size"] == 0.4
    assert np.allclose(result["translation"], T[:3, 3])
    assert result["rotation_deg"] == pytest.approx(np.degrees(rotation_angle(T_94_95)), abs=0.2)
    assert result["translation_norm_m"] == pytest.approx(translation_norm(T_94_95), abs=0.05)
    assert 0.9 < result["fitness"] <= 1.0 and result["inlier_rmse"] > 0 and result["seconds"] > 0
    assert 0 < result["registration_seconds"] <= result["seconds"]
    assert result["info"]["correspondences"] > 1000


def test_register_json_without_fitness(capsys):
    """A method without fitness or RMSE prints neither key."""
    code, out, _ = run_cli(["--json", "--estimator", "identity", str(VELO / "000094.bin"), str(VELO / "000095.bin")],
                           capsys)
    assert code == 0
    result = json.loads(out)
    assert result["T"] == np.eye(4).tolist()
    assert "fitness" not in result and "inlier_rmse" not in result and "info" not in result


def test_register_params_file(tmp_path, capsys):
    params = tmp_path / "icp.toml"
    params.write_text('voxel_size = 0.5\nmethod = "point-to-point"\n')
    args = ["--json", "--params", str(params), str(VELO / "000094.bin"), str(VELO / "000095.bin")]
    code, out, _ = run_cli(args, capsys)
    assert code == 0
    assert json.loads(out)["params"]["voxel_size"] == 0.5 and json.loads(out)["params"]["method"] == "point-to-point"
    code, out, _ = run_cli(["--param", "voxel_size=0.6", *args], capsys)  # --param overrides the file
    assert code == 0 and json.loads(out)["params"]["voxel_size"] == 0.6
    params.write_text("voxel_size = -1\n")
    code, _, err = run_cli(args, capsys)
    assert code == 2 and "invalid voxel_size=-1: voxel_size must be a finite number >= 0.01, <= 10" in err


def test_register_ply_and_pcd(tmp_path, capsys):
    import open3d as o3d

    T_gt = np.loadtxt(SMALL_GICP / "T_target_source.txt")
    target_pcd = tmp_path / "target.pcd"
    o3d.io.write_point_cloud(str(target_pcd), o3d.io.read_point_cloud(str(SMALL_GICP / "target.ply")))
    for target in (SMALL_GICP / "target.ply", target_pcd):
        code, out, _ = run_cli(["--json", str(SMALL_GICP / "source.ply"), str(target)], capsys)
        assert code == 0
        t_err, r_err = errors(np.array(json.loads(out)["T"]), T_gt)
        assert t_err <= 0.05 and r_err <= 0.5, target


def test_register_with_init_file(tmp_path, T_94_95, capsys):
    """With a tight correspondence distance ICP only converges from a good guess, so --init must be used."""
    args = ["--json", "--param", "max_correspondence_distance=0.3", str(VELO / "000094.bin"), str(VELO / "000095.bin")]
    off = np.eye(4)
    off[1, 3] = 5.0
    bad_init, good_init = tmp_path / "off.txt", tmp_path / "gt.txt"
    np.savetxt(bad_init, off)  # 4x4
    good_init.write_text(" ".join(f"{v:.9f}" for v in T_94_95[:3].ravel()) + "\n")  # KITTI 12-number line
    _, out, _ = run_cli(["--init", str(bad_init), *args], capsys)
    assert errors(np.array(json.loads(out)["T"]), T_94_95)[0] > 0.5
    _, out, _ = run_cli(["--init", str(good_init), *args], capsys)
    assert errors(np.array(json.loads(out)["T"]), T_94_95)[0] <= 0.05


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda d: d.joinpath("x.bin").write_bytes(b"\0" * 20), "multiple of 16"),
        (lambda d: d.joinpath("x.xyz").write_text("1 2 3\n"), "unsupported scan format '.xyz'"),
        (lambda d: d.joinpath("x.ply").write_text("not a ply\n"), "no point"),
        (lambda d: None, "not found"),
    ],
)
def test_register_bad_scan(tmp_path, capsys, make, message):
    make(tmp_path)
    name = next((p.name for p in tmp_path.iterdir()), "missing.bin")
    code, out, err = run_cli([str(VELO / "000094.bin"), str(tmp_path / name)], capsys)
    assert code == 2 and out == ""
    assert name in err and message in err


def test_register_bad_init_and_params(tmp_path, capsys):
    src, tgt = str(VELO / "000094.bin"), str(VELO / "000095.bin")
    init = tmp_path / "init.txt"
    init.write_text("1 0 0 0\n0 2 0 0\n0 0 1 0\n0 0 0 1\n")
    code, _, err = run_cli(["--init", str(init), src, tgt], capsys)
    assert code == 2 and "init.txt" in err and "not a rigid transform" in err
    init.write_text("1 2 3\n")
    code, _, err = run_cli(["--init", str(init), src, tgt], capsys)
    assert code == 2 and "expected 12 or 16 numbers" in err
    code, _, err = run_cli(["--param", "voxel=1", src, tgt], capsys)
    assert code == 2 and "unknown parameter 'voxel'" in err and "voxel_size" in err
    code, _, err = run_cli(["--param", "voxel_size", src, tgt], capsys)
    assert code == 2 and "KEY=VALUE" in err
    code, _, err = run_cli(["--estimator", "file", src, tgt], capsys)
    assert code == 2 and "'file' is a trajectory source" in err and "cannot register" in err
    for value in ("inf", "nan"):
        code, out, err = run_cli(["--param", f"voxel_size={value}", src, tgt], capsys)
        assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
        assert f"invalid voxel_size='{value}': voxel_size must be a finite number >= 0.01, <= 10" in err
    code, _, err = run_cli(["--estimator", "ndt", src, tgt], capsys)
    assert code == 2 and "unknown estimator 'ndt'" in err and "kiss-icp" in err


def test_register_refuses_a_sequence_pipeline(capsys, monkeypatch):
    """A class declaring pairwise = False is refused up front with the reason, without touching the scans."""
    from kittiodom.estimators import registry

    monkeypatch.setitem(registry.BUILTIN, "test-sequence-only", f"{__name__}:_SequenceOnly")
    code, out, err = run_cli(["--estimator", "test-sequence-only", str(VELO / "000094.bin"),
                              str(VELO / "000095.bin")], capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "'test-sequence-only' cannot register two independent scans" in err and "sequence pipeline" in err
    assert "kittiodom evaluate" in err


class _SequenceOnly(Estimator):
    name = "test-sequence-only"
    pairwise = False

    def step(self, frame):
        return None

