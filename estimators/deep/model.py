"""The Siamese registration network of the paper (Section 4.1).

Both frames pass through the same encoder: a ground branch (one set abstraction) and a
non-ground branch (two), concatenated along the points (1200 × 128 for the paper). A flow
embedding correlates source features with their k nearest target points; a final set
abstraction reduces to 300 × 64, which is flattened (19200), dropped out (keep 0.6) and fed to
two independent heads (FC 128 → 3 rotation, FC 128 → 3 translation). The outputs are
*normalized* label components (see :mod:`kittiodom.estimators.deep.loss`).

``backend`` (``auto`` or ``torch``) picks the layers' implementation (see
:mod:`kittiodom.estimators.deep.layers`); it is not part of the weights. For inference, a loaded
network is folded with :func:`~kittiodom.estimators.deep.layers.fold_batchnorm`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from kittiodom.estimators.deep.config import ModelConfig
from kittiodom.estimators.deep.layers import FlowEmbedding, SetAbstraction, configure_threads, set_backend


@dataclass
class Encoded:
    """One frame's points and features entering the flow embedding (PREF)."""

    xyz: torch.Tensor
    """(B, P, 3) ground centres first, then non-ground (metres, velodyne frame)."""
    features: torch.Tensor
    """(B, P, C)."""


def _head(in_features: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_features, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, out))


class OdometryNet(nn.Module):
    """Regresses the transform mapping the source cloud onto the target cloud.

    ``rotation_outputs`` is 3 for Euler labels, 9 for the ``tmat`` variant (rotation matrix
    entries); the translation head always has 3. Building one sets torch's CPU threads once per
    process (:func:`~kittiodom.estimators.deep.layers.configure_threads`, which respects a count
    the user chose).
    """

    def __init__(self, config: ModelConfig, rotation_outputs: int = 3, backend: str = "auto"):
        super().__init__()
        configure_threads()
        self.config = config
        c = config
        self.ground = (
            SetAbstraction(c.ground.npoint, c.ground.radius, c.ground.nsample, 0, c.ground.mlp) if c.split else None
        )
        self.sa1 = SetAbstraction(c.nonground1.npoint, c.nonground1.radius, c.nonground1.nsample, 0, c.nonground1.mlp)
        self.sa2 = SetAbstraction(
            c.nonground2.npoint, c.nonground2.radius, c.nonground2.nsample, self.sa1.out_channels, c.nonground2.mlp
        )
        width = self.sa2.out_channels
        self.flow = FlowEmbedding(c.flow_k, width, c.flow_mlp, c.flow_corr, c.flow_position)
        self.post = SetAbstraction(c.post.npoint, c.post.radius, c.post.nsample, self.flow.out_channels, c.post.mlp)
        self.dropout = nn.Dropout(p=1.0 - c.keep_prob)
        self.rotation_head = _head(c.flat_features, c.fc, rotation_outputs)
        self.translation_head = _head(c.flat_features, c.fc, 3)
        set_backend(self, backend)

    def set_backend(self, backend: str) -> OdometryNet:
        """Switch every layer to ``backend`` (``auto`` or ``torch``); returns the network."""
        return set_backend(self, backend)

    def encode(self, nonground: torch.Tensor, ground: torch.Tensor | None) -> Encoded:
        """Shared feature layers of one frame: (B, N, 3) [+ (B, M, 3)] → PREF."""
        xyz1, f1 = self.sa1(nonground)
        xyz2, f2 = self.sa2(xyz1, f1, fps_ordered=True)  # sa1's centres are an FPS sequence
        if self.ground is None:
            return Encoded(xyz2, f2)
        if ground is None or ground.shape[1] == 0:
            raise ValueError(f"model {self.config.name!r} has a ground branch but got no ground points")
        gx, gf = self.ground(ground)
        return Encoded(torch.cat([gx, xyz2], 1), torch.cat([gf, f2], 1))

    def forward(
        self,
        source_nonground: torch.Tensor,
        source_ground: torch.Tensor | None,
        target_nonground: torch.Tensor,
        target_ground: torch.Tensor | None,
        return_features: bool = False,
    ):
        """``(rotation (B, 3|9), translation (B, 3))``; with ``return_features`` also a dict
        ``{"PREF": (source Encoded, target Encoded), "POSF": (B, P, C), "FCLF": (B, flat)}``."""
        src = self.encode(source_nonground, source_ground)
        tgt = self.encode(target_nonground, target_ground)
        embedded = self.flow(src.xyz, src.features, tgt.xyz, tgt.features)
        _, reduced = self.post(src.xyz, embedded)
        flat = reduced.flatten(1)
        x = self.dropout(flat)
        rotation, translation = self.rotation_head(x), self.translation_head(x)
        if return_features:
            return rotation, translation, {"PREF": (src, tgt), "POSF": embedded, "FCLF": flat}
        return rotation, translation
