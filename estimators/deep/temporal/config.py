"""Configuration of the temporal model and of its training (defaults: the paper's Section 4.3).

A *window* of ``window`` consecutive frames holds ``window − 1`` consecutive pairs; the model sees
the base's features of those pairs, oldest first, and predicts the transform of the **last** pair
``T_{i−1,i}``: every input of an estimate comes from frames up to ``i`` (causal, usable online).
No torch import here.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any, Literal

from kittiodom.config import Field, build_config, configuration
from kittiodom.validate import MAX_SEED

Level = Literal["fclf", "posf", "pref"]
"""Feature levels of the frozen registration model (paper Section 4.3):

- ``pref``: each frame's points and features before the flow embedding; the flow embedding, the
  post set abstraction and the flattening are re-learned inside the temporal model;
- ``posf``: the flow embedding's output (source points and features); the post set abstraction
  and the flattening are re-learned;
- ``fclf``: the flattened vector the registration heads see.
"""

LEVELS: tuple[str, ...] = ("fclf", "posf", "pref")


@configuration
class TemporalConfig:
    """Sizes of the temporal network (the paper's, except where noted)."""

    level: Level = "fclf"
    """Feature level of the frozen base the model reads."""
    window: int = Field(5, ge=2, le=64)
    """Frames per window (the paper's 5): ``window − 1`` consecutive pairs, the last one predicted."""
    fc: tuple[int, int] = (64, 128)
    """The two fully connected layers before the LSTM."""
    hidden: int = Field(64, ge=1, le=4096)
    """Hidden units of each direction of the two bidirectional LSTM layers."""
    lstm_layers: int = Field(2, ge=1, le=16)
    activation: Literal["softsign", "tanh"] = "softsign"
    """The LSTM's cell and output activation: ``softsign`` (the paper's) or ``tanh`` (torch's
    ``nn.LSTM``, cuDNN on CUDA)."""
    fc_out: int = Field(64, ge=1, le=4096)
    """The fully connected layer after the LSTM."""
    dropout: float = Field(0.4, ge=0, lt=1)
    """Dropout after each layer (the paper gives no rate; 0.4 is the base model's keep 0.6)."""
    init: Literal["base", "random"] = "base"
    """Start of the re-learned registration layers (``posf``, ``pref``): the base's trained weights
    or a fresh initialization (the paper does not say)."""

    @property
    def steps(self) -> int:
        """Pairs per window."""
        return self.window - 1

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TemporalConfig:
        return build_config(cls, d, "temporal model configuration")


@configuration
class TemporalTrainConfig:
    """Training of the temporal model; the loss family and OHEM are the registration model's."""

    epochs: int = Field(20, ge=1, le=100_000)
    batch_size: int = Field(32, ge=1, le=4096)
    """Windows per batch."""
    lr: float = Field(1e-3, gt=0, le=1)
    lr_step: int = Field(8, ge=1, le=100_000)
    lr_gamma: float = Field(0.5, gt=0, le=1)
    weight_decay: float = Field(0.0, ge=0)
    loss: Literal["comp", "indiv"] = "comp"
    ohem_start: float = Field(0.5, gt=0, le=1)
    ohem_ramp: float = Field(0.5, ge=0, le=1)
    grad_clip: float = Field(10.0, ge=0)
    run_length: int = Field(4, ge=1, le=4096)
    """Consecutive pairs an epoch keeps together (see ``features.epoch_order``): a batch's windows
    then share their pairs and the ``posf`` / ``pref`` fronts run once per distinct pair; 1: a
    plain shuffle."""
    seed: int = Field(0, ge=0, le=MAX_SEED)
    """Random seed (NumPy and torch seed with 32-bit words)."""
    device: str = Field("cpu", pattern=r"^(cpu|cuda(:\d+)?)$")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TemporalTrainConfig:
        return build_config(cls, d, "temporal training configuration")


def temporal_configs(values: dict[str, Any]) -> tuple[TemporalConfig, TemporalTrainConfig]:
    """Split ``values`` (strings from ``--param`` or Python values) between the two configurations."""
    from kittiodom.config import parameters

    model_keys = set(parameters(TemporalConfig))
    model = {k: v for k, v in values.items() if k in model_keys}
    train = {k: v for k, v in values.items() if k not in model_keys}
    if isinstance(model.get("fc"), str):
        model["fc"] = tuple(int(x) for x in model["fc"].replace("x", ",").split(",") if x.strip())
    return build_config(TemporalConfig, model, "train-temporal"), build_config(TemporalTrainConfig, train, "train-temporal")
