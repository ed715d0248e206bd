"""Configuration of the deep odometry model and its training, with presets.

The ``paper`` preset is the architecture of the paper's Section 4.1 (``docs/deep.md`` lists the
choices the paper leaves open). ``8k4k`` is the same as ``paper``; ``4k2k`` expects the smaller
sampling; ``6k`` has no ground branch (its second non-ground layer keeps 1200 points so the
layers after it are unchanged). ``small`` trains on a CPU in about half an hour; ``tiny`` in
seconds (tests, demos). No torch import here: configurations travel as plain dicts.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field
from typing import Any

from kittiodom.errors import InputError

GROUP_SIZE = 32
"""Points per ball-query group; the paper does not say, PointNet++ uses 32."""


@dataclass
class SAConfig:
    """One set-abstraction layer: ``npoint`` FPS centres, ball ``radius`` (m), group size, MLP widths."""

    npoint: int
    radius: float
    nsample: int = GROUP_SIZE
    mlp: tuple[int, ...] = (64, 64, 64)


@dataclass
class ModelConfig:
    """Sizes of the registration network. Defaults: the paper's ``8k4k`` model."""

    name: str = "paper"
    ground: SAConfig | None = field(default_factory=lambda: SAConfig(400, 4.0, GROUP_SIZE, (64, 96, 128)))
    """Ground branch (one SA layer); ``None`` for unsplit sampling (``6k``)."""
    nonground1: SAConfig = field(default_factory=lambda: SAConfig(1500, 0.5, GROUP_SIZE, (64, 80, 96)))
    nonground2: SAConfig = field(default_factory=lambda: SAConfig(800, 1.0, GROUP_SIZE, (112, 128, 128)))
    flow_k: int = 10
    flow_mlp: tuple[int, ...] = (128, 128, 128)
    flow_corr: str = "cosine_concat"
    """``cosine`` ([offset, 1 − cos]) or ``cosine_concat`` ([offset, 1 − cos, f1, f2]); see layers."""
    flow_position: bool = True
    """Append the source point's coordinates to the embedding's input (not in the paper; without
    them rotation is not observable by the later layers, see ``docs/deep.md``)."""
    post: SAConfig = field(default_factory=lambda: SAConfig(300, 1.0, GROUP_SIZE, (128, 96, 64)))
    fc: int = 128
    keep_prob: float = 0.6
    """Dropout keep probability on the flattened features."""
    input_nonground: int | None = 8000
    """Non-ground points per cloud the model expects (``None``: any number ≥ nonground1.npoint)."""
    input_ground: int | None = 4000

    def __post_init__(self) -> None:
        for name in ("ground", "nonground1", "nonground2", "post"):
            value = getattr(self, name)
            if isinstance(value, dict):
                value = dict(value)
                value["mlp"] = tuple(value["mlp"])
                setattr(self, name, SAConfig(**value))
            elif isinstance(value, SAConfig):
                value.mlp = tuple(value.mlp)
        self.flow_mlp = tuple(self.flow_mlp)
        if self.ground is not None and self.ground.mlp[-1] != self.nonground2.mlp[-1]:
            raise ValueError("ground and non-ground branches must end with the same width to be concatenated")
        if self.post.npoint > self.embedded_points:
            raise ValueError(f"post SA samples {self.post.npoint} of only {self.embedded_points} points")

    @property
    def split(self) -> bool:
        """True when the model takes separate ground / non-ground clouds."""
        return self.ground is not None

    @property
    def embedded_points(self) -> int:
        """Points per frame entering the flow embedding (1200 for the paper)."""
        return self.nonground2.npoint + (self.ground.npoint if self.ground is not None else 0)

    @property
    def flat_features(self) -> int:
        """Length of the flattened feature vector (19200 for the paper)."""
        return self.post.npoint * self.post.mlp[-1]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        return cls(**d)

    def check_sampling(self, sampling: dict[str, Any], where: object = None) -> None:
        """Raise :class:`InputError` unless clouds sampled as ``sampling`` (the shards' manifest
        ``{"name", "nonground", "ground", "split"}``) fit this model."""
        split = bool(sampling.get("split", True))
        label = sampling.get("name", "?")
        if split != self.split:
            need = "ground/non-ground split sampling (e.g. 8k4k)" if self.split else "unsplit sampling (6k)"
            raise InputError(f"model {self.name!r} needs {need}, but the data is sampled as {label!r}", where)
        counts = {"nonground": (self.input_nonground, self.nonground1.npoint)}
        if self.split:
            counts["ground"] = (self.input_ground, self.ground.npoint)
        for key, (expected, minimum) in counts.items():
            got = sampling.get(key)
            if expected is not None and got != expected:
                raise InputError(
                    f"model {self.name!r} expects {expected} {key} points per cloud, but the data is sampled as "
                    f"{label!r} with {got}",
                    where,
                )
            if got is not None and got < minimum:
                raise InputError(
                    f"model {self.name!r} samples {minimum} {key} points inside the network, but the data has only "
                    f"{got} ({label!r})",
                    where,
                )


def _paper(**changes: Any) -> ModelConfig:
    return dataclasses.replace(ModelConfig(), **changes)


def _small() -> ModelConfig:
    return ModelConfig(
        name="small",
        ground=SAConfig(128, 4.0, 16, (32, 48, 64)),
        nonground1=SAConfig(512, 1.0, 16, (32, 48, 64)),
        nonground2=SAConfig(256, 2.0, 16, (64, 64, 64)),
        flow_k=10,
        flow_mlp=(64, 64, 64),
        post=SAConfig(128, 2.0, 16, (64, 48, 32)),
        fc=128,
        input_nonground=None,
        input_ground=None,
    )


def _tiny() -> ModelConfig:
    return ModelConfig(
        name="tiny",
        ground=SAConfig(32, 4.0, 8, (16, 32)),
        nonground1=SAConfig(96, 2.0, 8, (16, 32)),
        nonground2=SAConfig(48, 3.0, 8, (32, 32)),
        flow_k=8,
        flow_mlp=(32, 32),
        post=SAConfig(16, 4.0, 8, (32, 16)),
        fc=32,
        keep_prob=0.9,
        input_nonground=None,
        input_ground=None,
    )


PRESETS = {
    "paper": lambda: _paper(),
    "8k4k": lambda: _paper(name="8k4k"),
    "4k2k": lambda: _paper(name="4k2k", input_nonground=4000, input_ground=2000),
    "6k": lambda: _paper(
        name="6k",
        ground=None,
        nonground2=SAConfig(1200, 1.0, GROUP_SIZE, (112, 128, 128)),
        input_nonground=6000,
        input_ground=None,
    ),
    "small": _small,
    "tiny": _tiny,
}


def preset(name: str) -> ModelConfig:
    """The model configuration called ``name`` (one of :data:`PRESETS`)."""
    if name not in PRESETS:
        raise InputError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]()


@dataclass
class TrainConfig:
    """Training of the hierarchical model (choices the paper leaves open are documented in docs/deep.md)."""

    preset: str = "paper"
    iterations: int = 3
    loss: str = "comp"
    """``comp`` (one learned weight for rotation, one for translation) or ``indiv`` (one per output)."""
    labels: str = "euler"
    """``euler`` (normalized [α, β, γ, tx, ty, tz]) or ``tmat`` (the 12 numbers of the 3x4 matrix)."""
    epochs: int = 20
    batch_size: int = 8
    lr: float = 1e-3
    lr_step: int = 8
    """Epochs between learning-rate decays (step schedule)."""
    lr_gamma: float = 0.5
    weight_decay: float = 0.0
    ohem_start: float = 0.5
    """Fraction of each batch kept by OHEM in the first epoch (the hardest examples)."""
    ohem_ramp: float = 0.5
    """Fraction of the epochs over which the kept fraction grows linearly to 1 (all examples)."""
    grad_clip: float = 10.0
    seed: int = 0
    amp: bool = True
    """Mixed precision (float16 autocast + gradient scaling); only used on CUDA."""
    num_workers: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.loss not in ("comp", "indiv"):
            raise InputError(f"--loss must be comp or indiv, not {self.loss!r}")
        if self.labels not in ("euler", "tmat"):
            raise InputError(f"--labels must be euler or tmat, not {self.labels!r}")
        if self.iterations < 1:
            raise InputError(f"--iterations must be at least 1, not {self.iterations}")
        if self.epochs < 1:
            raise InputError(f"--epochs must be at least 1, not {self.epochs}")
        if self.batch_size < 1:
            raise InputError(f"--batch-size must be at least 1, not {self.batch_size}")
        if not 0.0 < self.ohem_start <= 1.0:
            raise InputError(f"OHEM start fraction must be in (0, 1], not {self.ohem_start}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


TRAIN_DEFAULTS: dict[str, dict[str, Any]] = {
    "paper": {"epochs": 40, "batch_size": 8, "lr_step": 10},
    "8k4k": {"epochs": 40, "batch_size": 8, "lr_step": 10},
    "4k2k": {"epochs": 40, "batch_size": 8, "lr_step": 10},
    "6k": {"epochs": 40, "batch_size": 8, "lr_step": 10},
    "small": {"epochs": 12, "batch_size": 8, "lr_step": 5},
    "tiny": {"epochs": 4, "batch_size": 4, "lr_step": 3},
}
"""Per-preset defaults for options the user does not give."""
