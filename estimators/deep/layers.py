"""Point-cloud layers of PointNet++ and FlowNet3D as batched PyTorch tensor operations.

Conventions: coordinates ``xyz`` are (B, N, 3) float tensors in metres; per-point features are
channels-last (B, N, C). Everything runs on CPU and CUDA with the same code: the only Python
loop is the sequential one of farthest point sampling (one step per *sampled* point, each step
vectorized over the batch and all points). Index selection (FPS, ball query, kNN) is computed
in float32 with autocast disabled, so mixed precision never changes which points are chosen.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

_CHUNK_ELEMENTS = 1 << 24
"""Largest (B · S · N) distance block computed at once by ball query / kNN (64 MiB of float32)."""


def square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distances (B, S, N) between ``a`` (B, S, 3) and ``b`` (B, N, 3), float32.

    Uses ``|a|² + |b|² − 2 a·b`` (one matrix product), clamped at 0; its absolute error is about
    1e-7 · |x|², i.e. ~3e-4 m² for points 50 m from the origin.
    """
    with torch.autocast(device_type=a.device.type, enabled=False):
        a = a.float()
        b = b.float()
        d = (a * a).sum(-1, keepdim=True) + (b * b).sum(-1).unsqueeze(1)
        return torch.baddbmm(d, a, b.transpose(1, 2), alpha=-2.0).clamp_min_(0.0)


def index_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather ``points`` (B, N, C) at ``idx`` (B, ...) → (B, ..., C); differentiable in ``points``."""
    B = points.shape[0]
    batch = torch.arange(B, device=points.device).view((B,) + (1,) * (idx.dim() - 1))
    return points[batch, idx]


@torch.no_grad()
def farthest_point_sample(xyz: torch.Tensor, npoint: int, start: int = 0, backend: str = "auto") -> torch.Tensor:
    """Indices (B, npoint) of iterative farthest point sampling, starting at point ``start``.

    Each next point is the one whose squared distance to the already chosen set is largest
    (the first such point on ties). ``backend``: ``torch`` (the tensor loop, any device),
    ``fpsample`` (``fpsample.fps_sampling``, the same vanilla FPS in C++, CPU tensors only) or
    ``auto`` (fpsample for CPU tensors, torch otherwise). Raises ``ValueError`` if ``npoint``
    exceeds the points.
    """
    B, N, _ = xyz.shape
    if npoint > N:
        raise ValueError(f"cannot sample {npoint} points from a cloud of {N}")
    if backend == "auto":
        backend = "fpsample" if xyz.device.type == "cpu" else "torch"
    if backend == "fpsample":
        import fpsample

        pts = xyz.detach().float().numpy()
        rows = [fpsample.fps_sampling(pts[b], npoint, start_idx=start).astype(np.int64) for b in range(B)]
        return torch.from_numpy(np.stack(rows))
    with torch.autocast(device_type=xyz.device.type, enabled=False):
        xyz = xyz.float()
        out = torch.empty(B, npoint, dtype=torch.long, device=xyz.device)
        nearest = torch.full((B, N), float("inf"), device=xyz.device)
        farthest = torch.full((B,), start, dtype=torch.long, device=xyz.device)
        batch = torch.arange(B, device=xyz.device)
        for i in range(npoint):
            out[:, i] = farthest
            centre = xyz[batch, farthest].unsqueeze(1)
            torch.minimum(nearest, ((xyz - centre) ** 2).sum(-1), out=nearest)
            farthest = nearest.argmax(-1)
    return out


def _chunks(B: int, S: int, N: int) -> int:
    return max(1, _CHUNK_ELEMENTS // max(1, B * N))


@torch.no_grad()
def ball_query(xyz: torch.Tensor, centres: torch.Tensor, radius: float, nsample: int) -> torch.Tensor:
    """Group indices (B, S, nsample) of points of ``xyz`` (B, N, 3) around ``centres`` (B, S, 3).

    PointNet++ semantics: the first ``nsample`` points in index order with squared distance
    ``< radius²``; when fewer are found the list is padded with the first one found; a centre
    with no point inside the ball gets its nearest point (all ``nsample`` slots).
    """
    B, N, _ = xyz.shape
    S = centres.shape[1]
    k = min(nsample, N)
    out = torch.empty(B, S, nsample, dtype=torch.long, device=xyz.device)
    step = _chunks(B, S, N)
    order = torch.arange(N, device=xyz.device, dtype=torch.int32)
    for s0 in range(0, S, step):
        d2 = square_distance(centres[:, s0 : s0 + step], xyz)
        key = torch.where(d2 < radius * radius, order, torch.tensor(N, dtype=torch.int32, device=xyz.device))
        first = key.topk(k, dim=-1, largest=False, sorted=True).values.long()
        head = first[..., :1]
        empty = head == N
        if bool(empty.any()):  # never for set abstraction, whose centres are points of the cloud
            head = torch.where(empty, d2.argmin(-1, keepdim=True), head)
        first = torch.where(first == N, head, first)
        if k < nsample:
            first = torch.cat([first, head.expand(-1, -1, nsample - k)], dim=-1)
        out[:, s0 : s0 + step] = first
    return out


@torch.no_grad()
def knn(xyz: torch.Tensor, queries: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest points of ``xyz`` (B, N, 3) to each of ``queries`` (B, S, 3).

    Returns squared distances and indices, both (B, S, k), nearest first.
    """
    B, N, _ = xyz.shape
    if k > N:
        raise ValueError(f"cannot take {k} nearest neighbours among {N} points")
    S = queries.shape[1]
    step = _chunks(B, S, N)
    dists, idxs = [], []
    for s0 in range(0, S, step):
        d, i = square_distance(queries[:, s0 : s0 + step], xyz).topk(k, dim=-1, largest=False, sorted=True)
        dists.append(d)
        idxs.append(i)
    return torch.cat(dists, 1), torch.cat(idxs, 1)


class SharedMLP(nn.Module):
    """PointNet shared MLP on channels-last maps (..., C): per width a 1x1 convolution (a
    ``Linear`` on the last axis, the same operation without im2col), ``BatchNorm`` over every
    position and ``ReLU``."""

    def __init__(self, in_channels: int, widths: tuple[int, ...] | list[int]):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for w in widths:
            layers += [nn.Linear(c, w, bias=False), nn.BatchNorm1d(w), nn.ReLU(inplace=True)]
            c = w
        self.layers = nn.ModuleList(layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        for layer in self.layers:
            x = layer(x)
        return x.view(*shape, x.shape[-1])


def shared_mlp(in_channels: int, widths: tuple[int, ...] | list[int]) -> SharedMLP:
    """A :class:`SharedMLP` of the given widths."""
    return SharedMLP(in_channels, widths)


class SetAbstraction(nn.Module):
    """PointNet++ set abstraction: FPS centres, ball-query groups, shared MLP, max pool.

    Input: ``xyz`` (B, N, 3) and optional ``features`` (B, N, C). Output: the ``npoint`` centres
    (B, npoint, 3) and their features (B, npoint, mlp[-1]). Each group member is described by
    its offset from the centre in metres, followed by its input features.
    """

    def __init__(self, npoint: int, radius: float, nsample: int, in_channels: int, mlp: tuple[int, ...]):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.in_channels = in_channels
        self.mlp = shared_mlp(in_channels + 3, mlp)
        self.out_channels = mlp[-1]

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        centres = index_points(xyz, farthest_point_sample(xyz, self.npoint))
        group = ball_query(xyz, centres, self.radius, self.nsample)
        grouped = index_points(xyz, group) - centres.unsqueeze(2)
        if features is not None:
            grouped = torch.cat([grouped.to(features.dtype), index_points(features, group)], dim=-1)
        return centres, self.mlp(grouped).max(dim=2).values


class FlowEmbedding(nn.Module):
    """FlowNet3D flow embedding with kNN grouping and a cosine feature distance.

    For every point ``i`` of frame 1 take its ``k`` nearest points ``j`` of frame 2 (by
    position). Each pair is described by ``[x2_j − x1_i, 1 − cos(f1_i, f2_j)]`` (``corr="cosine"``,
    FlowNet3D's ``cosine_dist``) or additionally by both feature vectors
    ``[x2_j − x1_i, 1 − cos(f1_i, f2_j), f1_i, f2_j]`` (``corr="cosine_concat"``, the default),
    passed through a shared MLP and max-pooled over the ``k`` neighbours: (B, S1, mlp[-1]).

    With ``position`` the source point's own coordinates ``x1_i`` (metres) are appended to every
    pair. Set-abstraction features hold only offsets relative to their centres, so without them no
    later layer knows *where* a displacement happens, and a rotation (displacement ∝ position)
    cannot be told apart from its mirror image.
    """

    CORRELATIONS = ("cosine", "cosine_concat")

    def __init__(
        self, k: int, in_channels: int, mlp: tuple[int, ...], corr: str = "cosine_concat", position: bool = True
    ):
        super().__init__()
        if corr not in self.CORRELATIONS:
            raise ValueError(f"flow embedding correlation must be one of {self.CORRELATIONS}, not {corr!r}")
        self.k, self.corr, self.position = k, corr, position
        c_in = 3 + 1 + (2 * in_channels if corr == "cosine_concat" else 0) + (3 if position else 0)
        self.mlp = shared_mlp(c_in, mlp)
        self.out_channels = mlp[-1]

    def forward(self, xyz1: torch.Tensor, f1: torch.Tensor, xyz2: torch.Tensor, f2: torch.Tensor) -> torch.Tensor:
        _, idx = knn(xyz2, xyz1, self.k)
        offsets = (index_points(xyz2, idx) - xyz1.unsqueeze(2)).to(f1.dtype)
        g2 = index_points(f2, idx)
        f1e = f1.unsqueeze(2).expand_as(g2)
        distance = 1.0 - nn.functional.cosine_similarity(f1e, g2, dim=-1, eps=1e-6).unsqueeze(-1)
        parts = [offsets, distance.to(f1.dtype)]
        if self.corr == "cosine_concat":
            parts += [f1e, g2]
        if self.position:
            parts.append(xyz1.unsqueeze(2).expand(-1, -1, self.k, -1).to(f1.dtype))
        return self.mlp(torch.cat(parts, dim=-1)).max(dim=2).values
