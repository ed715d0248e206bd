"""Label encoding, the learned-uncertainty loss and adaptive OHEM (paper Section 4.4).

Labels are velodyne-frame transforms ``T`` (source → target). Two encodings:

- ``euler``: ``[α, β, γ, tx, ty, tz]`` (``kittiodom.transforms.to_vector``), normalized per
  component with the training set's mean and standard deviation (or, ``normalization="shared"``,
  one standard deviation for the angles and one for the translations, :meth:`LabelStats.shared`);
- ``tmat``: the 12 numbers of the 3x4 matrix: rotation entries as ``(R − I) / s`` with ``s`` the
  mean standard deviation of the three angles (``R − I`` ≈ the skew matrix of the angles for small
  rotations, so it has their scale), translation normalized like ``euler``. Decoding projects the
  9 numbers back onto SO(3) (SVD).

Standard deviations below :data:`STD_FLOOR` (a component that never varies, e.g. roll in a
planar simulation) are raised to it, so that normalization never divides by ~0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from kittiodom.transforms import from_rt, from_vector, to_vector

STD_FLOOR = np.array([1e-4, 1e-4, 1e-4, 1e-3, 1e-3, 1e-3])
"""Smallest standard deviation used for normalization: radians for angles, metres for translations."""


@dataclass
class LabelStats:
    """Per-component mean and standard deviation of ``[α, β, γ, tx, ty, tz]`` labels."""

    mean: np.ndarray
    std: np.ndarray

    def __post_init__(self) -> None:
        self.mean = np.asarray(self.mean, dtype=np.float64).reshape(6)
        self.std = np.maximum(np.asarray(self.std, dtype=np.float64).reshape(6), STD_FLOOR)

    @classmethod
    def from_dict(cls, d: dict) -> LabelStats:
        return cls(np.asarray(d["mean"]), np.asarray(d["std"]))

    @classmethod
    def of(cls, T: np.ndarray) -> LabelStats:
        """Statistics of transforms (N, 4, 4)."""
        v = to_vector(np.asarray(T, dtype=np.float64).reshape(-1, 4, 4))
        return cls(v.mean(0), v.std(0))

    def to_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    def shared(self) -> LabelStats:
        """The same means with one scale for the three angles and one for the three translations
        (the root mean square of their standard deviations), so that no component's spread
        magnifies its errors: ``TrainConfig.normalization = "shared"``."""
        std = self.std.copy()
        std[:3] = np.sqrt(np.mean(self.std[:3] ** 2))
        std[3:] = np.sqrt(np.mean(self.std[3:] ** 2))
        return LabelStats(self.mean.copy(), std)


class LabelCodec:
    """Transforms (B, 4, 4) ↔ normalized network targets ``(rotation (B, 3|9), translation (B, 3))``."""

    def __init__(self, kind: str, stats: LabelStats):
        if kind not in ("euler", "tmat"):
            raise ValueError(f"label kind must be euler or tmat, not {kind!r}")
        self.kind, self.stats = kind, stats
        self.rotation_scale = float(stats.std[:3].mean())

    @property
    def rotation_outputs(self) -> int:
        return 3 if self.kind == "euler" else 9

    def encode(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalized targets (float64) of transforms (B, 4, 4)."""
        T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
        t = (T[:, :3, 3] - self.stats.mean[3:]) / self.stats.std[3:]
        if self.kind == "euler":
            v = to_vector(T)
            return (v[:, :3] - self.stats.mean[:3]) / self.stats.std[:3], t
        return ((T[:, :3, :3] - np.eye(3)) / self.rotation_scale).reshape(-1, 9), t

    def decode(self, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
        """Rigid transforms (B, 4, 4) float64 from network outputs."""
        rotation = np.asarray(rotation, dtype=np.float64)
        t = np.asarray(translation, dtype=np.float64) * self.stats.std[3:] + self.stats.mean[3:]
        if self.kind == "euler":
            angles = rotation * self.stats.std[:3] + self.stats.mean[:3]
            return from_vector(np.concatenate([angles, t], axis=1))
        M = np.eye(3) + rotation.reshape(-1, 3, 3) * self.rotation_scale
        U, _, Vt = np.linalg.svd(M)
        D = np.ones((len(M), 3))
        D[:, 2] = np.sign(np.linalg.det(U @ Vt))
        return from_rt((U * D[:, None, :]) @ Vt, t)


def ohem_fraction(epoch: int, epochs: int, start: float = 0.5, ramp: float = 0.5) -> float:
    """Fraction of each batch that counts in ``epoch`` (0-based) under adaptive OHEM.

    Starts at ``start`` (the hardest examples only) and grows linearly, once per epoch, to 1 at
    epoch ``round(ramp · epochs)``; from then on every example counts.
    """
    ramp_epochs = max(1, round(ramp * epochs))
    return float(min(1.0, start + (1.0 - start) * epoch / ramp_epochs))


class UncertaintyLoss(nn.Module):
    """``l = Σ_c exp(−w_c)·‖x_c − x̂_c‖ + w_c`` with learned ``w`` (paper Eq. 2), plus OHEM.

    ``comp``: two components (rotation, translation), each the Euclidean norm of its normalized
    error vector; ``indiv``: one weight per output number, each term the absolute error.
    """

    def __init__(self, mode: str = "comp", rotation_outputs: int = 3):
        super().__init__()
        if mode not in ("comp", "indiv"):
            raise ValueError(f"loss mode must be comp or indiv, not {mode!r}")
        self.mode = mode
        self.w = nn.Parameter(torch.zeros(2 if mode == "comp" else rotation_outputs + 3))

    def per_example(
        self, rotation: torch.Tensor, translation: torch.Tensor, rotation_target: torch.Tensor,
        translation_target: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loss (B,), error (B,))``: the weighted loss and the unweighted error
        ``‖Δrotation‖ + ‖Δtranslation‖`` (normalized units) of each example."""
        dr = rotation.float() - rotation_target.float()
        dt = translation.float() - translation_target.float()
        error = dr.norm(dim=1) + dt.norm(dim=1)
        if self.mode == "comp":
            terms = torch.stack([dr.norm(dim=1), dt.norm(dim=1)], dim=1)
        else:
            terms = torch.cat([dr, dt], dim=1).abs()
        loss = (torch.exp(-self.w) * terms + self.w).sum(dim=1)
        return loss, error

    def forward(
        self, rotation: torch.Tensor, translation: torch.Tensor, rotation_target: torch.Tensor,
        translation_target: torch.Tensor, keep_fraction: float = 1.0,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loss, error)`` scalars: the mean loss over the hardest ``ceil(keep_fraction · B)``
        examples, and the mean error over all of them."""
        loss, error = self.per_example(rotation, translation, rotation_target, translation_target)
        k = max(1, math.ceil(keep_fraction * len(loss) - 1e-9))
        if k < len(loss):
            loss = loss.topk(k).values
        return loss.mean(), error.mean()
