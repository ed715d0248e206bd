"""The temporal network (paper Section 4.3, Figure "Temporal model").

Per pair of the window, a *front* turns the frozen base's features into one vector: the base's
flattened vector as it is (``fclf``), or the re-learned post set abstraction (``posf``), or the
re-learned flow embedding and post set abstraction (``pref``). Then, per pair: FC 64, FC 128;
over the window: two bidirectional LSTM layers (64 hidden units a direction, softsign
activations); at the window's last pair: FC 64 and two heads of 3 (rotation, translation).
Batch norm and dropout follow every layer except the heads.

torch's ``nn.LSTM`` has ``tanh`` built in, so the softsign LSTM is written here
(:class:`SoftsignLSTM`, the standard LSTM equations with softsign in place of tanh);
``activation=tanh`` uses ``nn.LSTM`` itself.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from kittiodom.estimators.deep.config import ModelConfig
from kittiodom.estimators.deep.model import OdometryNet, flow_embedding, set_abstraction
from kittiodom.estimators.deep.temporal.config import TemporalConfig


class SoftsignLSTM(nn.Module):
    """A (bidirectional, multi-layer) LSTM whose candidate and output activations are softsign.

    ``i, f, o = σ(·)``, ``g = softsign(·)``, ``c' = f·c + i·g``, ``h' = o·softsign(c')``.
    Input (B, S, in) batch first; output (B, S, hidden · directions).
    """

    def __init__(self, input_size: int, hidden: int, layers: int = 2, bidirectional: bool = True, dropout: float = 0.0):
        super().__init__()
        self.hidden, self.layers, self.directions = hidden, layers, 2 if bidirectional else 1
        self.inputs = nn.ModuleList()
        self.recurrent = nn.ModuleList()
        for layer in range(layers):
            size = input_size if layer == 0 else hidden * self.directions
            for _ in range(self.directions):
                self.inputs.append(nn.Linear(size, 4 * hidden))
                self.recurrent.append(nn.Linear(hidden, 4 * hidden, bias=False))
        self.dropout = nn.Dropout(dropout)

    def _direction(self, k: int, x: torch.Tensor, reverse: bool) -> torch.Tensor:
        B, S, _ = x.shape
        gates_x = self.inputs[k](x)  # (B, S, 4H): the input part of every step at once
        h = x.new_zeros(B, self.hidden)
        c = x.new_zeros(B, self.hidden)
        out = [None] * S
        steps = range(S - 1, -1, -1) if reverse else range(S)
        for t in steps:
            i, f, g, o = (gates_x[:, t] + self.recurrent[k](h)).chunk(4, dim=1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * nn.functional.softsign(g)
            h = torch.sigmoid(o) * nn.functional.softsign(c)
            out[t] = h
        return torch.stack(out, dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in range(self.layers):
            if layer:
                x = self.dropout(x)
            k = layer * self.directions
            parts = [self._direction(k + d, x, reverse=d == 1) for d in range(self.directions)]
            x = torch.cat(parts, dim=2)
        return x


def _block(in_features: int, out_features: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_features, out_features), nn.BatchNorm1d(out_features), nn.ReLU(inplace=True),
                         nn.Dropout(dropout))


class TemporalNet(nn.Module):
    """The temporal model over ``config.steps`` pairs; predicts the last pair's normalized label.

    ``base`` (the trained registration network, unfolded) gives the re-learned layers their start
    when ``config.init == "base"``; it is not kept.
    """

    def __init__(self, config: TemporalConfig, base_config: ModelConfig, rotation_outputs: int = 3,
                 base: OdometryNet | None = None):
        super().__init__()
        self.config, self.base_config = config, base_config
        c, b = config, base_config
        take = config.init == "base" and base is not None
        if c.level == "pref":
            width = b.nonground2.mlp[-1]
            self.flow = copy.deepcopy(base.flow) if take else flow_embedding(b, width)
        if c.level in ("pref", "posf"):
            self.post = copy.deepcopy(base.post) if take else set_abstraction(b, b.post, b.flow_mlp[-1])
        for name in ("flow", "post"):  # copies of the frozen base's layers learn again
            if hasattr(self, name):
                getattr(self, name).requires_grad_(True)
        self.fc = nn.Sequential(_block(b.flat_features, c.fc[0], c.dropout), _block(c.fc[0], c.fc[1], c.dropout))
        if c.activation == "softsign":
            self.lstm = SoftsignLSTM(c.fc[1], c.hidden, c.lstm_layers, True, c.dropout)
        else:
            self.lstm = nn.LSTM(c.fc[1], c.hidden, c.lstm_layers, batch_first=True, bidirectional=True,
                                dropout=c.dropout if c.lstm_layers > 1 else 0.0)
        self.lstm_out = nn.Sequential(nn.BatchNorm1d(2 * c.hidden), nn.Dropout(c.dropout))
        self.fc_out = _block(2 * c.hidden, c.fc_out, c.dropout)
        self.rotation_head = nn.Linear(c.fc_out, rotation_outputs)
        self.translation_head = nn.Linear(c.fc_out, 3)

    def step_vectors(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The front: one vector (B, S, flat) per pair of each window (see :meth:`front`)."""
        return self.front(inputs)[inputs["index"]]

    def front(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        """One vector (U, flat) per distinct pair of a batch.

        ``inputs["index"]`` (B, S) points every window's pairs into the ``U`` distinct pairs whose
        level inputs follow: ``fclf``: ``{"fclf": (U, flat)}``; ``posf``: ``{"xyz": (U, P, 3),
        "features": (U, P, C)}`` (the source points, metres, and the flow embedding's features);
        ``pref``: ``{"src_xyz", "src_features", "tgt_xyz", "tgt_features"}`` (each frame before
        the flow embedding). The front runs once per distinct pair.
        """
        level = self.config.level
        if level == "fclf":
            vectors = inputs["fclf"]
        else:
            xyz = inputs["xyz"] if level == "posf" else inputs["src_xyz"]
            if level == "posf":
                embedded = inputs["features"]
            else:
                embedded = self.flow(xyz, inputs["src_features"], inputs["tgt_xyz"], inputs["tgt_features"])
            _, reduced = self.post(xyz, embedded)
            vectors = reduced.flatten(1)  # what the base's heads see
        return vectors

    def forward(self, inputs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(rotation (B, 3|9), translation (B, 3))`` for the last pair of each window."""
        x = self.fc(self.front(inputs))[inputs["index"]]  # per distinct pair, then (B, S, 128)
        x = self.lstm(x)
        if isinstance(x, tuple):  # nn.LSTM returns (output, state)
            x = x[0]
        x = self.fc_out(self.lstm_out(x[:, -1]))
        return self.rotation_head(x), self.translation_head(x)

    def trainable_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)
