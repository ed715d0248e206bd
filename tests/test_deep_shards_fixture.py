"""A small synthetic shards folder for the deep-model tests, written with ``kittiodom.shards``.

The scene: a ground plane 1.73 m below the sensor and a few hundred boxes; each frame draws a
fresh random subset of the world's surface points (plus 2 cm noise) seen from a pose on a
gently curving drive (~1 m and ~1° per frame), in the sensor's own velodyne coordinates.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kittiodom.labels import frame_to_frame
from kittiodom.shards import FORMAT, ShardDataset, shard_name, write_frame_shard, write_index, write_manifest
from kittiodom.transforms import from_rt, to_vector


def _world(rng: np.random.Generator, n_boxes: int = 300, extent: float = 160.0):
    centres = rng.uniform(-extent / 2, extent / 2, (n_boxes, 2))
    sizes = rng.uniform(0.5, 4.0, (n_boxes, 3))
    per = 200
    u = rng.uniform(-0.5, 0.5, (n_boxes, per, 3))
    face = rng.integers(0, 4, (n_boxes, per))
    u[..., 0] = np.where(face == 0, 0.5, np.where(face == 1, -0.5, u[..., 0]))
    u[..., 1] = np.where(face == 2, 0.5, np.where(face == 3, -0.5, u[..., 1]))
    u = (u + [0, 0, 0.5]) * sizes[:, None, :]
    pts = u + np.concatenate([centres, np.zeros((n_boxes, 1))], 1)[:, None, :]
    pts[..., 2] -= 1.73
    nonground = pts.reshape(-1, 3)
    ground = np.concatenate([rng.uniform(-extent / 2, extent / 2, (60000, 2)), np.full((60000, 1), -1.73)], 1)
    return nonground, ground


def _poses(rng: np.random.Generator, n: int) -> np.ndarray:
    Q = [np.eye(4)]
    yaw_rate = rng.uniform(-0.02, 0.02)
    for _ in range(n - 1):
        yaw_rate = np.clip(yaw_rate + rng.normal(0, 0.006), -0.04, 0.04)
        c, s = np.cos(yaw_rate), np.sin(yaw_rate)
        step = from_rt(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), [rng.uniform(0.6, 1.4), 0.0, 0.0])
        Q.append(Q[-1] @ step)
    return np.array(Q)


def _frame(rng, world, Q, n, crop=50.0):
    local = (world - Q[:3, 3]) @ Q[:3, :3]
    local = local[(np.abs(local[:, 0]) <= crop) & (np.abs(local[:, 1]) <= crop)]
    pick = rng.choice(len(local), n, replace=len(local) < n)
    return (local[pick] + rng.normal(0, 0.02, (n, 3))).astype(np.float32)


def make_shards(
    out: str | Path, frames: int = 6, nonground: int = 512, ground: int = 256, seed: int = 0, sequence: str = "00",
    labelled: bool = True, sequences: tuple[str, ...] | None = None,
) -> Path:
    """Write a shards folder of ``frames`` frames (``frames − 1`` consecutive pairs) into ``out``;
    with ``sequences``, that many frames of each, each sequence in a world and on a drive of its own."""
    out = Path(out)
    rng = np.random.default_rng(seed)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    names, frame_tables, pair_tables, vectors = [], [], [], []
    for shard, seq in enumerate(sequences or (sequence,)):
        world_ng, world_g = _world(rng)
        Q = _poses(rng, frames)
        ng = np.stack([_frame(rng, world_ng, q, nonground) for q in Q])
        g = np.stack([_frame(rng, world_g, q, ground) for q in Q])
        name = shard_name(seq, 0)
        counts = np.tile([nonground + ground, nonground + ground, ground, nonground, ground], (frames, 1))
        zeros = np.zeros(frames, np.int64)
        write_frame_shard(out / "frames" / name, seq, np.arange(frames), ng, g, counts, zeros, zeros, "test")
        T = frame_to_frame(Q)
        if not labelled:
            T = np.full_like(T, np.nan)
        P = len(T)
        vec = to_vector(T) if labelled else np.full((P, 6), np.nan)
        first = shard * frames
        frame_tables.append({
            "sequence": np.array([seq] * frames, "S2"), "frame": np.arange(frames, dtype=np.int32),
            "shard": np.full(frames, shard, np.int32), "row": np.arange(frames, dtype=np.int32),
            "repeated": np.zeros(frames, bool),
        })
        pair_tables.append({
            "sequence": np.array([seq] * P, "S2"), "source_frame": np.arange(P, dtype=np.int32),
            "target_frame": np.arange(1, P + 1, dtype=np.int32), "source": np.arange(P, dtype=np.int64) + first,
            "target": np.arange(1, P + 1, dtype=np.int64) + first, "T": T, "vector": vec,
            "has_label": np.full(P, labelled), "identity": np.zeros(P, bool), "both": np.zeros(P, bool),
            "rotation_copies": np.zeros(P, np.int32), "translation_copies": np.zeros(P, np.int32),
            "repeats": np.ones(P, np.int64),
        })
        names.append(name)
        vectors.append(vec)
    frames_table = {k: np.concatenate([t[k] for t in frame_tables]) for k in frame_tables[0]}
    pairs = {k: np.concatenate([t[k] for t in pair_tables]) for k in pair_tables[0]}
    write_index(out / "index.h5", names, frames_table, pairs)
    vec = np.concatenate(vectors)
    stats = {"mean": vec.mean(0).tolist(), "std": vec.std(0).tolist()} if labelled else \
        {"mean": [0.0] * 6, "std": [1.0] * 6}
    write_manifest(out, {
        "format": FORMAT,
        "sampling": {"name": f"{nonground}+{ground}", "nonground": nonground, "ground": ground, "split": True,
                     "crop": 50.0, "fps_height": 6, "ground_params": {}},
        "label_stats": stats,
        "sequences": {seq: {"Tr": np.eye(4).tolist(), "has_poses": labelled} for seq in (sequences or (sequence,))},
    })
    return out


def test_fixture_shards_read_back(tmp_path):
    ds = ShardDataset(make_shards(tmp_path / "s", frames=4, nonground=2048, ground=64))
    assert len(ds) == 3 and ds.has_labels and ds.sampling["split"]
    p = ds.pair(1)
    assert p.source_nonground.shape == (2048, 3) and p.target_ground.shape == (64, 3)
    # the label moves the source's box points onto the target's (nearest neighbours get closer)
    from scipy.spatial import cKDTree

    tree = cKDTree(p.target_nonground)
    moved = p.source_nonground @ p.T[:3, :3].T + p.T[:3, 3]
    assert np.median(tree.query(moved)[0]) < 0.7 * np.median(tree.query(p.source_nonground)[0])
    assert p.T[0, 3] < -0.5  # the sensor moves forward about 1 m, so points move backwards


def test_fixture_shards_of_several_sequences(tmp_path):
    ds = ShardDataset(make_shards(tmp_path / "s", frames=4, nonground=256, ground=64, sequences=("00", "01")))
    assert len(ds) == 6 and list(ds.pair_table["sequence"].astype(str)) == ["00"] * 3 + ["01"] * 3
    a, b = ds.pair(2), ds.pair(3)
    assert (a.sequence, a.target_frame, b.sequence, b.source_frame) == ("00", 3, "01", 0)
    assert not np.allclose(a.target_nonground, b.source_nonground)
