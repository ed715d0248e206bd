"""Exact on-the-fly motion augmentation of training pairs.

A pair (source, target, ``T``) with ``x_target = T · x_source`` stays a correct pair when the
source cloud is moved by any rigid ``Δ``: ``x_target = (T · Δ⁻¹) · (Δ · x_source)``. Training
draws a fresh ``Δ`` for every pair of every epoch, so the network sees motions it cannot have
memorised and has to register the clouds. In the hierarchical model ``Δ`` is composed with the
earlier iterations' estimate ``P`` (the source is moved by ``Δ · P``, the target residual becomes
``T · (Δ · P)⁻¹``), so every iteration is augmented at the scale of its own residuals.

``Δ``'s six components ``[α, β, γ, tx, ty, tz]`` (radians, metres; velodyne frame, the label
convention of :func:`kittiodom.transforms.to_vector`) are drawn uniformly in
``±√3 · scale · σ``, with ``σ`` the standard deviation of that component of the labels being
learned (so ``scale = 1`` gives Δ the labels' own spread), optionally capped per component.
"""

from __future__ import annotations

import numpy as np

from kittiodom.transforms import from_vector

SQRT3 = float(np.sqrt(3.0))


def random_motions(rng: np.random.Generator, n: int, std: np.ndarray, scale: float,
                   cap: np.ndarray | None = None) -> np.ndarray:
    """``n`` random rigid transforms (n, 4, 4) float64, components uniform in ``±√3 · scale · std``.

    ``std`` (6,) per component of ``[α, β, γ, tx, ty, tz]`` (radians, metres); ``cap`` (6,) bounds
    each half-width. ``scale = 0`` gives identities (and draws nothing from ``rng``).
    """
    if scale <= 0.0 or n == 0:
        return np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    half = SQRT3 * float(scale) * np.asarray(std, dtype=np.float64).reshape(6)
    if cap is not None:
        half = np.minimum(half, np.asarray(cap, dtype=np.float64).reshape(6))
    v = rng.uniform(-1.0, 1.0, size=(n, 6)) * half
    return from_vector(v)


def augmentation_rng(seed: int, iteration: int, epoch: int) -> np.random.Generator:
    """The generator of one epoch's motions: a function of (seed, iteration, epoch) only, so a
    resumed run draws exactly the motions an uninterrupted one would."""
    return np.random.default_rng([int(seed), int(iteration), int(epoch), 0xA06])
