"""Motion augmentation keeps every pair exact, draws reproducibly, and reaches training."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")

from kittiodom.estimators.deep.augment import augmentation_rng, random_motions  # noqa: E402
from kittiodom.labels import residual  # noqa: E402
from kittiodom.transforms import from_vector, is_rigid, to_vector, transform_points  # noqa: E402

STD = np.array([0.002, 0.003, 0.018, 0.62, 0.013, 0.025])  # SimKITTI 00-08 label spread


def test_motions_are_rigid_and_spread_like_the_labels():
    D = random_motions(augmentation_rng(0, 1, 0), 20000, STD, 1.0)
    assert D.shape == (20000, 4, 4) and is_rigid(D).all()
    v = to_vector(D)
    np.testing.assert_allclose(v.std(0), STD, rtol=0.03)  # uniform in ±√3 σ has std σ
    assert np.all(np.abs(v).max(0) <= np.sqrt(3) * STD + 1e-12)
    half = random_motions(augmentation_rng(0, 1, 0), 20000, STD, 0.5)
    np.testing.assert_allclose(to_vector(half).std(0), 0.5 * STD, rtol=0.03)
    capped = to_vector(random_motions(augmentation_rng(0, 1, 0), 1000, STD, 1.0, cap=np.full(6, 0.01)))
    assert np.abs(capped).max() <= 0.01 + 1e-12


def test_zero_scale_is_the_identity_and_draws_nothing():
    rng = augmentation_rng(3, 1, 0)
    np.testing.assert_array_equal(random_motions(rng, 5, STD, 0.0), np.broadcast_to(np.eye(4), (5, 4, 4)))
    assert rng.uniform() == augmentation_rng(3, 1, 0).uniform()


def test_draws_depend_on_seed_iteration_and_epoch_only():
    a = random_motions(augmentation_rng(7, 2, 5), 4, STD, 1.0)
    np.testing.assert_array_equal(a, random_motions(augmentation_rng(7, 2, 5), 4, STD, 1.0))
    for other in (augmentation_rng(8, 2, 5), augmentation_rng(7, 1, 5), augmentation_rng(7, 2, 6)):
        assert not np.allclose(a, random_motions(other, 4, STD, 1.0))


def test_an_augmented_pair_stays_exact():
    """Moving the source by Δ·P and learning the residual T·(Δ·P)⁻¹ still maps it onto the target."""
    rng = np.random.default_rng(0)
    source = rng.uniform(-40, 40, size=(500, 3))
    T = from_vector(np.array([0.001, -0.002, 0.03, -1.1, 0.02, 0.01]))
    target = transform_points(T, source)
    prior = from_vector(np.array([0.0, 0.0, 0.02, -1.0, 0.0, 0.0]))  # an earlier iteration's estimate
    for D in random_motions(augmentation_rng(0, 2, 0), 8, STD, 2.0):
        moved = transform_points(D @ prior, source)
        R = residual(T, [D @ prior])
        np.testing.assert_allclose(transform_points(R, moved), target, atol=1e-9)
