"""The estimator interface, trajectory sources, and the one configuration mechanism.

An :class:`Estimator` turns consecutive scans into frame-to-frame transforms; its result for one
pair is a :class:`Registration` (modelled on Open3D's ``registration_icp`` result:
``transformation``, ``fitness``, ``inlier_rmse``). All transforms are 4x4 float64 in the
**velodyne frame**, and ``register(source, target)`` returns ``T`` that maps source points onto
the target (``x_target = T · x_source``); for source = frame i and target = frame i+1 that is the
label ``T_{i,i+1}`` of ``docs/conventions.md``.

What an estimator can do is declared, not probed: ``pairwise = True`` (the default) means
:meth:`Estimator.register` aligns two independent scans and the default :meth:`Estimator.step`
registers consecutive scans pairwise; ``pairwise = False`` marks a sequence pipeline (a map, a
motion model: KISS-ICP) that overrides :meth:`Estimator.step` and :meth:`Estimator.reset` and
cannot register two independent scans.

A :class:`TrajectorySource` is not an estimator: it reads trajectories that already exist
(``file:DIR``) and is found by name through the same registry.

Parameters of both, and of training, are **configurations**: classes decorated with
:func:`configuration` (validated pydantic dataclasses). The same validation runs whether the
values come from ``--param key=value`` strings, from a file (:func:`read_params`, a run's JSON)
or from code (``ICPConfig(voxel_size=0.5)``); an invalid value raises
:class:`~kittiodom.errors.InputError` with one line naming the parameter and its valid range.

Third-party estimators subclass :class:`Estimator` (or :class:`TrajectorySource`) and register the
class under the ``kittiodom.estimators`` entry-point group::

    [project.entry-points."kittiodom.estimators"]
    my-method = "my_package.module:MyEstimator"
"""

from __future__ import annotations

import dataclasses
import functools
import json
import operator
import time
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Self

import numpy as np
import pydantic
from pydantic import ConfigDict, Field, TypeAdapter, ValidationError

from kittiodom.errors import InputError
from kittiodom.provenance import jsonable

if TYPE_CHECKING:
    from kittiodom.dataset import Sequence
    from kittiodom.trajectory import Trajectory

__all__ = [
    "CONFIG_RULES", "Estimator", "Field", "Frame", "NoConfig", "Parameter", "Registration", "TrajectorySource",
    "build_config", "configuration", "parameters", "read_params",
]

# --- configuration ------------------------------------------------------------------------------

CONFIG_RULES = ConfigDict(extra="forbid", allow_inf_nan=False, use_attribute_docstrings=True)
"""Every configuration: unknown keys are refused, floats must be finite, and the docstring under a
field is its description (``kittiodom estimators --verbose``)."""

_NONE_WORDS = ("none", "null", "")


def configuration(cls: type | None = None, /, *, frozen: bool = True):
    """Class decorator: ``cls`` becomes a configuration, a pydantic dataclass under :data:`CONFIG_RULES`.

    Declare ranges with ``Field`` (``voxel_size: float = Field(0.3, gt=0)``) and choices with
    ``Literal``; cross-field checks go in ``__post_init__`` and raise ``ValueError``. Building one
    with invalid values (from code too) raises :class:`InputError` with one line.
    """

    def wrap(c: type) -> type:
        dc = pydantic.dataclasses.dataclass(c, config=CONFIG_RULES, frozen=frozen)
        validated_init = dc.__init__

        @functools.wraps(validated_init)
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            try:
                validated_init(self, *args, **kwargs)
            except ValidationError as exc:
                raise config_error(type(self), exc, type(self).__name__) from None

        dc.__init__ = __init__
        return dc

    return wrap if cls is None else wrap(cls)


@configuration
class NoConfig:
    """A component without parameters."""


@dataclass(frozen=True)
class Parameter:
    """One configuration field, as ``kittiodom estimators --verbose`` lists it."""

    name: str
    type: str
    """``float``, ``int``, ``bool``, ``str``, or the choices ``a|b``."""
    default: Any
    range: str = ""
    """The constraint on the value, e.g. ``> 0``, ``>= 1``, ``> 0, <= 1`` (empty: any value of the type)."""
    optional: bool = False
    """``none`` is accepted."""
    doc: str = ""
    checked: bool = True
    """Declared by a :func:`configuration` (ranges and finiteness enforced); ``False`` for a plain dataclass."""

    @property
    def choices(self) -> tuple[str, ...]:
        return tuple(self.type.split("|")) if "|" in self.type else ()

    @property
    def valid(self) -> str:
        """The valid values in words: ``a finite number > 0``, ``one of a, b``, ``an integer >= 1 or none``."""
        if self.choices:
            text = "one of " + ", ".join(self.choices)
        else:
            number = "a finite number" if self.checked else "a number"
            text = {"float": number, "int": "an integer", "bool": "true or false", "str": "a string"}.get(
                self.type, f"a {self.type}")
            text += f" {self.range}" if self.range else ""
        return text + (" or none" if self.optional else "")


def _is_pydantic_dataclass(cls: type) -> bool:
    return isinstance(cls, type) and hasattr(cls, "__pydantic_fields__")


def _strip_optional(annotation: Any) -> tuple[Any, bool]:
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) < len(typing.get_args(annotation)):
            return (args[0] if len(args) == 1 else functools.reduce(operator.or_, args)), True
    return annotation, False


def _type_name(annotation: Any) -> str:
    if typing.get_origin(annotation) is typing.Literal:
        return "|".join(str(a) for a in typing.get_args(annotation))
    if typing.get_origin(annotation) is typing.Annotated:
        return _type_name(typing.get_args(annotation)[0])
    if isinstance(annotation, type):
        return annotation.__name__
    return str(annotation).replace("typing.", "")


_BOUNDS = (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="), ("min_length", "length >="), ("max_length", "length <="))


def _range_text(metadata: list[Any]) -> str:
    parts = []
    for item in metadata:
        for attr, symbol in _BOUNDS:
            value = getattr(item, attr, None)
            if value is not None:
                parts.append(f"{symbol} {value:g}" if isinstance(value, float) else f"{symbol} {value}")
        pattern = getattr(item, "pattern", None)
        if pattern:
            parts.append(f"matching {pattern}")
    return ", ".join(parts)


def _description(cls: type, name: str) -> str:
    for base in cls.__mro__:  # pydantic keeps an attribute docstring on the class that declares the field
        info = vars(base).get("__pydantic_fields__", {}).get(name)
        if info is not None and info.description:
            return " ".join(info.description.split())
    return ""


def parameters(config_cls: type) -> dict[str, Parameter]:
    """The fields of a configuration (or of a plain dataclass) as :class:`Parameter` records, in order."""
    out: dict[str, Parameter] = {}
    if _is_pydantic_dataclass(config_cls):
        for name, info in config_cls.__pydantic_fields__.items():
            annotation, optional = _strip_optional(info.annotation)
            default = info.get_default(call_default_factory=True)
            out[name] = Parameter(name, _type_name(annotation), default, _range_text(info.metadata), optional,
                                  _description(config_cls, name))
    elif dataclasses.is_dataclass(config_cls):
        hints = typing.get_type_hints(config_cls)
        for f in dataclasses.fields(config_cls):
            annotation, optional = _strip_optional(hints.get(f.name, str))
            default = f.default if f.default is not dataclasses.MISSING else (
                f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
            out[f.name] = Parameter(f.name, _type_name(annotation), default, "", optional, checked=False)
    return out


@functools.cache
def _adapter(config_cls: type) -> TypeAdapter:
    return TypeAdapter(config_cls)


def _field_parameter(config_cls: type, loc: tuple) -> Parameter | None:
    """The :class:`Parameter` at ``loc`` (``("ground", "radius")`` descends into nested configurations)."""
    cls: Any = config_cls
    param = None
    for part in loc:
        if not isinstance(part, str) or not isinstance(cls, type):
            return None
        param = parameters(cls).get(part)
        if param is None:
            return None
        annotation = (cls.__pydantic_fields__[part].annotation if _is_pydantic_dataclass(cls) else None)
        cls = _strip_optional(annotation)[0] if annotation is not None else None
    return param


def _reason(message: str) -> str:
    message = message.removeprefix("Value error, ").removeprefix("Assertion failed, ")
    return message[:1].lower() + message[1:]


def config_error(config_cls: type, exc: ValidationError, owner: str) -> InputError:
    """One-line :class:`InputError` for a failed validation of ``config_cls`` (``owner`` prefixes it)."""
    parts = []
    for err in exc.errors(include_url=False):
        loc = tuple(err["loc"])
        key = ".".join(str(p) for p in loc)
        if err["type"] == "unexpected_keyword_argument":
            parts.append(_unknown(config_cls, key))
            continue
        if not loc:
            parts.append(_reason(err["msg"]))
            continue
        param = _field_parameter(config_cls, loc)
        value = err.get("input")
        if param is not None and param.choices:
            parts.append(f"invalid {key}={value!r}: choose one of {', '.join(param.choices)}")
        elif err["type"] == "missing" or err["type"] == "missing_argument":
            parts.append(f"{key} is required" + (f" ({param.valid})" if param else ""))
        elif param is not None:
            parts.append(f"invalid {key}={value!r}: {key} must be {param.valid}")
        else:
            parts.append(f"invalid {key}={value!r} ({_reason(err['msg'])})")
    return InputError(" ".join(f"{owner}: {'; '.join(parts)}".split()))


def _unknown(config_cls: type, key: str) -> str:
    known = parameters(config_cls)
    valid = ", ".join(f"{p.name} (default {p.default!r})" for p in known.values()) or "none"
    return f"unknown parameter {key!r}; valid: {valid}"


def build_config(config_cls: type, values: Mapping[str, Any] | None = None, owner: str | None = None) -> Any:
    """A ``config_cls`` instance from ``values``: ``--param`` strings, values read from a file, or Python values.

    Strings are converted to the field types (numbers, ``true``/``false``, a ``Literal`` choice,
    ``none`` for optional fields); nested configurations may be given as dicts. Any invalid or
    unknown key raises :class:`InputError` (one line, prefixed with ``owner``).
    """
    owner = owner or config_cls.__name__
    values = dict(values or {})
    known = parameters(config_cls)
    for key in values:
        if key not in known:
            raise InputError(f"{owner}: {_unknown(config_cls, key)}")
    for key, value in values.items():
        if isinstance(value, str) and known[key].optional and value.strip().lower() in _NONE_WORDS:
            values[key] = None
    try:
        return _adapter(config_cls).validate_python(values)
    except ValidationError as exc:
        raise config_error(config_cls, exc, owner) from None


def read_params(path: str | Path) -> dict[str, Any]:
    """Parameters from a file: a JSON object (``.json``) or a TOML table (``.toml``), ``{name: value}``."""
    p = Path(path)
    if not p.is_file():
        raise InputError("parameter file not found", p)
    try:
        if p.suffix.lower() == ".toml":
            import tomllib

            data = tomllib.loads(p.read_text())
        else:
            data = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"unreadable parameter file ({' '.join(str(exc).split())})", p) from None
    if not isinstance(data, dict):
        raise InputError("a parameter file holds one object {name: value}", p)
    return data


# --- components ---------------------------------------------------------------------------------


class Configurable:
    """What estimators and trajectory sources share: a name, a configuration and the ways to build one.

    Subclasses set ``name``, ``description`` (one line), ``Config`` (a :func:`configuration`;
    a plain dataclass also works, without ranges) and, where ``NAME:ARG`` makes sense,
    ``spec_param`` (the field that ``ARG`` fills).
    """

    kind: ClassVar[str] = "component"
    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    Config: ClassVar[type] = NoConfig
    spec_param: ClassVar[str | None] = None
    """The configuration field that ``NAME:ARG`` fills (``file:DIR`` → ``dir``), or ``None``."""

    def __init__(self, config: Any | None = None):
        if config is None:
            config = self.Config()
        elif isinstance(config, Mapping):
            config = self.build_config(config)
        self.config = config

    @classmethod
    def parameters(cls) -> dict[str, Parameter]:
        """The configuration's fields: type, default, range, description."""
        return parameters(cls.Config)

    @classmethod
    def build_config(cls, params: Mapping[str, Any] | None = None) -> Any:
        """A validated ``Config`` from strings, file values or Python values (see :func:`build_config`)."""
        return build_config(cls.Config, params, f"{cls.kind} {cls.name!r}")

    @classmethod
    def from_params(cls, params: Mapping[str, Any] | None = None) -> Self:
        """Build from ``--param`` strings (or values read from a file)."""
        return cls(cls.build_config(params))

    def describe_config(self) -> dict[str, Any]:
        """The configuration as a JSON-serializable dict."""
        described = jsonable(self.config)
        return described if isinstance(described, dict) else {}


@dataclass
class Frame:
    """One scan handed to an estimator.

    ``points`` is (N, 4) float32 ``x y z reflectance`` in the velodyne frame (metres);
    ``timestamp`` in seconds.
    """

    index: int
    points: np.ndarray
    timestamp: float = 0.0


@dataclass(frozen=True, eq=False)
class Registration:
    """The result of registering one pair (after Open3D's ``RegistrationResult``)."""

    transformation: np.ndarray
    """4x4 float64 ``T`` mapping source points onto the target (velodyne frame, metres); read-only."""
    fitness: float | None = None
    """Share of source points with a correspondence (Open3D's ``fitness``), where the method has one."""
    inlier_rmse: float | None = None
    """RMS distance of the correspondences, metres, where the method has one."""
    seconds: float | None = None
    """Wall-clock seconds of the registration (``step`` fills it in when the method does not)."""
    info: dict[str, Any] = field(default_factory=dict)
    """Method-specific details (JSON-serializable through :func:`kittiodom.provenance.jsonable`)."""

    def __post_init__(self) -> None:
        T = np.array(self.transformation, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"returned a transformation of shape {T.shape}, not 4x4")
        T.flags.writeable = False
        object.__setattr__(self, "transformation", T)
        for name in ("fitness", "inlier_rmse", "seconds"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, float(value))
        object.__setattr__(self, "info", dict(self.info))


class Estimator(Configurable):
    """Base class of every estimator.

    Subclasses set ``name``, ``description``, ``Config`` and ``pairwise``, and implement
    :meth:`register` (pairwise) or :meth:`step` and :meth:`reset` (``pairwise = False``).
    :meth:`preprocess` turns the raw (N, 4) scan into what they consume. The base keeps the pairing
    state of the default :meth:`step` to itself; subclasses read it through :attr:`previous_input`
    and :attr:`last_registration` and clear it with ``super().reset()``.
    """

    kind = "estimator"
    pairwise: ClassVar[bool] = True
    """True: :meth:`register` aligns two independent scans. False: a sequence pipeline (a map, a
    motion model) that implements :meth:`step`; ``kittiodom register`` refuses it."""
    min_frames: int = 1
    """Fewest frames of a sequence the estimator can run on (a temporal model: its window);
    ``run_sequence`` refuses shorter sequences with one line."""

    def __init__(self, config: Any | None = None):
        super().__init__(config)
        self.current_frame: int | None = None
        """Index of the frame :meth:`step` is preprocessing (``None`` outside a sequence)."""
        self.__previous: Any = None
        self.__has_previous = False
        self.__last: Registration | None = None

    @classmethod
    def declaration_problem(cls) -> str | None:
        """Why the class's declarations do not fit its methods (``None`` when they do)."""
        if cls.pairwise and cls.register is Estimator.register:
            return "it declares pairwise = True but does not implement register()"
        if not cls.pairwise and cls.step is Estimator.step:
            return "it declares pairwise = False (a sequence pipeline) but does not implement step()"
        return None

    # --- state the base keeps, read-only for subclasses -----------------------------------------

    @property
    def previous_input(self) -> Any:
        """The preprocessed previous scan of the default :meth:`step` (``None`` after :meth:`reset`)."""
        return self.__previous

    @property
    def last_registration(self) -> Registration | None:
        """The last :class:`Registration` the default :meth:`step` returned (``None`` after :meth:`reset`)."""
        return self.__last

    # --- work ---------------------------------------------------------------------------------

    def preprocess(self, points: np.ndarray) -> Any:
        """Turn an (N, 4) float32 velodyne scan into what :meth:`register` consumes."""
        return points

    def _preprocess_frame(self, frame: Frame) -> Any:
        """:meth:`preprocess` of ``frame.points`` with :attr:`current_frame` set (per-frame sampling seeds)."""
        self.current_frame = frame.index
        try:
            return self.preprocess(frame.points)
        finally:
            self.current_frame = None

    def sampling_seed(self, seed: int) -> int | list[int]:
        """The FPS seed for the scan being preprocessed: per frame inside a sequence, exactly as
        ``kittiodom prepare`` seeds that frame (:func:`kittiodom.sampling.frame_seed`)."""
        if self.current_frame is None:
            return seed
        from kittiodom.sampling import frame_seed

        return frame_seed(seed, self.current_frame)

    def register(self, source: Any, target: Any, init: np.ndarray | None = None) -> Registration:
        """Register ``source`` onto ``target`` (outputs of :meth:`preprocess`); ``init`` is a guess of ``T``.

        Only for ``pairwise`` estimators; check :attr:`pairwise` rather than calling it to find out.
        """
        raise NotImplementedError(
            f"estimator {self.name!r} is a sequence pipeline (pairwise = False): it registers scans only in sequence"
            if not self.pairwise else f"estimator {self.name!r} does not implement register()"
        )

    def initial_guess(self) -> np.ndarray | None:
        """Initial guess for the next pair in a sequence; by default none (identity)."""
        return None

    def reset(self) -> None:
        """Forget all state: a new sequence starts. Subclasses with state of their own call ``super().reset()``."""
        self.__previous = None
        self.__has_previous = False
        self.__last = None

    def step(self, frame: Frame) -> Registration | None:
        """Consume the next frame of a sequence.

        Returns the registration of the previous frame onto this one (``T_{prev,this}``), or
        ``None`` for the first frame. The default preprocesses each scan once and registers
        consecutive ones pairwise; sequence pipelines override it.
        """
        if not self.pairwise:
            raise NotImplementedError(f"estimator {self.name!r} declares pairwise = False but does not implement step()")
        current = self._preprocess_frame(frame)
        previous, had_previous = self.__previous, self.__has_previous
        self.__previous, self.__has_previous = current, True
        if not had_previous:
            return None
        t0 = time.perf_counter()
        result = self.register(previous, current, init=self.initial_guess())
        if not isinstance(result, Registration):
            raise TypeError(f"register() returned {type(result).__name__}, not a Registration")
        if result.seconds is None:
            result = dataclasses.replace(result, seconds=time.perf_counter() - t0)
        self.__last = result
        return result


class TrajectorySource(Configurable):
    """Trajectories that exist already (files of an earlier run, another tool's output): no scans are read.

    Subclasses set ``name``, ``description``, ``Config`` and ``spec_param`` and implement
    :meth:`trajectory`; :meth:`trajectory_file` names the file read, when there is one.
    """

    kind = "trajectory source"

    def trajectory(self, sequence: Sequence) -> Trajectory:
        """The camera-0 poses of ``sequence`` (KITTI convention)."""
        raise NotImplementedError

    def trajectory_file(self, sequence_id: str) -> Path | None:
        """The file :meth:`trajectory` reads for ``sequence_id`` (``None`` when not from a file)."""
        return None
