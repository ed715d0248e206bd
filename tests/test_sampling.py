"""Crop, ground split and FPS of kittiodom.sampling on the four real KITTI scans."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from kittiodom.errors import InputError
from kittiodom.kitti import read_scan
from kittiodom.sampling import SamplingConfig, crop, sample_frame, sample_frames, split_ground

DATA = Path(__file__).parent / "data" / "kitti" / "sequences" / "00" / "velodyne"
FRAMES = (94, 95, 198, 199)


@pytest.fixture(scope="module")
def scans() -> dict[int, np.ndarray]:
    return {f: read_scan(DATA / f"{f:06d}.bin") for f in FRAMES}


@pytest.fixture(scope="module")
def sampled(scans) -> dict[int, tuple]:
    """Per frame: the sample (8k4k, seed [0, frame]) and the cropped ground / non-ground parts."""
    config = SamplingConfig.parse("8k4k")
    out = {}
    for f, pts in scans.items():
        s = sample_frame(pts, config, [0, f])
        c = crop(pts)
        g, ng = split_ground(c)
        out[f] = (s, c[ng, :3], c[g, :3])
    return out


def test_parse_names():
    assert SamplingConfig.parse("8k4k").total == 12000
    c = SamplingConfig.parse("4k2k")
    assert (c.nonground, c.ground, c.split) == (4000, 2000, True)
    c = SamplingConfig.parse("6k")
    assert (c.nonground, c.ground, c.split) == (6000, 0, False)
    c = SamplingConfig.parse("2000+1000")
    assert (c.nonground, c.ground, c.split) == (2000, 1000, True)
    assert SamplingConfig.parse("2k1k") == SamplingConfig.parse("2k1k")
    assert SamplingConfig.parse("2k+500").ground == 500
    c = SamplingConfig.parse("3000")
    assert (c.nonground, c.ground, c.split) == (3000, 0, False)
    assert SamplingConfig.from_dict(c.to_dict()) == c


@pytest.mark.parametrize("bad", ["8k5", "eight", "", "0+100", "8k4k2k", "-3"])
def test_unknown_sampling_is_an_input_error(bad):
    with pytest.raises(InputError, match="sampling"):
        SamplingConfig.parse(bad)


def test_sizes_crop_and_no_duplicates(sampled):
    for f, (s, ng_part, g_part) in sampled.items():
        assert s.nonground.shape == (8000, 3) and s.ground.shape == (4000, 3), f
        assert s.nonground.dtype == np.float32 and s.ground.dtype == np.float32
        both = np.concatenate([s.nonground, s.ground])
        assert np.all(np.abs(both[:, :2]) <= 50.0), f
        assert not s.repeated and s.nonground_unique == 8000 and s.ground_unique == 4000
        # no sampled point twice, within a part or across parts
        assert len(np.unique(both, axis=0)) == 12000, f
        assert s.n_cropped == len(ng_part) + len(g_part) and s.n_ground == len(g_part)
        # samples are points of their own part
        assert cKDTree(ng_part).query(s.nonground)[0].max() == 0.0
        assert cKDTree(g_part).query(s.ground)[0].max() == 0.0


def test_crop_keeps_exactly_the_square(scans):
    pts = scans[94]
    c = crop(pts, 20.0)
    inside = (np.abs(pts[:, 0]) <= 20) & (np.abs(pts[:, 1]) <= 20)
    assert len(c) == inside.sum() > 0
    assert np.array_equal(c, pts[inside])


def test_ground_split_is_plausible(sampled):
    for s, _, _ in sampled.values():
        # KITTI sensor at 1.73 m: ground samples lie around z = -1.7, non-ground mostly above
        assert abs(np.median(s.ground[:, 2]) + 1.7) < 0.3
        assert np.median(s.nonground[:, 2]) > np.median(s.ground[:, 2]) + 0.5


def test_fps_coverage_close_to_open3d(sampled):
    """Largest distance from a cropped point to its nearest sample: within 10% of Open3D's exact FPS."""
    import open3d as o3d

    for f, (s, ng_part, g_part) in sampled.items():
        for part, sample, n in ((ng_part, s.nonground, 8000), (g_part, s.ground, 4000)):
            ours = cKDTree(sample).query(part)[0].max()
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(part.astype(np.float64)))
            ref = np.asarray(pcd.farthest_point_down_sample(n).points)
            theirs = cKDTree(ref).query(part)[0].max()
            assert ours <= 1.10 * theirs, (f, n, ours, theirs)


def test_deterministic_for_a_seed(scans):
    config = SamplingConfig.parse("4k2k")
    a = sample_frame(scans[198], config, [3, 198])
    b = sample_frame(scans[198], config, [3, 198])
    c = sample_frame(scans[198], config, [4, 198])
    assert np.array_equal(a.nonground, b.nonground) and np.array_equal(a.ground, b.ground)
    assert not np.array_equal(a.nonground, c.nonground)
    # independent of what was processed before (Patchwork++ keeps no state between frames)
    sample_frame(scans[94], config, 0)
    d = sample_frame(scans[198], config, [3, 198])
    assert np.array_equal(a.ground, d.ground)


@pytest.mark.parametrize("name", ["2k+1k", "4k"])
def test_several_samplings_of_one_scan_equal_separate_ones(scans, name):
    config = SamplingConfig.parse(name)
    seeds = [[0, 94], [0, 94, 1], 7]
    several = sample_frames(scans[94], config, seeds)
    assert len(several) == 3
    for frame, seed in zip(several, seeds, strict=True):
        alone = sample_frame(scans[94], config, seed)
        np.testing.assert_array_equal(frame.nonground, alone.nonground)
        np.testing.assert_array_equal(frame.ground, alone.ground)
        assert np.array_equal(frame.counts, alone.counts)
    # the samplings differ only in their FPS start points: different points, same split
    assert not np.array_equal(several[0].nonground, several[1].nonground)
    assert several[0].n_ground == several[1].n_ground


def test_sampling_can_hand_back_all_ground_points_of_the_scan(scans, sampled):
    """``keep_ground``: the cropped scan's Patchwork++ ground, with the split or without it."""
    _, _, ground = sampled[198]
    for name in ("8k4k", "6k"):
        frames = sample_frames(scans[198], SamplingConfig.parse(name), [[0, 198], 3], keep_ground=True)
        for frame in frames:
            assert frame.ground_points.shape == ground.shape
            np.testing.assert_array_equal(np.sort(frame.ground_points, axis=0), np.sort(ground, axis=0))
    assert sample_frame(scans[198], SamplingConfig.parse("8k4k"), 0).ground_points is None


def test_global_sampling_without_split(scans):
    s = sample_frame(scans[95], SamplingConfig.parse("6k"), 0)
    assert s.nonground.shape == (6000, 3) and s.ground.shape == (0, 3)
    assert len(np.unique(s.nonground, axis=0)) == 6000
    assert s.n_ground == 0 and not s.repeated


def test_too_few_points_are_repeated_and_recorded(scans):
    rng = np.random.default_rng(0)
    few = scans[94][rng.choice(len(scans[94]), 3000, replace=False)]
    s = sample_frame(few, SamplingConfig.parse("8k4k"), 0)
    assert s.nonground.shape == (8000, 3) and s.ground.shape == (4000, 3)
    assert s.repeated
    n_ng = s.n_cropped - s.n_ground
    assert s.nonground_unique == n_ng == len(np.unique(s.nonground, axis=0))
    assert s.ground_unique == s.n_ground == len(np.unique(s.ground, axis=0))
    assert s.counts.tolist() == [3000, s.n_cropped, s.n_ground, n_ng, s.n_ground]


def test_empty_part_is_filled_from_the_other():
    # a wall 10 m ahead, nothing near the ground plane: Patchwork++ finds no ground
    rng = np.random.default_rng(0)
    n = 5000
    wall = np.c_[np.full(n, 10.0), rng.uniform(-5, 5, n), rng.uniform(0, 3, n), rng.uniform(0, 1, n)]
    s = sample_frame(wall.astype(np.float32), SamplingConfig.parse("2k+1k"), 0)
    assert s.n_ground == 0
    assert s.ground.shape == (1000, 3) and s.nonground.shape == (2000, 3)
    assert s.ground_unique == 0 and s.nonground_unique == 2000 and s.repeated
    assert np.all(s.ground[:, 0] == 10.0)


def test_empty_crop_is_an_input_error():
    far = np.array([[100.0, 0.0, 0.0, 0.1], [0.0, -70.0, 1.0, 0.2]], np.float32)
    with pytest.raises(InputError, match="crop"):
        sample_frame(far, SamplingConfig(), 0)


def test_numpy_reflection_noise_step_equals_patchwork_own(scans):
    """The numpy shortcut for Patchwork++'s reflected-noise removal gives Patchwork++'s own split,
    also on a scan with many noise points (600 pushed 0–4 m down with low reflectance)."""
    from kittiodom.sampling import GroundConfig, _reflection_noise, _split_points

    cfg = GroundConfig()
    for seed in range(20):  # a draw with a point right at the angle threshold defers to Patchwork++; take another
        rng = np.random.default_rng(seed)
        pts = crop(scans[94]).copy()
        pick = rng.choice(len(pts), size=600, replace=False)
        pts[pick, 2] -= rng.uniform(0.0, 4.0, size=len(pick)).astype(np.float32)
        pts[pick, 3] = rng.uniform(0.0, 0.3, size=len(pick)).astype(np.float32)
        noise = _reflection_noise(pts, np.ones(len(pts), dtype=bool), cfg)
        if noise is not None:
            break
    assert noise is not None and noise.sum() > 50  # the test exercises the shortcut
    ground_lib, nonground_lib = _split_points(pts, cfg)
    ground_np, nonground_np = _split_points(pts[~noise], cfg, noise=pts[noise, :3])
    np.testing.assert_array_equal(ground_np, ground_lib)
    np.testing.assert_array_equal(nonground_np, nonground_lib)
