"""Where the trained models shipped with kittiodom live (``kittiodom/data/pretrained/NAME``).

``pretrained`` names :data:`DEFAULT`, ``pretrained:NAME`` any other shipped model; the ``deep``
estimators load them (:mod:`kittiodom.estimators.deep.pretrained`) and the report finds their
training logs through the same names.
"""

from __future__ import annotations

from pathlib import Path

import kittiodom

DEFAULT = "simkitti-v1-small"
"""The model ``pretrained`` names."""
PREFIX = "pretrained"


def root() -> Path:
    """The shipped models' folder of the installed package (a wheel or a checkout)."""
    return Path(kittiodom.__file__).resolve().parent / "data" / "pretrained"


def is_shipped(spec: str) -> bool:
    """Whether ``spec`` names a shipped model (``pretrained`` or ``pretrained:NAME``)."""
    return spec == PREFIX or spec.startswith(PREFIX + ":")


def model_dir(spec: str) -> Path:
    """The folder ``pretrained[:NAME]`` names (it may not exist)."""
    return root() / (DEFAULT if spec == PREFIX else spec[len(PREFIX) + 1:])
