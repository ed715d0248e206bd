"""The learned fine-level refinement: weighted point-to-plane Gauss–Newton at the input level.

An extension of the paper (its "Ours+ICP" made learnable), not part of it. The paper's network
compares the two frames only at its coarsest level, where a 0.3° turn moves the centres less
than their spacing. The refinement takes the coarse estimate ``T̂`` and the sampled input clouds
(velodyne frame, metres), and for ``steps`` Gauss–Newton steps:

1. moves the source points by the current estimate;
2. pairs each with its nearest target point (indices are not differentiated) and that point's
   normal (PCA of its ``normal_neighbours`` nearest target points, computed once per frame);
3. predicts a weight in (0, 1) per correspondence from what it looks like (:data:`FEATURES`)
   with a small MLP (:class:`WeightNet`); pairs farther than ``max_distance`` get weight 0;
4. solves the weighted, damped point-to-plane normal equations ``(Jᵀ W J + μ I) δ = −Jᵀ W r``
   for the 6-vector ``δ = (ω, v)`` and updates ``T ← [exp(ω) | v] · T``.

Every step is differentiable in the weights, so the MLP is trained end to end on the refined
pose's error (:mod:`kittiodom.estimators.deep.refine_train`). A pair whose system is degenerate
(a plane, too few weighted correspondences) keeps its coarse estimate and is flagged failed,
never NaN.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch
from torch import nn

from kittiodom.errors import InputError
from kittiodom.estimators.deep.kernels import knn

FEATURES = ("point-to-plane residual", "point distance", "target curvature", "target normal |z|",
            "source range", "normal agreement")
"""What the weight network sees of each correspondence (each scaled to about [0, 1])."""
FORMAT = "kittiodom-refine/1"
BEST = "refine.pt"
"""The refinement's file in a ``train-refine`` folder (:mod:`kittiodom.estimators.deep.refine_train`)."""


@dataclass(frozen=True)
class RefineConfig:
    """The refinement's parameters (the defaults are those of the shipped refinement)."""

    steps: int = 3
    """Gauss–Newton steps; each re-pairs the points."""
    normal_neighbours: int = 8
    """Target points in each normal's PCA (the point itself included)."""
    max_distance: float = 1.0
    """Correspondence gate, metres: farther pairs get weight 0."""
    hidden: int = 32
    """Width of the weight network's two hidden layers."""
    damping: float = 1e-6
    """Levenberg–Marquardt damping μ, relative to the mean diagonal of ``Jᵀ W J``."""
    min_correspondences: int = 20
    """Fewer source points than this with a target point within ``max_distance`` is a failed pair
    (counted before weighting, so that a failure is a property of the geometry, not of the weights)."""
    min_conditioning: float = 1e-7
    """Smallest/largest eigenvalue of the scaled ``Jᵀ W J`` below this is a degenerate (failed) pair."""
    range_scale: float = 50.0
    """Source range that maps to feature 1, metres."""

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> RefineConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown refinement parameter {sorted(unknown)[0]!r} (known: {', '.join(sorted(known))})")
        return cls(**values)

    def __post_init__(self) -> None:
        if not 1 <= self.steps <= 20:
            raise ValueError("steps must be 1 to 20")
        if not 3 <= self.normal_neighbours <= 64:
            raise ValueError("normal_neighbours must be 3 to 64")
        if self.min_correspondences < 6:
            raise ValueError("min_correspondences must be ≥ 6")
        for name in ("max_distance", "damping", "min_conditioning", "range_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if not 1 <= self.hidden <= 1024:
            raise ValueError("hidden must be 1 to 1024")


def skew(w: torch.Tensor) -> torch.Tensor:
    """(…, 3) → (…, 3, 3) cross-product matrices ``[w]×``."""
    z = torch.zeros_like(w[..., 0])
    return torch.stack([torch.stack([z, -w[..., 2], w[..., 1]], -1),
                        torch.stack([w[..., 2], z, -w[..., 0]], -1),
                        torch.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def se3_exp_left(delta: torch.Tensor) -> torch.Tensor:
    """(B, 6) ``(ω, v)`` → (B, 4, 4) ``[exp([ω]×) | v]``: the update applied on the left."""
    B = delta.shape[0]
    out = torch.zeros(B, 4, 4, dtype=delta.dtype, device=delta.device)
    out[:, :3, :3] = torch.linalg.matrix_exp(skew(delta[:, :3]))
    out[:, :3, 3] = delta[:, 3:]
    out[:, 3, 3] = 1.0
    return out


def move(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply (B, 4, 4) to (B, N, 3)."""
    return points @ T[:, :3, :3].transpose(1, 2) + T[:, :3, 3].unsqueeze(1)


@torch.no_grad()
def normals(points: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit normals (B, M, 3) and curvature λ₀/(λ₀+λ₁+λ₂) (B, M) of clouds (B, M, 3), by PCA of
    each point's ``k`` nearest neighbours in its own cloud (the smallest eigenvector)."""
    k = min(k, points.shape[1])
    idx = knn(points, points, k)[1]  # (B, M, k): a KD-tree on CPU, distance matrices on CUDA
    nb = _gather_rows(points, idx)
    centred = nb - nb.mean(dim=2, keepdim=True)
    cov = centred.transpose(2, 3) @ centred / k
    evals, evecs = torch.linalg.eigh(cov.double())
    curvature = (evals[..., 0].clamp_min(0) / evals.clamp_min(0).sum(-1).clamp_min(1e-12)).to(points.dtype)
    return evecs[..., :, 0].to(points.dtype), curvature


def _gather_rows(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``points[b, idx[b, m, j]]`` (B, M, k, 3) without the (B, M, M, 3) expansion."""
    B = points.shape[0]
    flat = points.reshape(-1, 3)
    offset = (torch.arange(B, device=points.device) * points.shape[1]).view(B, 1, 1)
    return flat[(idx + offset).reshape(-1)].reshape(*idx.shape, 3)


def _gather(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``values[b, idx[b, n]]`` for (B, M, C) values and (B, N) indices → (B, N, C)."""
    return torch.gather(values, 1, idx.unsqueeze(-1).expand(*idx.shape, values.shape[-1]))


class WeightNet(nn.Module):
    """Per-correspondence weight in (0, 1) from its :data:`FEATURES`, shared by every point."""

    def __init__(self, hidden: int = 32):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(len(FEATURES), hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 1))
        with torch.no_grad():  # start near a plain truncated point-to-plane solve: weight ≈ 0.73 everywhere
            self.mlp[-1].weight.mul_(0.01)
            self.mlp[-1].bias.fill_(1.0)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.mlp(features).squeeze(-1))


@dataclass
class Target:
    """A target cloud prepared once: points (B, M, 3), their normals and curvature."""

    points: torch.Tensor
    normals: torch.Tensor
    curvature: torch.Tensor


@dataclass
class Refined:
    """What the refinement returns for a batch."""

    T: torch.Tensor
    """(B, 4, 4) refined source → target transforms (the coarse ones where ``ok`` is False)."""
    ok: torch.Tensor
    """(B,) bool: every step solved a well-conditioned system."""


class Refiner(nn.Module):
    """The refinement (see the module docstring); ``forward(source, target, T0)``."""

    def __init__(self, config: RefineConfig | None = None):
        super().__init__()
        self.config = config or RefineConfig()
        self.weights = WeightNet(self.config.hidden)

    def prepare(self, points: torch.Tensor) -> Target:
        """Normals and curvature of target clouds (B, M, 3), once per frame."""
        n, c = normals(points, self.config.normal_neighbours)
        return Target(points, n, c)

    def features(self, moved: torch.Tensor, source_normals: torch.Tensor, source_range: torch.Tensor,
                 q: torch.Tensor, n: torch.Tensor, curvature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The weight network's inputs (B, N, 6) and the signed point-to-plane residuals (B, N)."""
        gate = self.config.max_distance
        r = ((moved - q) * n).sum(-1)
        d = (moved - q).norm(dim=-1)
        f = torch.stack([(r.abs() / gate).clamp(max=2.0), (d / gate).clamp(max=2.0), (curvature * 3.0).clamp(max=1.0),
                         n[..., 2].abs(), (source_range / self.config.range_scale).clamp(max=2.0),
                         (source_normals * n).sum(-1).abs()], dim=-1)
        return f, r

    def forward(self, source: torch.Tensor, target: Target | torch.Tensor, T0: torch.Tensor,
                source_normals: torch.Tensor | None = None, weights: str = "learned") -> Refined:
        """Refine ``T0`` (B, 4, 4), which maps ``source`` (B, N, 3) roughly onto ``target`` (B, M, 3).

        ``source_normals`` (B, N, 3) are the source's own normals (computed when not given);
        ``weights="uniform"`` replaces the network by weight 1 for every gated pair (plain
        truncated point-to-plane Gauss–Newton, for the ablation).
        """
        c = self.config
        if not isinstance(target, Target):
            target = self.prepare(target)
        if source_normals is None:
            source_normals = normals(source, c.normal_neighbours)[0]
        dtype = source.dtype
        T = T0.to(dtype)
        ok = torch.ones(source.shape[0], dtype=torch.bool, device=source.device)
        source_range = source.norm(dim=-1)
        eye = torch.eye(6, dtype=dtype, device=source.device)
        for _ in range(c.steps):
            moved = move(T, source)
            nearest = knn(target.points, moved.detach(), 1)[1][..., 0]  # (B, N); not differentiated
            q = _gather(target.points, nearest)
            n = _gather(target.normals, nearest)
            curv = _gather(target.curvature.unsqueeze(-1), nearest).squeeze(-1)
            moved_normals = source_normals @ T[:, :3, :3].transpose(1, 2)
            f, r = self.features(moved, moved_normals, source_range, q, n, curv)
            gated = ((moved - q).norm(dim=-1) < c.max_distance).to(dtype)
            w = (self.weights(f) if weights == "learned" else torch.ones_like(r)) * gated
            J = torch.cat([torch.cross(moved, n, dim=-1), n], dim=-1)  # ∂r/∂(ω, v) at δ = 0
            A = (J * w.unsqueeze(-1)).transpose(1, 2) @ J
            g = ((J * (w * r).unsqueeze(-1)).sum(1))
            scale = A.diagonal(dim1=1, dim2=2).mean(-1).clamp_min(1e-12)
            with torch.no_grad():
                ev = torch.linalg.eigvalsh((A / scale.view(-1, 1, 1)).double())
                good = ((gated.sum(-1) >= c.min_correspondences) & (ev[:, 0] >= c.min_conditioning * ev[:, -1])
                        & torch.isfinite(ev).all(-1))
            A = torch.where(good.view(-1, 1, 1), A + c.damping * scale.view(-1, 1, 1) * eye, eye)
            delta = torch.linalg.solve(A, -torch.where(good.view(-1, 1), g, torch.zeros_like(g)))
            T = torch.where(good.view(-1, 1, 1), se3_exp_left(delta) @ T, T)
            ok = ok & good
        T = torch.where(ok.view(-1, 1, 1), T, T0.to(dtype))
        return Refined(T, ok)


def load(folder: str | Path, device: torch.device | str = "cpu", which: str = BEST) -> tuple[Refiner, dict[str, Any]]:
    """The refinement of a ``train-refine`` folder (``refine.pt``) and its checkpoint payload;
    one-line :class:`InputError` when the folder or file is not one."""
    from kittiodom.estimators.deep import checkpoint as ckpt

    path = Path(folder) / which
    payload = ckpt.load(path, map_location=device, fmt=FORMAT)
    try:
        model = Refiner(RefineConfig.from_dict(dict(payload["config"])))
        model.load_state_dict(payload["model"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise InputError(f"not a usable refinement checkpoint ({str(exc).splitlines()[0]})", path) from None
    return model.to(device).eval(), payload
