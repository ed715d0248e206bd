"""Rebalancing by repetition (kittiodom.rebalance), on synthetic values and on the real KITTI poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kittiodom.dataset import KittiOdometry
from kittiodom.errors import InputError
from kittiodom.rebalance import PAPER_COUNTS, RebalanceConfig, copies, motion_norms, rebalance
from kittiodom.transforms import from_vector

KITTI = Path(__file__).parent / "data" / "kitti"


def test_copy_formula_two_sided():
    # mu = 0, sigma = 1, a = 1, D = 4: N = ceil(2^|x| / 4) where |x| > 1
    x = np.array([0.5, 1.0, 1.5, 2.0, 3.0, 3.5, -3.0, 5.0])
    n = copies(x, 0.0, 1.0, a=1.0, D=4.0, rule="two-sided")
    assert n.tolist() == [0, 0, 1, 1, 2, 3, 2, 8]


def test_copy_formula_upper_and_printed():
    x = np.array([-3.0, 0.5, 1.5, 3.0])
    assert copies(x, 0.0, 1.0, 1.0, 4.0, "upper").tolist() == [0, 0, 1, 2]
    # printed rule: x < |mu - a sigma| = 1 → selected, copies from x - mu (at least one)
    assert copies(x, 0.0, 1.0, 1.0, 4.0, "printed").tolist() == [1, 1, 0, 0]
    # a and D scale the count
    assert copies(np.array([4.0]), 0.0, 1.0, a=2.0, D=1.0).tolist() == [4]


def test_repeats_count_both_rules_once_more():
    # rotation about z and translation along x; stats given: rotation (0, 0.01), translation (1, 0.1)
    vec = np.zeros((4, 6))
    vec[:, 2] = [0.0, 0.025, 0.0, 0.025]  # rotation norms
    vec[:, 3] = [1.0, 1.0, 1.25, 1.25]  # translation norms
    reb = rebalance(from_vector(vec), RebalanceConfig(a=1.0, D=4.0, identity_probability=0.0),
                    stats=((0.0, 0.01), (1.0, 0.1)))
    assert reb.rotation_copies.tolist() == [0, 2, 0, 2]
    assert reb.translation_copies.tolist() == [0, 0, 2, 2]
    assert reb.both.tolist() == [False, False, False, True]
    assert reb.repeats.tolist() == [1, 3, 3, 6]
    assert reb.counts() == {"rotation": 4, "translation": 4, "both": 1, "identity": 0}
    assert reb.pair_counts() == {"rotation": 2, "translation": 2, "both": 1, "identity": 0}


def test_identity_share_and_seed():
    T = from_vector(np.tile([0, 0, 0.01, 1.0, 0, 0], (5000, 1)))
    a = rebalance(T, RebalanceConfig(identity_probability=0.1), seed=1)
    b = rebalance(T, RebalanceConfig(identity_probability=0.1), seed=1)
    c = rebalance(T, RebalanceConfig(identity_probability=0.1), seed=2)
    assert np.array_equal(a.identity, b.identity) and not np.array_equal(a.identity, c.identity)
    assert 400 < a.identity.sum() < 600
    assert rebalance(T, RebalanceConfig(identity_probability=0.0)).identity.sum() == 0


def test_bad_options():
    with pytest.raises(InputError):
        RebalanceConfig(rule="lower")
    with pytest.raises(InputError):
        RebalanceConfig(a=0)
    with pytest.raises(InputError):
        RebalanceConfig(identity_probability=1.5)


@pytest.fixture(scope="module")
def kitti_labels() -> np.ndarray:
    ds = KittiOdometry(KITTI)
    return np.concatenate([ds[f"{s:02d}"].labels("velodyne") for s in range(9)])


def test_real_kitti_00_08_counts_of_the_papers_order(kitti_labels):
    assert len(kitti_labels) == 20400
    rot, trans = motion_norms(kitti_labels)
    # the statistics of docs/paper-notes.md
    assert rot.mean() == pytest.approx(0.01083, abs=1e-5) and rot.std() == pytest.approx(0.01430, abs=1e-5)
    assert trans.mean() == pytest.approx(0.9586, abs=5e-4) and trans.std() == pytest.approx(0.4478, abs=5e-4)
    reb = rebalance(kitti_labels, RebalanceConfig(), seed=0)
    counts = reb.counts()
    # independent figures of paper-notes.md for |x - mu| > 0.75 sigma: 9399, 12710, 2180
    assert counts["rotation"] == pytest.approx(9399, rel=0.005)
    assert counts["translation"] == pytest.approx(12710, rel=0.005)
    assert counts["both"] == pytest.approx(2180, rel=0.01)
    # same order as the paper's (within a factor 2.5 of each)
    for key, paper in PAPER_COUNTS.items():
        assert paper / 2.5 < counts[key] < paper * 2.5, (key, counts[key], paper)
    assert np.all(reb.repeats >= 1)
    assert reb.repeats.sum() == 20400 + counts["rotation"] + counts["translation"] + counts["both"]
