"""The estimator interface.

An estimator turns consecutive scans into frame-to-frame transforms. Pairwise estimators
implement :meth:`Estimator.register`; stateful pipelines (KISS-ICP, anything with a map)
override :meth:`Estimator.step`. All transforms are 4x4 float64 in the **velodyne frame**, and
``register(source, target)`` returns ``T`` that maps source points onto the target
(``x_target = T · x_source``); for source = frame i and target = frame i+1 that is the label
``T_{i,i+1}`` of ``docs/conventions.md``.

Third-party estimators subclass :class:`Estimator` and register the class under the
``kittiodom.estimators`` entry-point group::

    [project.entry-points."kittiodom.estimators"]
    my-method = "my_package.module:MyEstimator"
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from kittiodom.errors import InputError

InputKind = typing.Literal["raw", "cropped", "sampled", "none"]


@dataclass
class NoConfig:
    """An estimator without parameters."""


@dataclass
class Frame:
    """One scan handed to an estimator.

    ``points`` is (N, 4) float32 ``x y z reflectance`` in the velodyne frame (metres);
    ``timestamp`` in seconds.
    """

    index: int
    points: np.ndarray
    timestamp: float = 0.0


class Estimator:
    """Base class of every estimator.

    Subclasses set ``name``, ``description`` (one line), ``Config`` (a dataclass of parameters
    with defaults) and ``input_kind`` (what :meth:`preprocess` expects: the ``raw`` scan,
    ``cropped``, ``sampled`` clouds of ``kittiodom prepare``, or ``none`` for estimators that
    read no scans, such as ``file``).
    """

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    Config: ClassVar[type] = NoConfig
    input_kind: ClassVar[InputKind] = "raw"

    def __init__(self, config: Any | None = None):
        self.config = config if config is not None else self.Config()
        self._previous: Any = None
        self._last_T: np.ndarray | None = None
        self.current_frame: int | None = None
        """Index of the frame :meth:`step` is preprocessing (``None`` outside a sequence)."""

    # --- construction -------------------------------------------------------------------------

    @classmethod
    def parameters(cls) -> dict[str, tuple[type, Any]]:
        """``{name: (type, default)}`` of the configuration fields."""
        hints = typing.get_type_hints(cls.Config)
        out = {}
        for f in dataclasses.fields(cls.Config):
            default = (
                f.default
                if f.default is not dataclasses.MISSING
                else (f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
            )
            out[f.name] = (hints.get(f.name, str), default)
        return out

    @classmethod
    def from_params(cls, params: dict[str, str] | None = None) -> Estimator:
        """Build from ``key=value`` strings (``--param``), converting each to the field's type."""
        params = dict(params or {})
        known = cls.parameters()
        values = {}
        for key, raw in params.items():
            if key not in known:
                valid = ", ".join(f"{k} (default {v[1]!r})" for k, v in known.items()) or "none"
                raise InputError(f"unknown parameter {key!r} for estimator {cls.name!r}; valid: {valid}")
            values[key] = _convert(raw, known[key][0], key, cls.name)
        return cls(cls.Config(**values))

    def describe_config(self) -> dict[str, Any]:
        """The configuration as a JSON-serializable dict."""
        return jsonable(dataclasses.asdict(self.config)) if dataclasses.is_dataclass(self.config) else {}

    # --- work ---------------------------------------------------------------------------------

    def preprocess(self, points: np.ndarray) -> Any:
        """Turn an (N, 4) float32 velodyne scan into what :meth:`register` consumes."""
        return points

    def sampling_seed(self, seed: int) -> int | list[int]:
        """The FPS seed for the scan being preprocessed: per frame inside a sequence, exactly as
        ``kittiodom prepare`` seeds that frame (:func:`kittiodom.sampling.frame_seed`)."""
        if self.current_frame is None:
            return seed
        from kittiodom.sampling import frame_seed

        return frame_seed(seed, self.current_frame)

    def register(self, source: Any, target: Any, init: np.ndarray | None = None) -> np.ndarray:
        """4x4 ``T`` mapping ``source`` points onto ``target`` (velodyne frame, metres).

        ``source`` and ``target`` are outputs of :meth:`preprocess`; ``init`` an initial guess.
        """
        raise NotImplementedError(f"estimator {self.name!r} has no pairwise registration")

    def initial_guess(self) -> np.ndarray | None:
        """Initial guess for the next pair in a sequence; by default none (identity)."""
        return None

    def reset(self) -> None:
        """Forget all state: a new sequence starts."""
        self._previous = None
        self._last_T = None

    def step(self, frame: Frame) -> np.ndarray | None:
        """Consume the next frame of a sequence.

        Returns ``T_{prev,this}`` (maps the previous frame's points into this frame), or ``None``
        for the first frame. The default registers consecutive preprocessed scans pairwise.
        """
        self.current_frame = frame.index
        try:
            current = self.preprocess(frame.points)
        finally:
            self.current_frame = None
        previous, self._previous = self._previous, current
        if previous is None:
            return None
        T = self.register(previous, current, init=self.initial_guess())
        self._last_T = T
        return T


def _convert(raw: str, typ: Any, key: str, estimator: str) -> Any:
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if origin is typing.Literal:
        if raw not in [str(a) for a in args]:
            raise InputError(f"parameter {key}={raw!r} for {estimator!r}: choose one of {', '.join(map(str, args))}")
        return type(args[0])(raw) if not isinstance(args[0], str) else raw
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)) and type(None) in args:
        if raw.lower() in ("none", ""):
            return None
        typ = next(a for a in args if a is not type(None))
    try:
        if typ is bool:
            if raw.lower() in ("1", "true", "yes", "on"):
                return True
            if raw.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError(raw)
        if typ in (int, float, str):
            return typ(raw)
    except ValueError:
        raise InputError(f"parameter {key}={raw!r} for {estimator!r}: expected {typ.__name__}") from None
    return raw


def jsonable(value: Any) -> Any:
    """``value`` with numpy arrays and scalars turned into plain Python, other objects into str."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)
