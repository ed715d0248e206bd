"""``kittiodom register``: two scans in, T out (text or JSON), clear errors on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from kittiodom.app.cli import main
from kittiodom.dataset import KittiOdometry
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


@pytest.mark.parametrize("estimator", ["icp", "kiss-icp"])
def test_register_kitti_bins_prints_T(estimator, T_94_95, capsys):
    code, out, _ = run_cli(["--estimator", estimator, str(VELO / "000094.bin"), str(VELO / "000095.bin")], capsys)
    assert code == 0
    T = np.array([[float(v) for v in line.split()] for line in out.strip().splitlines()])
    assert T.shape == (4, 4)
    t_err, r_err = errors(T, T_94_95)
    assert t_err <= 0.05 and r_err <= 0.2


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
    assert code == 2 and "cannot register" in err
    code, _, err = run_cli(["--estimator", "ndt", src, tgt], capsys)
    assert code == 2 and "unknown estimator 'ndt'" in err and "kiss-icp" in err


def test_register_kiss_icp_with_kitti_precision_init(tmp_path, T_94_95, capsys):
    """A guess written with KITTI's 9 decimals is not orthonormal to machine precision; kiss-icp (Sophus)
    would abort the process on it, so the estimator must project it onto a rotation first."""
    init = tmp_path / "gt.txt"
    init.write_text(" ".join(f"{v:.6e}" for v in T_94_95[:3].ravel()) + "\n")
    code, out, _ = run_cli(["--estimator", "kiss-icp", "--init", str(init), "--json",
                            str(VELO / "000094.bin"), str(VELO / "000095.bin")], capsys)
    assert code == 0
    assert errors(np.array(json.loads(out)["T"]), T_94_95)[0] <= 0.05
