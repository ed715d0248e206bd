"""Configuration of the deep odometry model and its training, with presets.

The ``paper`` preset is the architecture of the paper's Section 4.1 (``docs/deep.md`` lists the
choices the paper leaves open). ``4k2k`` expects the smaller sampling; ``6k`` has no ground
branch (its second non-ground layer keeps 1200 points so the layers after it are unchanged).
``small`` trains on a CPU in about half an hour; ``tiny`` in seconds (tests, demos).
No torch import here: configurations travel as plain dicts.

Both are configurations (:func:`kittiodom.config.configuration`), validated the same
way whether built in code, read back from a run's JSON (:meth:`ModelConfig.from_dict`,
:meth:`TrainConfig.from_dict`) or given as strings (:func:`train_config`, ``kittiodom train``).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, field
from typing import Any, Literal, get_args

from pydantic import PositiveInt

from kittiodom.config import Field, build_config, configuration
from kittiodom.errors import InputError

GROUP_SIZE = 32
"""Points per ball-query group; the paper does not say, PointNet++ uses 32."""


PresetName = Literal["paper", "4k2k", "6k", "small", "tiny"]
"""The model presets (:data:`PRESETS`)."""


@configuration
class SAConfig:
    """One set-abstraction layer: ``npoint`` FPS centres, ball ``radius`` (m), group size, MLP widths."""

    npoint: int = Field(ge=1)
    radius: float = Field(gt=0)
    nsample: int = Field(GROUP_SIZE, ge=1)
    mlp: tuple[PositiveInt, ...] = Field((64, 64, 64), min_length=1)


@configuration
class ModelConfig:
    """Sizes of the registration network. Defaults: the paper's model (``8k4k`` sampling)."""

    name: str = "paper"
    ground: SAConfig | None = field(default_factory=lambda: SAConfig(400, 4.0, GROUP_SIZE, (64, 96, 128)))
    """Ground branch (one SA layer); ``None`` for unsplit sampling (``6k``)."""
    nonground1: SAConfig = field(default_factory=lambda: SAConfig(1500, 0.5, GROUP_SIZE, (64, 80, 96)))
    nonground2: SAConfig = field(default_factory=lambda: SAConfig(800, 1.0, GROUP_SIZE, (112, 128, 128)))
    flow_k: int = Field(10, ge=1)
    flow_mlp: tuple[PositiveInt, ...] = Field((128, 128, 128), min_length=1)
    flow_corr: Literal["cosine", "cosine_concat"] = "cosine_concat"
    """``cosine`` ([offset, 1 − cos]) or ``cosine_concat`` ([offset, 1 − cos, f1, f2]); see layers."""
    flow_position: bool = True
    """Append the source point's coordinates to the embedding's input (not in the paper; without
    them rotation is not observable by the later layers, see ``docs/deep.md``)."""
    post: SAConfig = field(default_factory=lambda: SAConfig(300, 1.0, GROUP_SIZE, (128, 96, 64)))
    fc: int = Field(128, ge=1)
    keep_prob: float = Field(0.6, gt=0, le=1)
    """Dropout keep probability on the flattened features."""
    input_nonground: int | None = Field(8000, ge=1)
    """Non-ground points per cloud the model expects (``None``: any number ≥ nonground1.npoint)."""
    input_ground: int | None = Field(4000, ge=1)
    grouping: Literal["ball", "knn"] = "ball"
    """How every set abstraction groups points around its centres: ``ball`` (the first ``nsample``
    points within the radius, PointNet++; a sparse ball repeats its first member) or ``knn`` (the
    ``nsample`` nearest points, as many distinct ones at any density; the radius is then unused).
    Not in the paper: ``docs/deep.md``, conditioning."""
    def __post_init__(self) -> None:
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
        """Length of the feature vector the heads see: the post-SA features of all its points in FPS
        order, ``npoint × C`` (19200 for the paper)."""
        return self.post.npoint * self.post.mlp[-1]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: object = None) -> ModelConfig:
        """The configuration saved by :meth:`to_dict` (a checkpoint, ``run.json``), validated."""
        return build_config(cls, as_current(d, "model configuration", where), "model configuration")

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


RETIRED: dict[str, dict[str, Any]] = {
    "model configuration": {"head": "flatten"},
    "training configuration": {"crossfit": [], "later_prior": "chain", "augment_later": None, "keep_from": None},
}
"""Settings removed from kittiodom, with the value that made each a no-op: a saved configuration
(a run's ``run.json``, a checkpoint) that holds one at that value reads as without it."""

ADDED: dict[str, dict[str, Any]] = {
    "model configuration": {"grouping": "ball"},
    "training configuration": {"best_by": "loss"},
}
"""Settings added to kittiodom after runs were saved, with the value that is the behaviour before
them: a saved configuration without one reads as holding that value (so an older run resumes)."""


def as_current(values: dict[str, Any], owner: str, where: object = None) -> dict[str, Any]:
    """``values`` (a saved ``owner`` configuration, ``owner`` a key of :data:`RETIRED`) as this
    version reads it: without its retired settings, with each added one it lacks at its old
    behaviour (:data:`ADDED`); :class:`InputError` when a retired one is set to anything but its
    no-op value (the run used an experiment kittiodom no longer has)."""
    retired = RETIRED[owner]
    out = {}
    for key, value in values.items():
        if key not in retired:
            out[key] = value
        elif json.loads(json.dumps(value)) != retired[key]:
            raise InputError(f"{owner}: {key} = {value!r} is a setting kittiodom no longer has "
                             f"(only its no-op value {retired[key]!r} is read)", where)
    return {**ADDED[owner], **out}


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


assert set(PRESETS) == set(get_args(PresetName)), "PresetName must list PRESETS"


def preset(name: str) -> ModelConfig:
    """The model configuration called ``name`` (one of :data:`PRESETS`)."""
    if name not in PRESETS:
        raise InputError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]()


DEVICE_PATTERN = r"^(cpu|cuda(:\d+)?)$"
"""``cpu``, ``cuda`` or ``cuda:N``."""


@configuration
class TrainConfig:
    """Training of the hierarchical model (choices the paper leaves open are documented in docs/deep.md)."""

    preset: PresetName = "paper"
    """Model size (:data:`PRESETS`)."""
    iterations: int = Field(3, ge=1, le=20)
    """Hierarchical iterations (networks trained one after the other on the residual)."""
    loss: Literal["comp", "indiv"] = "comp"
    """``comp`` (one learned weight for rotation, one for translation) or ``indiv`` (one per output)."""
    labels: Literal["euler", "tmat"] = "euler"
    """``euler`` (normalized [α, β, γ, tx, ty, tz]) or ``tmat`` (the 12 numbers of the 3x4 matrix)."""
    best_by: Literal["loss", "rre", "rte", "displacement"] = "loss"
    """The validation figure that picks each iteration's ``best.pt``: ``loss`` (the normalized error
    ``‖Δrotation‖ + ‖Δtranslation‖``, the loss's own units), ``rre`` (mean rotation error, °, which
    yaw dominates, and with it the drift), ``rte`` (mean translation error, m) or
    ``displacement`` (mean ``RTE + 25 m·RRE``, m; ``validation.displacement_errors``). Without
    validation shards: the training error."""
    normalization: Literal["component", "shared"] = "component"
    """Label scaling: ``component`` divides each of the six numbers by its own standard deviation
    (the paper's reading); ``shared`` uses one for the three angles and one for the three
    translations, so the nearly constant pitch, roll, ty and tz (spreads of 0.14°, 1–2 cm) do not
    outweigh yaw and tx in the loss (docs/deep.md, ablation)."""
    epochs: int = Field(20, ge=1, le=100_000)
    """Epochs per iteration."""
    batch_size: int = Field(8, ge=1, le=4096)
    """Pairs per batch."""
    lr: float = Field(1e-3, gt=0, le=10)
    """Adam learning rate."""
    lr_step: int = Field(8, ge=1, le=100_000)
    """Epochs between learning-rate decays (step schedule)."""
    lr_gamma: float = Field(0.5, gt=0, le=1)
    """Learning-rate decay factor."""
    weight_decay: float = Field(0.0, ge=0, le=1)
    """Adam weight decay."""
    ohem_start: float = Field(0.5, gt=0, le=1)
    """Fraction of each batch kept by OHEM in the first epoch (the hardest examples)."""
    ohem_ramp: float = Field(0.5, ge=0, le=1)
    """Fraction of the epochs over which the kept fraction grows linearly to 1 (all examples)."""
    grad_clip: float = Field(10.0, ge=0, le=1e6)
    """Gradient-norm clipping (0: none)."""
    augment: float = Field(0.0, ge=0, le=10)
    """Scale of the on-the-fly motion augmentation (:mod:`kittiodom.estimators.deep.augment`): each
    pair's source is moved by a random rigid motion of up to ``√3 · augment · σ`` per component
    (σ: the labels' spread); 0: none."""
    seed: int = Field(0, ge=0, le=2**32 - 1)
    """Random seed."""
    init_from: str | None = None
    """Fine-tuning: a finished run folder (or ``pretrained[:NAME]``) of the same preset, sampling and
    label encoding; each iteration this run trains starts from that run's best weights (network and
    loss weights) of the same iteration instead of a random initialisation. None: from scratch."""
    init_iterations: int = Field(0, ge=0, le=20)
    """With ``init_from``: start only iterations 1..N from it (later ones from scratch); 0: every
    iteration the source has finished."""
    keep_iterations: int = Field(0, ge=0, le=20)
    """With ``init_from``: iterations 1..N *are* that run's best networks,
    copied as they are and not trained again; this run trains iterations N+1 and later on top of them (e.g. a
    new iteration 2 over the shipped iteration 1). 0: none kept."""
    amp: bool = True
    """Mixed precision (float16 autocast + gradient scaling); only used on CUDA."""
    num_workers: int = Field(0, ge=0, le=256)
    """DataLoader worker processes."""
    device: str = Field("cpu", pattern=DEVICE_PATTERN)
    """``cpu``, ``cuda`` or ``cuda:N``."""

    def __post_init__(self) -> None:
        if self.keep_iterations and self.init_from is None:
            raise InputError("keep_iterations needs --init-from (the run whose iterations are kept)")
        if self.keep_iterations >= self.iterations:
            raise InputError(f"keep_iterations={self.keep_iterations} leaves nothing to train with "
                             f"--iterations {self.iterations}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: object = None) -> TrainConfig:
        """The configuration saved by :meth:`to_dict` (``run.json``), validated."""
        return build_config(cls, as_current(d, "training configuration", where), "training configuration")


TRAIN_DEFAULTS: dict[str, dict[str, Any]] = {
    "paper": {"epochs": 40, "batch_size": 8, "lr_step": 10},
    "4k2k": {"epochs": 40, "batch_size": 8, "lr_step": 10},
    "6k": {"epochs": 40, "batch_size": 8, "lr_step": 10},
    "small": {"epochs": 12, "batch_size": 8, "lr_step": 5},
    "tiny": {"epochs": 4, "batch_size": 4, "lr_step": 3},
}
"""Per-preset defaults for options the user does not give."""


def train_config(preset_name: str = "paper", **values: Any) -> TrainConfig:
    """The :class:`TrainConfig` of a preset: :data:`TRAIN_DEFAULTS`, then ``values`` (``None`` ignored).

    ``values`` may be strings (``--param``, command-line options), values read from a file, or
    Python values; an invalid one raises :class:`InputError` naming it and its valid range.
    """
    merged = {"preset": preset_name, **TRAIN_DEFAULTS.get(preset_name, {})}
    merged.update({k: v for k, v in values.items() if v is not None})
    return build_config(TrainConfig, merged, "train")
