"""The Siamese registration network of the paper (Section 4.1).

Both frames pass through the same encoder: a ground branch (one set abstraction) and a
non-ground branch (two), concatenated along the points (1200 × 128 for the paper). A flow
embedding correlates source features with their k nearest target points; a final set
abstraction reduces to 300 × 64, which is flattened (19200), dropped out (keep 0.6) and fed to
two independent heads (FC 128 → 3 rotation, FC 128 → 3 translation). The outputs are
*normalized* label components (see :mod:`kittiodom.estimators.deep.loss`).

For inference, a loaded network is folded with :func:`~kittiodom.estimators.deep.runtime.fold_batchnorm`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from kittiodom.estimators.deep.config import ModelConfig, SAConfig
from kittiodom.estimators.deep.layers import FlowEmbedding, SetAbstraction
from kittiodom.estimators.deep.runtime import configure_threads


@dataclass
class Plan:
    """Every index the network selects for one batch of pairs (:meth:`OdometryNet.plan`).

    They depend on the points' coordinates only, never on the weights, so they can be computed
    before the step that uses them (by another thread, while the previous step runs); the
    network given a plan computes the same numbers as without one.
    """

    encoder: dict[str, tuple[torch.Tensor, torch.Tensor]]
    """The set abstractions' (centres, groups) of both frames stacked (2B first axis: sources, then targets)."""
    flow: torch.Tensor
    """(B, P, k) the flow embedding's nearest target points of every source point."""
    post: tuple[torch.Tensor, torch.Tensor]
    """The final set abstraction's (centres, groups) over the source's embedded points."""


@dataclass
class Encoded:
    """One frame's points and features entering the flow embedding (PREF)."""

    xyz: torch.Tensor
    """(B, P, 3) ground centres first, then non-ground (metres, velodyne frame)."""
    features: torch.Tensor
    """(B, P, C)."""


def set_abstraction(config: ModelConfig, layer: SAConfig, in_channels: int) -> SetAbstraction:
    """The set abstraction ``layer`` of a model ``config`` (with its grouping)."""
    return SetAbstraction(layer.npoint, layer.radius, layer.nsample, in_channels, layer.mlp, grouping=config.grouping)


def flow_embedding(config: ModelConfig, in_channels: int) -> FlowEmbedding:
    """The flow embedding of a model ``config`` on features of ``in_channels``."""
    c = config
    return FlowEmbedding(c.flow_k, in_channels, c.flow_mlp, c.flow_corr, c.flow_position)


def _head(in_features: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_features, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, out))


class OdometryNet(nn.Module):
    """Regresses the transform mapping the source cloud onto the target cloud.

    ``rotation_outputs`` is 3 for Euler labels, 9 for the ``tmat`` variant (rotation matrix
    entries); the translation head always has 3. Building one sets torch's CPU threads once per
    process (:func:`~kittiodom.estimators.deep.runtime.configure_threads`, which respects a count
    the user chose).
    """

    stack_frames = True
    """Encode both frames of a pair in one pass when they have the same shape (False: one pass each)."""

    def __init__(self, config: ModelConfig, rotation_outputs: int = 3):
        super().__init__()
        configure_threads()
        self.config = config
        c = config
        self.ground = set_abstraction(c, c.ground, 0) if c.split else None
        self.sa1 = set_abstraction(c, c.nonground1, 0)
        self.sa2 = set_abstraction(c, c.nonground2, self.sa1.out_channels)
        self.flow = flow_embedding(c, self.sa2.out_channels)
        self.post = set_abstraction(c, c.post, self.flow.out_channels)
        self.dropout = nn.Dropout(p=1.0 - c.keep_prob)
        self.rotation_head = _head(c.flat_features, c.fc, rotation_outputs)
        self.translation_head = _head(c.flat_features, c.fc, 3)

    def _check_ground(self, ground: torch.Tensor | None) -> None:
        if self.ground is not None and (ground is None or ground.shape[1] == 0):
            raise ValueError(f"model {self.config.name!r} has a ground branch but got no ground points")

    def select(self, nonground: torch.Tensor, ground: torch.Tensor | None) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """Index selection (centres, groups) of the encoder's set abstractions for clouds (B, N, 3) [+ (B, M, 3)]."""
        self._check_ground(ground)
        sel = {"sa1": self.sa1.select(nonground)}
        sel["sa2"] = self.sa2.select(sel["sa1"][0], fps_ordered=True)
        if self.ground is not None:
            sel["ground"] = self.ground.select(ground)
        return sel

    def encode(
        self, nonground: torch.Tensor, ground: torch.Tensor | None, selection: dict | None = None
    ) -> Encoded:
        """Shared feature layers of one frame: (B, N, 3) [+ (B, M, 3)] → PREF (``selection``: from :meth:`select`)."""
        sel = selection or {}
        xyz1, f1 = self.sa1(nonground, selection=sel.get("sa1"))
        xyz2, f2 = self.sa2(xyz1, f1, fps_ordered=True, selection=sel.get("sa2"))  # sa1's centres are an FPS sequence
        if self.ground is None:
            return Encoded(xyz2, f2)
        self._check_ground(ground)
        gx, gf = self.ground(ground, selection=sel.get("ground"))
        return Encoded(torch.cat([gx, xyz2], 1), torch.cat([gf, f2], 1))

    def _batch_statistics(self) -> bool:
        return any(m.training for m in self.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm))

    def _stackable(self, src_ng, src_g, tgt_ng, tgt_g) -> bool:
        return self.stack_frames and src_ng.shape == tgt_ng.shape and (
            (src_g is None and tgt_g is None) or (src_g is not None and tgt_g is not None and src_g.shape == tgt_g.shape)
        )

    @torch.no_grad()
    def plan(self, source_nonground, source_ground, target_nonground, target_ground) -> Plan:
        """Every index :meth:`forward` would select for these clouds (same-shaped frames), as a
        :class:`Plan` to give to :meth:`forward`."""
        if not self._stackable(source_nonground, source_ground, target_nonground, target_ground):
            raise ValueError("a plan needs frames of the same shape")
        B = source_nonground.shape[0]
        ng = torch.cat([source_nonground, target_nonground])
        g = None if source_ground is None else torch.cat([source_ground, target_ground])
        sel = self.select(ng, g)
        xyz = sel["sa2"][0] if self.ground is None else torch.cat([sel["ground"][0], sel["sa2"][0]], 1)
        src, tgt = xyz[:B], xyz[B:]
        return Plan(sel, self.flow.select(src, tgt), self.post.select(src))

    def _encode_both(self, src_ng, src_g, tgt_ng, tgt_g, plan: Plan | None = None) -> tuple[Encoded, Encoded]:
        """Both frames' PREF. With the fast layers and same-shaped frames, the frames are stacked
        along the batch: at inference the whole encoder runs once; in training (batch norm
        statistics are per frame, as in separate passes) only the index selection is shared."""
        if not self._stackable(src_ng, src_g, tgt_ng, tgt_g):
            return self.encode(src_ng, src_g), self.encode(tgt_ng, tgt_g)
        B = src_ng.shape[0]
        if plan is None and not self._batch_statistics():
            ng = torch.cat([src_ng, tgt_ng])
            g = None if src_g is None else torch.cat([src_g, tgt_g])
            both = self.encode(ng, g)
            return (Encoded(both.xyz[:B], both.features[:B]), Encoded(both.xyz[B:], both.features[B:]))
        if plan is None:
            ng = torch.cat([src_ng, tgt_ng])
            sel = self.select(ng, None if src_g is None else torch.cat([src_g, tgt_g]))
        else:
            sel = plan.encoder
        halves = [{k: (c[part], i[part]) for k, (c, i) in sel.items()} for part in (slice(0, B), slice(B, None))]
        return self.encode(src_ng, src_g, halves[0]), self.encode(tgt_ng, tgt_g, halves[1])

    def forward(
        self,
        source_nonground: torch.Tensor,
        source_ground: torch.Tensor | None,
        target_nonground: torch.Tensor,
        target_ground: torch.Tensor | None,
        return_features: bool = False,
        plan: Plan | None = None,
    ):
        """``(rotation (B, 3|9), translation (B, 3))``; with ``return_features`` also a dict
        ``{"PREF": (source Encoded, target Encoded), "POSF": (B, P, C), "FCLF": (B, flat)}``.
        ``plan``: :meth:`plan` of these clouds, computed beforehand (the same result, without
        selecting indices here)."""
        src, tgt = self._encode_both(source_nonground, source_ground, target_nonground, target_ground, plan)
        embedded = self.flow(src.xyz, src.features, tgt.xyz, tgt.features, None if plan is None else plan.flow)
        _, reduced = self.post(src.xyz, embedded, selection=None if plan is None else plan.post)
        flat = reduced.flatten(1)
        x = self.dropout(flat)
        rotation, translation = self.rotation_head(x), self.translation_head(x)
        if return_features:
            return rotation, translation, {"PREF": (src, tgt), "POSF": embedded, "FCLF": flat}
        return rotation, translation
