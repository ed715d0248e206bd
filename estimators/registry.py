"""Finding estimators and trajectory sources by name: the built-ins and the ``kittiodom.estimators`` entry points.

A spec on the command line is ``NAME`` or ``NAME:ARG``; ``ARG`` fills the class's declared
``spec_param`` (``file:RESULTS_DIR`` → ``dir``, ``deep:RUN_DIR`` → ``checkpoint``).
"""

from __future__ import annotations

import importlib
import importlib.util
from importlib.metadata import entry_points
from typing import Any

from kittiodom.errors import InputError, interrupted, missing_dependency
from kittiodom.estimators.base import Estimator, TrajectorySource

ENTRY_POINT_GROUP = "kittiodom.estimators"

BUILTIN: dict[str, str] = {
    "file": "kittiodom.estimators.file:FileTrajectorySource",
    "identity": "kittiodom.estimators.baselines:IdentityEstimator",
    "constant-velocity": "kittiodom.estimators.baselines:ConstantVelocityEstimator",
    "icp": "kittiodom.estimators.icp:ICPEstimator",
    "kiss-icp": "kittiodom.estimators.kiss:KissICPEstimator",
    "deep": "kittiodom.estimators.deep.estimator:DeepEstimator",
    "deep+icp": "kittiodom.estimators.deep.estimator:DeepICPEstimator",
    "deep-temporal": "kittiodom.estimators.deep.temporal.estimator:DeepTemporalEstimator",
}

OPTIONAL: dict[str, tuple[str, str, str]] = {
    "genz-icp": ("kittiodom.estimators.genz:GenZICPEstimator", "genz_icp", "genz-icp"),
    "small-gicp": ("kittiodom.estimators.gicp:SmallGICPEstimator", "small_gicp", "small-gicp"),
    "kiss-slam": ("kittiodom.estimators.kissslam:KissSLAMEstimator", "kiss_slam", "kiss-slam"),
}
"""Built-ins that wrap another package: ``{name: (target, module the package installs, kittiodom extra)}``.
They are available only when the module can be found; otherwise :func:`not_installed` lists them."""


WRAPPED: dict[str, tuple[str, ...]] = {
    "icp": ("open3d",),
    "kiss-icp": ("kiss-icp",),
    "deep": ("torch",),
    "deep+icp": ("torch", "open3d"),
    "deep-temporal": ("torch",),
}
"""The distributions a built-in estimator runs on (the optional ones: :data:`OPTIONAL`)."""

OPTIONAL_RUNS_ON: dict[str, tuple[str, ...]] = {
    "kiss-slam": ("kiss-icp", "map_closures"),
}
"""Distributions whose code an :data:`OPTIONAL` estimator's package runs besides its own (KISS-SLAM's
odometry is kiss-icp, its loop closures map_closures)."""


def wrapped_packages(name: str) -> tuple[str, ...]:
    """The distributions whose code computes the estimates of estimator ``name`` (none for the floors
    and ``file``, whose trajectories kittiodom computes or only reads; a plugin's own distribution)."""
    if name in OPTIONAL:
        return (OPTIONAL[name][2], *OPTIONAL_RUNS_ON.get(name, ()))
    if name in BUILTIN:
        return WRAPPED.get(name, ())
    dist = next((ep.dist for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == name), None)
    return (dist.name,) if dist is not None else ()


def installed_packages(name: str) -> str | None:
    """``"open3d 0.20.0"``, ``"torch 2.13.0, open3d 0.20.0"``: the installed versions of
    :func:`wrapped_packages` (``None`` when it wraps none or one is missing)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        found = [f"{d} {version(d)}" for d in wrapped_packages(name)]
    except PackageNotFoundError:
        return None
    return ", ".join(found) or None


def package_version(name: str) -> str | None:
    """``"genz-icp 0.3.2"``: the package an :data:`OPTIONAL` estimator wraps and its installed version (``None``
    for other estimators or when it is missing); what a result row records beside the parameters."""
    if name not in OPTIONAL:
        return None
    from importlib.metadata import PackageNotFoundError, version

    distribution = OPTIONAL[name][2]
    try:
        return f"{distribution} {version(distribution)}"
    except PackageNotFoundError:
        return None


def install_command(name: str) -> str:
    """The command that installs the package an :data:`OPTIONAL` estimator needs."""
    return f"pip install 'kittiodom[{OPTIONAL[name][2]}]'"


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def not_installed() -> dict[str, str]:
    """``{name: install command}`` of the :data:`OPTIONAL` estimators whose package is missing."""
    return {name: install_command(name) for name, (_, module, _) in OPTIONAL.items() if not _installed(module)}


def _plugin_targets() -> dict[str, str]:
    return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}


def available() -> dict[str, str]:
    """``{name: "module:Class"}`` of every known estimator and trajectory source (built-ins first, then plugins)."""
    targets = {name: t for name, t in BUILTIN.items() if importlib.util.find_spec(t.split(":")[0]) is not None}
    targets.update({name: t for name, (t, module, _) in OPTIONAL.items() if _installed(module)})
    for name, target in _plugin_targets().items():
        targets.setdefault(name, target)
    return targets


def load(name: str) -> type[Estimator] | type[TrajectorySource]:
    """The :class:`Estimator` or :class:`TrajectorySource` class registered under ``name``."""
    targets = available()
    if name not in targets and name in OPTIONAL:
        raise InputError(f"estimator {name!r} needs the {OPTIONAL[name][2]} package, which is not installed: "
                         f"{install_command(name)}")
    if name not in targets:
        import difflib

        close = difflib.get_close_matches(name.replace("_", "-"), list(targets) + list(OPTIONAL), n=1, cutoff=0.6)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise InputError(f"unknown estimator {name!r}{hint}; available: {', '.join(sorted(targets))}")
    module_name, _, attr = targets[name].partition(":")
    try:
        cls = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        if interrupted(exc):  # a Ctrl-C while a compiled module initialized (pybind11's "initialization failed")
            raise KeyboardInterrupt from None
        if isinstance(exc, ImportError) and missing_dependency(exc):
            raise  # a package kittiodom declares: the command line names it and its install command
        raise InputError(f"estimator {name!r} cannot be loaded from {targets[name]}: {exc}") from None
    if not (isinstance(cls, type) and issubclass(cls, (Estimator, TrajectorySource))):
        raise InputError(
            f"estimator {name!r} ({targets[name]}) is not a kittiodom.estimators.base.Estimator or TrajectorySource subclass"
        )
    if issubclass(cls, Estimator) and (problem := cls.declaration_problem()):
        raise InputError(f"estimator {name!r} ({targets[name]}) is inconsistent: {problem}")
    return cls


def parse_spec(spec: str) -> tuple[str, str | None]:
    """``"file:DIR"`` → ``("file", "DIR")``; ``"icp"`` → ``("icp", None)``."""
    name, sep, arg = spec.partition(":")
    if name not in available() and sep:
        # names may contain ':' only through plugins; fall back to the whole spec
        if spec in available():
            return spec, None
    return name, (arg if sep else None)


def create(spec: str, params: dict[str, Any] | None = None) -> Estimator | TrajectorySource:
    """Instantiate the estimator or trajectory source of ``spec`` with ``--param`` strings (or file values)."""
    name, arg = parse_spec(spec)
    cls = load(name)
    params = dict(params or {})
    if arg is not None:
        if not cls.spec_param:
            raise InputError(f"{cls.kind} {name!r} takes no argument after ':' (got {spec!r})")
        params.setdefault(cls.spec_param, arg)
    return cls.from_params(params)
