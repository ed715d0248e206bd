"""The estimator interface and trajectory sources.

An :class:`Estimator` turns consecutive scans into frame-to-frame transforms; its result for one
pair is a :class:`Registration` (modelled on Open3D's ``registration_icp`` result:
``transformation``, ``fitness``, ``inlier_rmse``). All transforms are 4x4 float64 in the
**velodyne frame**, and ``register(source, target)`` returns ``T`` that maps source points onto
the target (``x_target = T · x_source``); for source = frame i and target = frame i+1 that is the
label ``T_{i,i+1}`` of ``docs/conventions.md``.

What an estimator can do is declared, not probed: ``pairwise = True`` (the default) means
:meth:`Estimator.register` aligns two independent scans and the default :meth:`Estimator.step`
registers consecutive scans pairwise; ``pairwise = False`` marks a sequence pipeline (a map, a
motion model: GenZ-ICP, KISS-SLAM, the temporal model) that overrides :meth:`Estimator.step` and :meth:`Estimator.reset` and
cannot register two independent scans.

A :class:`TrajectorySource` is not an estimator: it reads trajectories that already exist
(``file:DIR``) and is found by name through the same registry.

Parameters of both are **configurations** (:mod:`kittiodom.config`): classes decorated with
:func:`configuration`, validated the same way from ``--param`` strings, files or code.

Third-party estimators subclass :class:`Estimator` (or :class:`TrajectorySource`) and register the
class under the ``kittiodom.estimators`` entry-point group::

    [project.entry-points."kittiodom.estimators"]
    my-method = "my_package.module:MyEstimator"
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Self

import numpy as np

from kittiodom.config import Field, NoConfig, Parameter, build_config, configuration, parameters
from kittiodom.provenance import jsonable

if TYPE_CHECKING:
    from kittiodom.dataset import Sequence
    from kittiodom.trajectory import Trajectory

__all__ = ["Estimator", "Field", "Frame", "Registration", "TrajectorySource", "configuration"]
"""``configuration`` and ``Field`` are re-exported from :mod:`kittiodom.config` for plugins."""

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

    def input_files(self) -> list[Path]:
        """Files besides the scans whose content the estimates depend on (a model's weights, an initial
        guess): a resumed ``kittiodom evaluate`` reuses an estimate only while their content is the same.
        The default: the existing files that string parameters name; a folder's own files are for the
        class to list (``deep`` lists the checkpoints it loaded)."""
        described = self.describe_config()
        found = []
        for value in described.values():
            if isinstance(value, str) and value and Path(value).expanduser().is_file():
                found.append(Path(value).expanduser())
        return found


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
    reused_seconds: float = 0.0
    """Seconds of work an earlier estimator did for this registration and handed over instead of its
    being redone (``deep`` rows of one evaluation share each pair's network estimate): ``run_sequence``
    counts them in the frame's step time, so runtimes read as if everything was computed afresh."""
    info: dict[str, Any] = field(default_factory=dict)
    """Method-specific details (JSON-serializable through :func:`kittiodom.provenance.jsonable`)."""

    def __post_init__(self) -> None:
        T = np.array(self.transformation, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"returned a transformation of shape {T.shape}, not 4x4")
        T.flags.writeable = False
        object.__setattr__(self, "transformation", T)
        for name in ("fitness", "inlier_rmse", "seconds", "reused_seconds"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, float(value))
        if not self.reused_seconds >= 0:
            raise ValueError(f"reused_seconds must be a non-negative number, not {self.reused_seconds!r}")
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

    def finish(self) -> np.ndarray | None:
        """Called once after a sequence's last frame: the LiDAR poses ``Q_i`` (n, 4, 4, ``Q_0 = I``) of the
        frames stepped since :meth:`reset`, where the pipeline revises its past at the end (loop closures:
        ``kiss-slam``); they replace the integrated steps. ``None`` (the default): the steps stand."""
        return None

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


MIN_POINTS = 20
"""Fewest points (or correspondences) a registration may rest on: with fewer, a method's transform
(often the identity it started from) would be passed on as if it were a measurement."""


def require_points(count: int, what: str, hint: str = "") -> int:
    """``count`` if at least :data:`MIN_POINTS`; a ``ValueError`` saying what ran short otherwise
    (the runner reports it as a failed frame, ``--keep-going`` counts it)."""
    if count < MIN_POINTS:
        raise ValueError(f"too few {what} to register: {count} (at least {MIN_POINTS}){'; ' + hint if hint else ''}")
    return count
