"""``kittiodom prepare`` end to end: dry run on the real poses, shards from the real scans, bad input."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from kittiodom import kitti
from kittiodom.app.cli import main
from kittiodom.dataset import KittiOdometry
from kittiodom.labels import frame_to_frame, lidar_to_camera
from kittiodom.shards import ShardDataset
from kittiodom.trajectory import Trajectory

DATA = Path(__file__).parent / "data" / "kitti"
FRAMES = (94, 95, 198, 199)


@pytest.fixture(autouse=True)
def _quiet(monkeypatch):
    monkeypatch.setenv("KITTIODOM_NO_PROGRESS", "1")


def make_root(root: Path, frames=FRAMES, scans=None) -> Path:
    """A KITTI root holding only ``frames`` of sequence 00: 13-column poses and the real scans.

    ``scans`` maps a frame to the real frame whose scan it gets (default: itself).
    """
    (root / "poses").mkdir(parents=True)
    velodyne = root / "sequences" / "00" / "velodyne"
    velodyne.mkdir(parents=True)
    shutil.copy(DATA / "sequences" / "00" / "calib.txt", root / "sequences" / "00" / "calib.txt")
    gt = kitti.read_poses(DATA / "poses" / "00.txt")
    frames = np.array(frames)
    kitti.write_poses(root / "poses" / "00.txt", Trajectory(gt.poses[frames], frames), with_index=True)
    for f in frames:
        src = (scans or {}).get(int(f), int(f))
        shutil.copy(DATA / "sequences" / "00" / "velodyne" / f"{src:06d}.bin", velodyne / f"{int(f):06d}.bin")
    return root


@pytest.fixture
def root(tmp_path) -> Path:
    return make_root(tmp_path / "kitti")


def prepare(*args: str) -> int:
    return main(["prepare", *args])


def test_dry_run_on_real_poses(tmp_path, capsys):
    out = tmp_path / "dry"
    assert prepare("--dataset", str(DATA), "--sequences", "00-08", "--out", str(out), "--dry-run", "--augment") == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["dry_run"] and m["counts"]["pairs"] == 20400 + m["counts"]["identity_pairs"]
    assert m["counts"]["consecutive_pairs"] == 20400 == m["label_stats"]["pairs"]
    aug = m["augmentation"]
    assert set(aug) == {"rotation", "translation", "both", "identity"}
    for key, paper in {"rotation": 10000, "translation": 6000, "both": 2000, "identity": 2000}.items():
        assert paper / 2.5 < aug[key] < paper * 2.5, (key, aug[key])
    assert not (out / "index.h5").exists() and not (out / "frames").exists()
    # label statistics over the 6-vectors: forward motion is -x in T_{i,i+1} (inverse of ego-motion)
    assert m["label_stats"]["mean"][3] == pytest.approx(-0.958, abs=0.01)
    assert all(s > 0 for s in m["label_stats"]["std"])
    assert m["sequences"]["00"]["sources"]["poses"]["size"] == (DATA / "poses" / "00.txt").stat().st_size
    printed = capsys.readouterr().out
    assert "20400 pairs" in printed and "~10000" in printed and "~6000" in printed


def test_dry_run_every_sequence_and_no_augment(tmp_path):
    out = tmp_path / "dry"
    assert prepare("--dataset", str(DATA), "--sequences", "00-10", "--out", str(out), "--dry-run") == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["counts"]["frames"] == 23201 and m["counts"]["pairs"] == 23190
    assert m["augmentation"] == {"rotation": 0, "translation": 0, "both": 0, "identity": 0}
    assert m["counts"]["epoch_pairs"] == 23190
    # statistics over the training sequences only
    assert m["label_stats"]["pairs"] == 20400


def test_prepare_real_scans_and_read_back(root, tmp_path):
    out = tmp_path / "shards"
    assert prepare("--dataset", str(root), "--sequences", "00", "--out", str(out), "--sampling", "8k4k") == 0
    ds = ShardDataset(out)
    assert len(ds) == 2 and ds.has_labels and ds.sampling == {"name": "8k4k", "nonground": 8000, "ground": 4000,
                                                               "split": True}
    assert ds.repeats.tolist() == [1, 1]
    full = KittiOdometry(DATA)["00"]
    expected = full.labels("velodyne")
    pairs = list(ds)
    assert [(p.sequence, p.source_frame, p.target_frame) for p in pairs] == [("00", 94, 95), ("00", 198, 199)]
    for p in pairs:
        assert p.source_nonground.shape == (8000, 3) and p.target_ground.shape == (4000, 3)
        assert p.source_nonground.dtype == np.float32
        np.testing.assert_allclose(p.T, expected[p.source_frame], atol=1e-12)
        # camera-frame label derivable with the stored Tr
        Tr = np.array(ds.manifest["sequences"]["00"]["Tr"])
        np.testing.assert_allclose(lidar_to_camera(p.T, Tr), frame_to_frame(full.poses)[p.source_frame], atol=1e-12)
    # T_{94,95} moves source points into the target frame: about 0.47 m backwards along x
    assert pairs[0].T[0, 3] == pytest.approx(-0.474, abs=0.01)
    assert ds.pair(-1).source_frame == 198
    with pytest.raises(IndexError):
        ds.pair(2)
    # the frame 95 points of pair 0 (target) are those stored once for frame 95
    m = ds.manifest
    assert m["counts"]["frames"] == 4 and m["counts"]["repeated_frames"] == 0
    assert m["storage"]["compression"] is None and len(m["shards"]) == 1
    assert m["sequences"]["00"]["sources"]["scans"]["count"] == 4


def test_augment_identity_and_repeats(root, tmp_path):
    out = tmp_path / "aug"
    assert prepare("--dataset", str(root), "--sequences", "00", "--out", str(out), "--sampling", "2k1k",
                   "--augment", "--identity-probability", "1", "--a", "0.5") == 0
    ds = ShardDataset(out)
    assert len(ds) == 4  # 2 pairs + 2 identity pairs
    ident = [ds.pair(i) for i in range(len(ds)) if ds.pair(i).identity]
    assert len(ident) == 2
    for p in ident:
        assert p.source_frame == p.target_frame and np.array_equal(p.T, np.eye(4))
        assert np.array_equal(p.source_nonground, p.target_nonground)
    aug = ds.manifest["augmentation"]
    assert aug["identity"] == 2
    assert ds.repeats.sum() == 4 + aug["rotation"] + aug["translation"] + aug["both"]
    assert len(ds.epoch_indices()) == ds.repeats.sum()


def test_workers_give_the_same_shards(root, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert prepare("--dataset", str(root), "--sequences", "00", "--out", str(a), "--sampling", "2k1k") == 0
    assert prepare("--dataset", str(root), "--sequences", "00", "--out", str(b), "--sampling", "2k1k",
                   "--workers", "2") == 0
    da, db = ShardDataset(a), ShardDataset(b)
    for pa, pb in zip(da, db, strict=True):
        assert np.array_equal(pa.source_nonground, pb.source_nonground)
        assert np.array_equal(pa.target_ground, pb.target_ground)


def test_resume_reuses_complete_shards_and_redoes_changed_ones(root, tmp_path, capsys):
    out = tmp_path / "shards"
    args = ["--dataset", str(root), "--sequences", "00", "--out", str(out), "--sampling", "2k1k",
            "--max-shard-mb", "0.01"]  # one frame per shard
    assert prepare(*args) == 0
    shards = sorted((out / "frames").glob("*.h5"))
    assert len(shards) == 4
    before = {p.name: p.stat().st_mtime_ns for p in shards}
    capsys.readouterr()
    assert prepare(*args) == 0
    assert "4 frames already prepared, 0 to go" in capsys.readouterr().err
    assert {p.name: p.stat().st_mtime_ns for p in shards} == before
    # a scan that changed is sampled again
    scan = root / "sequences" / "00" / "velodyne" / "000198.bin"
    os.utime(scan, ns=(scan.stat().st_atime_ns, scan.stat().st_mtime_ns + 10**9))
    assert prepare(*args) == 0
    after = {p.name: p.stat().st_mtime_ns for p in shards}
    assert [n for n in before if after[n] != before[n]] == ["00_000198.h5"]


def test_interrupted_run_resumes(root, tmp_path, capsys):
    out = tmp_path / "shards"
    scan = root / "sequences" / "00" / "velodyne" / "000199.bin"
    good = scan.read_bytes()
    far = np.array([[500.0, 0.0, 0.0, 0.0]], np.float32)
    kitti.write_scan(scan, far)  # valid file, but no point inside the crop: fails while sampling
    args = ["--dataset", str(root), "--sequences", "00", "--out", str(out), "--sampling", "2k1k",
            "--max-shard-mb", "0.01"]
    assert prepare(*args) == 2
    err = capsys.readouterr().err
    assert "000199.bin" in err and "crop" in err
    assert not (out / "manifest.json").exists()
    assert len(list((out / "frames").glob("*.h5"))) == 3 and not list((out / "frames").glob(".*tmp*"))
    scan.write_bytes(good)
    assert prepare(*args) == 0
    assert "3 frames already prepared, 1 to go" in capsys.readouterr().err
    assert len(ShardDataset(out)) == 2


def test_corrupt_scan(root, tmp_path, capsys):
    scan = root / "sequences" / "00" / "velodyne" / "000095.bin"
    scan.write_bytes(scan.read_bytes()[:-5])
    out = tmp_path / "shards"
    assert prepare("--dataset", str(root), "--sequences", "00", "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert "000095.bin" in err and "multiple of 16" in err
    assert not (out / "manifest.json").exists() and not (out / "frames").exists()
    # --skip-bad: frame skipped, its pairs dropped, listed in the manifest
    assert prepare("--dataset", str(root), "--sequences", "00", "--out", str(out), "--skip-bad",
                   "--sampling", "2k1k") == 0
    ds = ShardDataset(out)
    assert [(p.source_frame, p.target_frame) for p in ds] == [(198, 199)]
    skipped = ds.manifest["skipped"]
    assert len(skipped) == 1 and skipped[0]["frame"] == 95 and skipped[0]["file"].endswith("000095.bin")
    assert ds.manifest["counts"]["frames"] == 3


def test_missing_scan(root, tmp_path, capsys):
    (root / "sequences" / "00" / "velodyne" / "000198.bin").unlink()
    out = tmp_path / "shards"
    assert prepare("--dataset", str(root), "--sequences", "00", "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert "000198.bin" in err and "missing" in err
    assert prepare("--dataset", str(root), "--sequences", "00", "--out", str(out), "--skip-bad",
                   "--sampling", "2k1k") == 0
    ds = ShardDataset(out)
    assert [(p.source_frame, p.target_frame) for p in ds] == [(94, 95)]
    assert ds.manifest["skipped"][0]["reason"].startswith("scan missing")


def test_poses_and_scans_of_different_counts(root, tmp_path, capsys):
    shutil.copy(root / "sequences" / "00" / "velodyne" / "000199.bin", root / "sequences" / "00" / "velodyne"
                / "000200.bin")
    out = tmp_path / "shards"
    assert prepare("--dataset", str(root), "--sequences", "00", "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert "poses/00.txt" in err and "different counts" in err and "4 poses, 5 scans" in err


def test_unknown_sampling(root, tmp_path, capsys):
    assert prepare("--dataset", str(root), "--sequences", "00", "--out", str(tmp_path / "o"),
                   "--sampling", "9q") == 2
    assert "unknown sampling '9q'" in capsys.readouterr().err


def test_sequence_without_poses_prepares_frames_only(tmp_path):
    root = tmp_path / "kitti"
    velodyne = root / "sequences" / "11" / "velodyne"
    velodyne.mkdir(parents=True)
    shutil.copy(DATA / "sequences" / "00" / "calib.txt", root / "sequences" / "11" / "calib.txt")
    for i, f in enumerate((94, 95, 198)):
        shutil.copy(DATA / "sequences" / "00" / "velodyne" / f"{f:06d}.bin", velodyne / f"{i:06d}.bin")
    out = tmp_path / "shards"
    assert main(["prepare", "--dataset", str(root), "--sequences", "11", "--out", str(out), "--sampling", "4k2k",
                 "--augment"]) == 0
    ds = ShardDataset(out)
    assert not ds.has_labels and len(ds) == 2
    assert ds.manifest["counts"]["frames"] == 3 and ds.manifest["counts"]["labelled_pairs"] == 0
    assert ds.manifest["augmentation"]["identity"] == 0
    p = ds.pair(0)
    assert not p.has_label and np.isnan(p.T).all() and p.source_ground.shape == (2000, 3)


def test_simulated_sequence_to_torch(tmp_path):
    pytest.importorskip("torch", reason="the PyTorch adapter needs torch (optional 'deep' extra)")
    from kittiodom.estimators.deep.torch_pairs import TorchPairs
    from kittiodom.sim import SimConfig, simulate

    sim = tmp_path / "sim"
    simulate(sim, SimConfig(sequence_id="00", frames=(0, 6), seed=0), progress=False)
    out = tmp_path / "shards"
    assert main(["prepare", "--dataset", str(sim), "--sequences", "00", "--out", str(out), "--sampling", "4k2k",
                 "--augment", "--workers", "1"]) == 0
    ds = ShardDataset(out)
    n_id = ds.manifest["counts"]["identity_pairs"]
    assert len(ds) == 5 + n_id and ds.has_labels
    sim_poses = kitti.read_poses(sim / "poses" / "00.txt").poses
    Tr = kitti.read_tr(sim / "sequences" / "00" / "calib.txt")
    np.testing.assert_allclose(lidar_to_camera(ds.pair(2).T, Tr), frame_to_frame(sim_poses)[2], atol=1e-9)
    torch_ds = TorchPairs(ds, expand_repeats=True)
    assert len(torch_ds) == ds.repeats.sum()
    item = torch_ds[len(torch_ds) - 1]
    assert item["source_nonground"].shape == (4000, 3) and item["target_ground"].shape == (2000, 3)
    assert str(item["source_nonground"].dtype) == "torch.float32" and item["T"].shape == (4, 4)
    assert TorchPairs(ds, expand_repeats=False)[0]["index"] == 0


def test_frames_skipped_earlier_are_not_silently_reused(root, tmp_path, capsys):
    out = tmp_path / "shards"
    kitti.write_scan(root / "sequences" / "00" / "velodyne" / "000094.bin", np.array([[0, 90, 0, 0]], np.float32))
    args = ["--dataset", str(root), "--sequences", "00", "--out", str(out), "--sampling", "2k1k"]
    assert prepare(*args, "--skip-bad") == 0
    ds = ShardDataset(out)
    assert [(p.source_frame, p.target_frame) for p in ds] == [(198, 199)]
    assert ds.manifest["skipped"][0]["frame"] == 94 and "crop" in ds.manifest["skipped"][0]["reason"]
    # without --skip-bad the same input is an error again, not a silent reuse of the skipping shard
    assert prepare(*args) == 2
    assert "000094.bin" in capsys.readouterr().err


def test_foreign_folder_is_refused_and_left_as_it_was(root, tmp_path, capsys):
    """``--out`` holding files prepare did not write: exit 2, nothing deleted or replaced."""
    args = ["--dataset", str(root), "--sequences", "00", "--sampling", "2k1k"]
    for name, files in {
        "other_h5": {"frames/my_other_data.h5": b"not a shard", "notes.txt": b"mine"},
        "other_manifest": {"manifest.json": b'{"format": "someone-else/1"}'},
        "only_frames": {"frames/my_other_data.h5": b"not a shard"},
    }.items():
        out = tmp_path / name
        for rel, data in files.items():
            (out / rel).parent.mkdir(parents=True, exist_ok=True)
            (out / rel).write_bytes(data)
        for extra in ([], ["--dry-run"]):
            assert prepare(*args, "--out", str(out), *extra) == 2
            err = capsys.readouterr().err
            assert err.startswith("error: ") and "not a kittiodom prepare output" in err, err
        assert {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*") if p.is_file()} == files


def test_an_unmarked_folder_is_refused_and_a_marked_one_resumes(root, tmp_path, capsys):
    """A shards folder without the ownership marker (another program's, or written before outputs
    were marked) is refused in one line; a marked one resumes with its frame shards."""
    from kittiodom.atomic import OUTPUT_MARKER, output_kind

    out = tmp_path / "shards"
    args = ["--dataset", str(root), "--sequences", "00", "--out", str(out), "--sampling", "2k1k",
            "--max-shard-mb", "0.01"]
    assert prepare(*args) == 0
    assert output_kind(out) == "prepare"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["provenance"]["kind"] == "kittiodom-shards" and "kittiodom_version" not in manifest
    marker = (out / OUTPUT_MARKER).read_bytes()
    (out / OUTPUT_MARKER).unlink()
    capsys.readouterr()
    assert prepare(*args) == 2
    assert "not a kittiodom prepare output" in capsys.readouterr().err
    (out / OUTPUT_MARKER).write_bytes(marker)
    (out / "manifest.json").unlink()  # interrupted before the manifest: frames/ and index.h5 only
    assert prepare(*args) == 0
    assert "4 frames already prepared, 0 to go" in capsys.readouterr().err
    assert len(ShardDataset(out)) == 2
    # a file of someone else's put into frames/ is never deleted (stale shards are)
    (out / "frames" / "my_other_data.h5").write_bytes(b"mine")
    assert prepare(*args[:-2]) == 0  # other shard size: every old shard is stale
    assert (out / "frames" / "my_other_data.h5").read_bytes() == b"mine"
    assert sorted(p.name for p in (out / "frames").glob("*.h5")) == ["00_000094.h5", "my_other_data.h5"]  # one shard
