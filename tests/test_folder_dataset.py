"""``--dataset folder:PATH``: a folder of .bin / .pcd / .ply scans as a sequence, with ground truth
in KITTI or TUM format, for ``evaluate`` and ``prepare``; on the real KITTI scans in tests/data it
must give what the KITTI layout gives."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import KITTI

from kittiodom import kitti, tum
from kittiodom.app.cli import main
from kittiodom.dataset import KittiOdometry
from kittiodom.errors import InputError
from kittiodom.folder_dataset import FolderDataset, open_dataset, read_points
from kittiodom.shards import ShardDataset

VELODYNE = KITTI / "sequences" / "00" / "velodyne"
CALIB = KITTI / "sequences" / "00" / "calib.txt"


@pytest.fixture(autouse=True)
def _quiet(monkeypatch):
    monkeypatch.setenv("KITTIODOM_NO_PROGRESS", "1")


def write_cloud(path: Path, points: np.ndarray) -> None:
    """A binary PCD / PLY with float32 positions and intensity (Open3D's tensor point cloud)."""
    import open3d as o3d

    cloud = o3d.t.geometry.PointCloud()
    cloud.point.positions = o3d.core.Tensor(np.ascontiguousarray(points[:, :3]))
    cloud.point.intensity = o3d.core.Tensor(np.ascontiguousarray(points[:, 3:4]))
    assert o3d.t.io.write_point_cloud(str(path), cloud, write_ascii=False)


def make_folder(folder: Path, frames=(94, 95), suffix=".bin", names=None, gt="kitti", calib=True) -> Path:
    """The real scans of ``frames`` of KITTI 00 as a scan folder, with their ground truth."""
    folder.mkdir(parents=True)
    names = names or [f"{f:06d}" for f in frames]
    for f, name in zip(frames, names, strict=True):
        src = VELODYNE / f"{f:06d}.bin"
        if suffix == ".bin":
            shutil.copy(src, folder / f"{name}.bin")
        else:
            write_cloud(folder / f"{name}{suffix}", kitti.read_scan(src))
    if calib:
        shutil.copy(CALIB, folder / "calib.txt")
    poses = kitti.read_poses(KITTI / "poses" / "00.txt").poses[list(frames)]
    if gt == "kitti":
        kitti.write_poses(folder / "poses.txt", poses)
    elif gt == "tum":
        tum.write_tum(folder / "poses.tum", 0.1 * np.array(frames), poses)
    return folder


def _evaluate(dataset: str, out: Path, *extra: str) -> int:
    return main(["evaluate", "--estimator", "icp", "--dataset", dataset, "--out", str(out), "--no-plots",
                 "--quiet", *extra])


@pytest.fixture(scope="module")
def kitti_run(tmp_path_factory) -> Path:
    """ICP on frames 94-95 of the KITTI layout."""
    out = tmp_path_factory.mktemp("kitti") / "out"
    assert _evaluate(str(KITTI), out, "--sequences", "00", "--frames", "94:96") == 0
    return out


@pytest.mark.parametrize("suffix", [".bin", ".pcd", ".ply"])
def test_folder_gives_the_kitti_layout_trajectory(tmp_path, kitti_run, suffix):
    folder = make_folder(tmp_path / "scans", suffix=suffix)
    out = tmp_path / "out"
    assert _evaluate(f"folder:{folder}", out, "--save-format", "kitti", "tum") == 0
    ours = kitti.read_poses(out / "00.txt")
    ref = kitti.read_poses(kitti_run / "00.txt")
    np.testing.assert_array_equal(ours.frames, [94, 95])  # the frame numbers of the scans' names
    np.testing.assert_array_equal(ours.poses, ref.poses)  # the same points give the same ICP result, bit for bit
    m, r = (json.loads((o / "metrics.json").read_text())["sequences"]["00"] for o in (out, kitti_run))
    for key in ("rte_m", "rre_deg", "ate_m"):
        assert m[key] == r[key], key
    np.testing.assert_allclose(tum.read_tum(out / "00.tum").times, [9.4, 9.5])  # no times.txt: 0.1 s a frame
    run = json.loads((out / "run.json").read_text())
    assert run["dataset"]["sequences"]["00"]["frames"] == 2
    assert run["dataset"]["root"] == f"folder:{folder.resolve()}"


def test_pcd_and_ply_keep_every_float(tmp_path):
    points = kitti.read_scan(VELODYNE / "000094.bin")
    for suffix in (".pcd", ".ply"):
        write_cloud(tmp_path / f"a{suffix}", points)
        np.testing.assert_array_equal(read_points(tmp_path / f"a{suffix}"), points)


def test_real_ply_of_another_sensor(tmp_path):
    """The small_gicp PLY (intensity stored as ``scalar_intensity``) reads with its intensities."""
    points = read_points(Path(__file__).parent / "data" / "pairs" / "small_gicp" / "source.ply")
    assert points.shape == (69792, 4) and points.dtype == np.float32
    assert np.ptp(points[:, 3]) > 0


def test_tum_ground_truth_and_timestamp_names(tmp_path):
    """Scans named by their timestamps, sorted by time (not by name), TUM ground truth matched by time."""
    folder = make_folder(tmp_path / "s", frames=(94, 95, 198, 199), names=["9.4", "9.5", "19.8", "19.9"],
                         suffix=".pcd", gt="tum")
    (folder / "dataset.json").write_text(json.dumps({"sort": "timestamp"}))
    seq = FolderDataset(folder).sequence("00")
    assert [p.name for p in seq.scan_files] == ["9.4.pcd", "9.5.pcd", "19.8.pcd", "19.9.pcd"]
    np.testing.assert_array_equal(seq.times, [9.4, 9.5, 19.8, 19.9])
    gt = kitti.read_poses(KITTI / "poses" / "00.txt").poses[[94, 95, 198, 199]]
    np.testing.assert_allclose(seq.ground_truth.poses, gt, atol=2e-6)  # TUM: rotations made orthonormal
    (folder / "dataset.json").write_text(json.dumps({}))
    by_name = FolderDataset(folder).sequence("00")
    assert [p.name for p in by_name.scan_files] == ["19.8.pcd", "19.9.pcd", "9.4.pcd", "9.5.pcd"]


def test_sparse_tum_ground_truth_is_refused(tmp_path, capsys):
    folder = make_folder(tmp_path / "s", frames=(94, 95, 198), gt=None)
    kitti.write_times(folder / "times.txt", [9.4, 9.5, 19.8])
    poses = kitti.read_poses(KITTI / "poses" / "00.txt").poses
    tum.write_tum(folder / "groundtruth.txt", [9.4, 9.5], poses[[94, 95]])
    assert _evaluate(f"folder:{folder}", tmp_path / "out") == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"error: {folder / 'groundtruth.txt'}: no ground-truth pose within 0.01 s of 1 of 3 scans "
                   "(first: 000198.bin)")


def test_folder_without_ground_truth_or_calib(tmp_path):
    folder = make_folder(tmp_path / "s", gt=None, calib=False)
    out = tmp_path / "out"
    assert _evaluate(f"folder:{folder}", out) == 0
    m = json.loads((out / "metrics.json").read_text())["sequences"]["00"]
    assert m["ground_truth"] is False and m["frames"] == 2
    # without calib.txt the poses are the scanner's: T_{0,1} is ICP's motion of the scans themselves
    T = kitti.read_poses(out / "00.txt").poses[1]
    assert T[0, 3] == pytest.approx(0.47, abs=0.02)


@pytest.mark.parametrize("case, message", [
    ("empty", "no scans (.bin, .pcd, .ply) in the folder"),
    ("count", "ground truth has 3 poses for 2 scans"),
    ("manifest", "unknown key 'sorting'"),
    ("sequence", "sequence 05 not found: the folder is sequence 00"),
])
def test_bad_folders_fail_in_one_line(tmp_path, capsys, case, message):
    folder = tmp_path / "s"
    extra: tuple[str, ...] = ()
    if case == "empty":
        folder.mkdir()
    else:
        make_folder(folder)
    if case == "count":
        kitti.write_poses(folder / "poses.txt", kitti.read_poses(KITTI / "poses" / "00.txt").poses[:3])
    if case == "manifest":
        (folder / "dataset.json").write_text('{"sorting": "name"}')
    if case == "sequence":
        extra = ("--sequences", "05")
    out = tmp_path / "out"
    assert _evaluate(f"folder:{folder}", out, *extra) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and message in err, err
    assert not out.exists()


def test_open_dataset_dispatch(tmp_path):
    assert type(open_dataset(KITTI)).__name__ == "KittiOdometry"
    with pytest.raises(InputError, match="dataset folder not found"):
        open_dataset(f"folder:{tmp_path / 'nowhere'}")


def test_prepare_a_pcd_folder(tmp_path):
    """``prepare`` on a folder of PCD scans: the pair's label is the KITTI one of frames 94 → 95."""
    folder = make_folder(tmp_path / "s", suffix=".pcd")
    out = tmp_path / "shards"
    assert main(["prepare", "--dataset", f"folder:{folder}", "--out", str(out), "--sampling", "4k2k"]) == 0
    ds = ShardDataset(out)
    assert len(ds) == 1
    pair = ds.pair(0)
    assert (pair.sequence, pair.source_frame, pair.target_frame) == ("00", 94, 95)
    np.testing.assert_allclose(pair.T, KittiOdometry(KITTI)["00"].labels("velodyne")[94], atol=1e-9)
    assert pair.source_nonground.shape == (4000, 3)
    assert ds.manifest["dataset"] == f"folder:{folder.resolve()}"


def test_sequences_required_for_kitti_roots_and_format_for_files_only(tmp_path, capsys):
    out = tmp_path / "out"
    assert _evaluate(str(KITTI), out) == 2
    assert capsys.readouterr().err.strip() == "error: --sequences is required for a KITTI_ROOT dataset"
    assert _evaluate(str(KITTI), out, "--sequences", "00", "--format", "tum") == 2
    assert capsys.readouterr().err.strip() == "error: --format and --max-time-diff apply to file:DIR estimators only"
    assert not out.exists()


def test_a_scan_folder_is_drawn_in_the_scanners_frame(tmp_path, monkeypatch):
    """A 27 m circle driven in the scanner's x–y plane (a folder without calib.txt, no ground truth)
    is drawn as a circle in x–y, titled with its frame, with no ground-truth line — by evaluate's
    plot and by the report's."""
    from kittiodom.eval import style

    folder = tmp_path / "scans"
    folder.mkdir()
    cloud = np.random.default_rng(0).uniform(-10, 10, (200, 4)).astype(np.float32)
    for i in range(90):
        kitti.write_scan(folder / f"{i:06d}.bin", cloud)
    figures, save = {}, style.save_figure

    def keep(fig, path, *args, **kwargs):
        figures[f"{Path(path).parent.parent.name}/{Path(path).name}"] = fig
        save(fig, path, *args, **kwargs)

    monkeypatch.setattr(style, "save_figure", keep)
    out = tmp_path / "out"
    assert main(["evaluate", "--estimator", "constant-velocity", "--param", "yaw_rate=4", "--dataset",
                 f"folder:{folder}", "--out", str(out), "--quiet"]) == 0
    assert main(["report", str(out), "--out", str(tmp_path / "report")]) == 0
    drawn = [name for name in figures if name.endswith("00_trajectory.png")]
    assert len(drawn) == 2  # evaluate's plot and the report's
    for name in drawn:
        ax = figures[name].axes[0]
        assert "scanner frame" in ax.get_title() and ax.get_ylabel().startswith("y")
        labels = [line.get_label() for line in ax.get_lines()]
        assert "ground truth" not in labels
        (circle,) = [line for line in ax.get_lines() if line.get_label().startswith("constant-velocity")]
        x, y = circle.get_xdata(), circle.get_ydata()
        assert np.ptp(x) > 25 and np.ptp(y) > 25  # a circle, not the flat line of a side view
