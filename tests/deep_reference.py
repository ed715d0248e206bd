"""The direct definitions of the deep model's layers, which the fast ones must equal (tests only).

Set abstraction: the tensor ball query's groups, their offsets and features concatenated, the
shared MLP on every member, max pool. Flow embedding: the tensor kNN, each pair described by
``[offset, 1 − cos, (f1, f2), (x1)]`` concatenated, the shared MLP, max pool.
:func:`use_reference` switches every such layer of a network to these definitions.
"""

from __future__ import annotations

import types

import torch
from torch import nn

from kittiodom.estimators.deep.kernels import ball_query, farthest_point_sample, index_points, knn
from kittiodom.estimators.deep.layers import FlowEmbedding, SetAbstraction


def set_abstraction(sa: SetAbstraction, xyz: torch.Tensor, features: torch.Tensor | None = None, **_) -> tuple:
    """``sa``'s output by the definition: (centres (B, npoint, 3), features (B, npoint, C))."""
    centres = index_points(xyz, farthest_point_sample(xyz, sa.npoint))
    group = ball_query(xyz, centres, sa.radius, sa.nsample, backend="torch")
    grouped = index_points(xyz, group) - centres.unsqueeze(2)
    if features is not None:
        grouped = torch.cat([grouped.to(features.dtype), index_points(features, group)], dim=-1)
    return centres, sa.mlp(grouped).max(dim=2).values


def flow_embedding(fe: FlowEmbedding, xyz1: torch.Tensor, f1: torch.Tensor, xyz2: torch.Tensor, f2: torch.Tensor,
                   idx: torch.Tensor | None = None):
    """``fe``'s output by the definition: (B, S1, C) (its own neighbours, whatever ``idx``)."""
    _, idx = knn(xyz2, xyz1, fe.k, backend="torch")
    offsets = (index_points(xyz2, idx) - xyz1.unsqueeze(2)).to(f1.dtype)
    g2 = index_points(f2, idx)
    f1e = f1.unsqueeze(2).expand_as(g2)
    distance = 1.0 - nn.functional.cosine_similarity(f1e, g2, dim=-1, eps=fe.EPS).unsqueeze(-1)
    parts = [offsets, distance.to(f1.dtype)]
    if fe.corr == "cosine_concat":
        parts += [f1e, g2]
    if fe.position:
        parts.append(xyz1.unsqueeze(2).expand(-1, -1, fe.k, -1).to(f1.dtype))
    return fe.mlp(torch.cat(parts, dim=-1)).max(dim=2).values


def use_reference(module: nn.Module) -> nn.Module:
    """``module`` with every set abstraction and flow embedding computed by the definitions above
    (and a network's frames encoded one pass each); returns it."""
    for m in module.modules():
        if isinstance(m, SetAbstraction):
            m.forward = types.MethodType(set_abstraction, m)
        elif isinstance(m, FlowEmbedding):
            m.forward = types.MethodType(flow_embedding, m)
        if hasattr(m, "stack_frames"):
            m.stack_frames = False
    return module
