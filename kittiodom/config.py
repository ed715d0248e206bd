"""The one configuration mechanism of kittiodom: validated pydantic dataclasses.

Every configuration — of an estimator, of training, of the simulator, of sampling — is a class
decorated with :func:`configuration`. The same validation runs whether the values come from
``--param key=value`` strings, from a file (:func:`read_params`, a run's JSON) or from code
(``ICPConfig(voxel_size=0.5)``); an invalid value raises :class:`~kittiodom.errors.InputError`
with one line naming the parameter and its valid range. :func:`parameters` lists the fields as
``kittiodom estimators --verbose`` shows them.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import operator
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pydantic
from pydantic import ConfigDict, Field, TypeAdapter, ValidationError

from kittiodom.errors import InputError

__all__ = [
    "CONFIG_RULES", "MAX_ITERATIONS", "MAX_THREADS", "Field", "NoConfig", "Parameter", "build_config", "config_error",
    "configuration", "parameters", "read_params",
]

MAX_THREADS = 1024
"""Most threads any thread-count parameter accepts (``threads``, ``num_threads``, ``max_num_threads``, and
the ``--threads`` options): a fixed bound, the same on every machine, so that a recorded configuration
stays valid elsewhere; far above any core count, far below what crashes a library (small_gicp and
torch segfault at 100 000)."""
MAX_ITERATIONS = 100_000
"""Most iterations any iteration-count parameter accepts (the libraries hold it in a 32-bit integer)."""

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


def _shown(value: Any) -> Any:
    """A value as a message shows it: a NumPy scalar as the plain number (``0.3``, not ``np.float64(0.3)``)."""
    if type(value).__module__ == "numpy" and hasattr(value, "item"):
        try:
            return value.item()
        except (TypeError, ValueError):
            return value
    return value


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
        value = _shown(err.get("input"))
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
        raise InputError("not a file (a folder): give the parameter file itself" if p.is_dir()
                         else "parameter file not found", p)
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
