"""HDF5 shard schema, size bound, and the numpy reader (kittiodom.shards)."""

from __future__ import annotations

import json
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from kittiodom import kitti
from kittiodom.errors import InputError
from kittiodom.prepare import PrepareRequest, prepare
from kittiodom.shards import ShardDataset, Storage
from kittiodom.trajectory import Trajectory

DATA = Path(__file__).parent / "data" / "kitti"
FRAMES = np.array([94, 95, 198, 199])


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kitti")
    (root / "poses").mkdir()
    velodyne = root / "sequences" / "00" / "velodyne"
    velodyne.mkdir(parents=True)
    shutil.copy(DATA / "sequences" / "00" / "calib.txt", root / "sequences" / "00" / "calib.txt")
    gt = kitti.read_poses(DATA / "poses" / "00.txt")
    kitti.write_poses(root / "poses" / "00.txt", Trajectory(gt.poses[FRAMES], FRAMES))
    for f in FRAMES:
        shutil.copy(DATA / "sequences" / "00" / "velodyne" / f"{f:06d}.bin", velodyne / f"{f:06d}.bin")
    return root


@pytest.fixture(scope="module")
def shards(root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("shards")
    prepare(PrepareRequest(dataset=str(root), out=str(out), sequences=["00"], sampling="4k2k", augment=True,
                           identity_probability=0.5, progress=False))
    return out


def test_schema(shards):
    m = json.loads((shards / "manifest.json").read_text())
    assert m["format"] == "kittiodom-shards/1"
    from kittiodom.sampling import SamplingConfig

    assert SamplingConfig.from_dict(m["sampling"]) == SamplingConfig.parse("4k2k")
    for key in ("sampling", "seed", "rebalancing", "augmentation", "label_stats", "counts", "sequences", "storage",
                "shards", "skipped"):
        assert key in m, key
    with h5py.File(shards / "index.h5", "r") as f:
        assert json.loads(f.attrs["shards"]) == m["shards"]
        pairs, frames = f["pairs"], f["frames"]
        assert pairs["T"].shape[1:] == (4, 4) and pairs["T"].dtype == np.float64
        assert pairs["vector"].shape[1:] == (6,)
        assert pairs["repeats"].dtype == np.int64
        assert len(frames["frame"]) == 4  # each frame stored once, pairs refer to rows
        assert set(pairs["source"][:]) | set(pairs["target"][:]) <= set(range(4))
    with h5py.File(shards / "frames" / m["shards"][0], "r") as f:
        assert f.attrs["format"] == "kittiodom-frames/1"
        assert f["nonground"].shape == (4, 4000, 3) and f["nonground"].dtype == np.float32
        assert f["ground"].shape == (4, 2000, 3)
        assert f["nonground"].chunks == (1, 4000, 3)
        assert f["counts"].shape == (4, 5)
        assert f["frame"][:].tolist() == FRAMES.tolist()


def test_reader(shards):
    ds = ShardDataset(shards)
    n_id = ds.manifest["counts"]["identity_pairs"]
    assert len(ds) == 2 + n_id and len(ds.repeats) == len(ds)
    assert ds.sampling == {"name": "4k2k", "nonground": 4000, "ground": 2000, "split": True}
    assert set(ds.label_stats) >= {"mean", "std"} and len(ds.label_stats["mean"]) == 6
    # reading frame 95 as the target of pair 0 gives the same points as a frame-table read
    p = ds.pair(0)
    row = int(np.flatnonzero(ds.frame_index == 95)[0])
    ng, g = ds.frame(row)
    assert np.array_equal(p.target_nonground, ng) and np.array_equal(p.target_ground, g)
    assert [q.index for q in ds] == list(range(len(ds)))
    # label vector is the 6-vector of T
    from kittiodom.transforms import to_vector

    np.testing.assert_allclose(p.vector, to_vector(p.T), atol=1e-12)
    # picklable (DataLoader workers) and usable after unpickling
    clone = pickle.loads(pickle.dumps(ds))
    assert np.array_equal(clone.pair(1).source_ground, ds.pair(1).source_ground)
    ds.close()


def test_shards_hold_the_sample_an_estimator_draws_on_the_fly(shards):
    """prepare and the ICP estimator both seed a frame's FPS with ``frame_seed(seed, frame)``."""
    from kittiodom.estimators.base import Frame
    from kittiodom.estimators.icp import ICPConfig, ICPEstimator
    from kittiodom.sampling import SamplingConfig, frame_seed, sample_frame

    ds = ShardDataset(shards)
    row = int(np.flatnonzero(ds.frame_index == 198)[0])
    ng, g = ds.frame(row)
    scan = kitti.read_scan(DATA / "sequences" / "00" / "velodyne" / "000198.bin")
    direct = sample_frame(scan, SamplingConfig.parse("4k2k"), frame_seed(ds.manifest["seed"], 198))
    assert np.array_equal(direct.nonground, ng) and np.array_equal(direct.ground, g)
    icp = ICPEstimator(ICPConfig(input="sampled", sampling="4k2k", method="point-to-point"))
    assert icp.step(Frame(index=198, points=scan)) is None
    np.testing.assert_array_equal(np.asarray(icp.previous_input.points), np.concatenate([ng, g]).astype(np.float64))
    # another frame index draws other start points: the seed is per frame
    other = sample_frame(scan, SamplingConfig.parse("4k2k"), frame_seed(ds.manifest["seed"], 199))
    assert not np.array_equal(other.nonground, ng)
    ds.close()


def test_shard_size_is_bounded(root, tmp_path):
    storage = Storage(max_shard_mb=0.1)
    per_shard = storage.frames_per_shard(6000)
    assert per_shard == 1
    out = tmp_path / "small"
    prepare(PrepareRequest(dataset=str(root), out=str(out), sequences=["00"], sampling="4k2k", max_shard_mb=0.1,
                           progress=False))
    files = sorted((out / "frames").glob("*.h5"))
    assert len(files) == 4
    assert all(f.stat().st_size < 0.1 * 2**20 + 16 * 1024 for f in files)
    assert len(ShardDataset(out)) == 2


def test_missing_or_corrupt_manifest(tmp_path, shards):
    with pytest.raises(InputError, match="manifest not found"):
        ShardDataset(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(InputError, match="corrupt manifest"):
        ShardDataset(tmp_path)
    (tmp_path / "manifest.json").write_text('{"format": "something else"}')
    with pytest.raises(InputError, match="not a"):
        ShardDataset(tmp_path)
    # a dry-run folder has no frames
    dry = tmp_path / "dry"
    prepare(PrepareRequest(dataset=str(DATA), out=str(dry), sequences=["04"], dry_run=True, progress=False))
    with pytest.raises(InputError, match="dry-run"):
        ShardDataset(dry)
    # a missing shard is named
    broken = tmp_path / "broken"
    shutil.copytree(shards, broken)
    for f in (broken / "frames").glob("*.h5"):
        f.unlink()
    with pytest.raises(InputError, match="shard listed in the index not found"):
        ShardDataset(broken)  # checked when the folder is opened, before any work


def test_reader_does_not_import_torch(shards):
    code = (
        "import sys; from kittiodom.shards import ShardDataset; "
        f"ds = ShardDataset({str(shards)!r}); ds.pair(0); print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).parents[1])
    assert out.stdout.strip() == "False"
