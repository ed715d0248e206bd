"""The ``evaluate`` job: estimate trajectories, score them, write the result files.

A sequence of small steps over plain values:

1. :func:`plan` — read the request: dataset, sequences, estimators / trajectory sources;
2. :func:`estimate` — one trajectory per (estimator, sequence), cached for resume;
3. :func:`score` — the metrics of one estimate (:class:`Scored`, plain result objects);
4. :func:`write_results` / :func:`write_comparison` — metrics, tables, trajectories, plots.

Estimates are cached in ``.OUT_DIR.partial-KEY`` beside ``OUT_DIR`` as they complete, so an
interrupted run resumes; the results are written into a temporary folder that replaces
``OUT_DIR`` only when complete (:func:`kittiodom.atomic.atomic_dir`). ``OUT_DIR/.estimates``
keeps each estimate under its row's key (:meth:`Plan.row_key`), from which ``--reuse`` takes the
estimates of unchanged rows.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kittiodom import kitti
from kittiodom.atomic import (
    atomic_dir,
    claim_output_dir,
    mark_output_dir,
    output_kind,
    output_lock,
    read_json,
    write_json,
)
from kittiodom.dataset import Sequence
from kittiodom.errors import InputError, KittiodomError
from kittiodom.executor import Work, check_workers, results, scheduled
from kittiodom.parsing import parse_frame_range
from kittiodom.progress import progress
from kittiodom.provenance import current_command, header, sha256_file, sha256_json
from kittiodom.trajectory import Trajectory
from kittiodom.validate import files_identity

KIND = "evaluate"
"""The output-folder kind of this command (:func:`kittiodom.atomic.claim_output_dir`)."""
STORE = ".estimates"
"""The folder inside ``OUT_DIR`` that keeps each estimate by row key, for ``--reuse`` (not a label)."""


@dataclass
class EvaluateRequest:
    """What ``kittiodom evaluate`` was asked to do."""

    estimators: list[tuple[str, dict[str, str]]]
    """``(spec, {parameter: value})`` per ``--estimator``."""
    dataset: str
    sequences: list[str]
    out: str
    align: str = "none"
    frames: str | None = None
    keep_going: bool = False
    plots: bool = True
    progress: bool = True
    command: list[str] = field(default_factory=current_command)
    labels: list[str | None] | None = None
    """``--label`` per estimator (``None``: derived from the spec, :func:`labels_for`)."""
    devkit: str = "float64"
    """Drift arithmetic: ``float64`` (devkit definition) or ``float32`` (the official binary's)."""
    save_format: tuple[str, ...] = ("kitti",)
    """Formats of the trajectory files written: ``kitti`` (``NN.txt``) and/or ``tum`` (``NN.tum``)."""
    workers: int = 1
    """Processes running the (estimator, sequence) estimates (:func:`estimate_task`)."""
    scheduler: str | None = None
    """Dask scheduler address or ``local:N`` running them instead (:mod:`kittiodom.executor`)."""
    reuse: bool = False
    """Take the estimates of rows unchanged since ``out``'s results (same :meth:`Plan.row_key`, same
    scans) from ``out/.estimates`` instead of running them again."""


@dataclass
class Method:
    """One ``--estimator``: its label in the results and the object that produces trajectories."""

    label: str
    spec: str
    params: dict[str, str]
    producer: Any
    """A :class:`~kittiodom.estimators.base.Estimator` or a :class:`~kittiodom.estimators.base.TrajectorySource`."""

    @property
    def reads_files(self) -> bool:
        from kittiodom.estimators.base import TrajectorySource

        return isinstance(self.producer, TrajectorySource)


@dataclass
class Plan:
    """A checked request: everything is readable before any work starts."""

    request: EvaluateRequest
    out: Path
    sequences: list[Sequence]
    methods: list[Method]
    frames: tuple[int, int] | None
    _key: str | None = field(default=None, repr=False, compare=False)
    _states: list[dict] | None = field(default=None, repr=False, compare=False)
    _row_keys: list[str] | None = field(default=None, repr=False, compare=False)

    def state_key(self) -> str:
        """Identifies the cached estimates: the same estimators, data and frames resume.

        Beside the request it covers what else changes an estimate: each estimator's resolved
        configuration (defaults included), the versions of kittiodom and of the packages it wraps, and the content
        (SHA-256, read once per run) of the files it reads besides the scans
        (:meth:`~kittiodom.estimators.base.Configurable.input_files`: a deep model's checkpoints and
        refinement, a file a parameter names). The scans and calibration are keyed per sequence
        (:func:`estimate`)."""
        if self._key is None:
            state = {
                "estimators": [[m.spec, m.params] for m in self.methods],
                "dataset": dataset_ref(self.request.dataset),
                "frames": self.request.frames,
                "keep_going": self.request.keep_going,
                "producers": [s for m, s in zip(self.methods, self._producer_states(), strict=True)
                              if not m.reads_files],
            }
            self._key = sha256_json(state)[:16]
        return self._key

    def row_key(self, method: Method) -> str:
        """Identifies one estimator's estimates whatever the other rows of the request: its spec and
        parameters, its producer's state (:func:`producer_state`), the dataset, ``--frames`` and
        ``--keep-going``; not its label. The scans are keyed per sequence (:func:`estimate`).
        ``method`` is one of :attr:`methods`; the keys are computed once."""
        if self._row_keys is None:
            common = {"dataset": dataset_ref(self.request.dataset), "frames": self.request.frames,
                      "keep_going": self.request.keep_going}
            self._row_keys = [sha256_json({"estimator": [m.spec, m.params], **common, "producer": state})[:16]
                              for m, state in zip(self.methods, self._producer_states(), strict=True)]
        return next(key for m, key in zip(self.methods, self._row_keys, strict=True) if m is method)

    def _producer_states(self) -> list[dict]:
        """:func:`producer_state` of every method (``{}`` for trajectory files), computed once."""
        if self._states is None:
            self._states = [{} if m.reads_files else producer_state(m.producer) for m in self.methods]
        return self._states


@dataclass
class Estimate:
    """One trajectory of one method on one sequence."""

    trajectory: Trajectory
    """Camera-0 poses."""
    timings: np.ndarray | None = None
    """(frames, 3): frame, estimator seconds, scan loading seconds (``None`` for trajectory files)."""
    failures: list[dict] = field(default_factory=list)
    source_file: Path | None = None
    """The trajectory file read (trajectory sources only)."""
    association: dict | None = None
    """How the poses of a TUM file were matched to frames (:func:`kittiodom.tum.to_trajectory`)."""
    gaps: list[dict] = field(default_factory=list)
    """``{"after": i, "frame": j}`` where the scans skip frames (:attr:`kittiodom.estimators.runner.RunResult.gaps`):
    each unbroken piece is scored on its own."""


@dataclass
class Scored:
    """The scores of one estimate: ``values`` are the ``metrics.json`` entries of its sequence."""

    sequence: str
    estimate: Estimate
    values: dict[str, Any]
    metrics: Any | None = None
    """The :class:`~kittiodom.eval.metrics.SequenceMetrics` (``None`` without ground truth)."""


# --- 1. plan --------------------------------------------------------------------------------


def dataset_ref(spec: str) -> str:
    """``--dataset`` as recorded: the absolute KITTI_ROOT, or the prefix (``folder:``, ``kitti360:``, ``bag:``)
    and the absolute path (with a bag's ``?options``)."""
    from kittiodom import bag_dataset, kitti360_dataset
    from kittiodom.folder_dataset import PREFIX

    if spec.startswith(bag_dataset.PREFIX):
        path, options = bag_dataset.parse_spec(spec)
        if "tum" in options:
            options["tum"] = str(Path(options["tum"]).resolve())
        query = "&".join(f"{k}={v}" for k, v in options.items())
        return bag_dataset.PREFIX + str(path.resolve()) + (f"?{query}" if query else "")
    for prefix in (PREFIX, kitti360_dataset.PREFIX):
        if spec.startswith(prefix):
            return prefix + str(Path(spec[len(prefix):]).resolve())
    return str(Path(spec).resolve())


def labels_for(specs: list[str]) -> list[str]:
    """Folder-safe, unique labels of estimator specs (``file:/a/b`` → ``file-b``)."""
    labels: list[str] = []
    for spec in specs:
        name, sep, arg = spec.partition(":")
        base = name if not sep else f"{name}-{Path(arg.rstrip('/')).name or 'arg'}"
        base = re.sub(r"[^A-Za-z0-9_.+-]", "_", base)
        label, n = base, 2
        while label in labels:
            label, n = f"{base}-{n}", n + 1
        labels.append(label)
    return labels


def _named_paths(estimators: list[tuple[str, dict]]) -> list[Path]:
    """The existing paths the estimators name (``file:DIR``, ``deep:RUN_DIR``, ``--param init=FILE`` …)."""
    found = []
    for spec, params in estimators:
        for text in (spec.partition(":")[2], *(str(v) for v in params.values())):
            if text and not text.startswith("pretrained") and Path(text).expanduser().exists():
                found.append(Path(text).expanduser())
    return found


def plan(request: EvaluateRequest) -> Plan:
    """Check the request and read what every later step needs (ground truth, calibration)."""
    from kittiodom.estimators import registry
    from kittiodom.eval.metrics import DEVKIT_MODES
    from kittiodom.folder_dataset import dataset_root, open_dataset, select_sequences

    out = Path(request.out).resolve()
    claim_output_dir(out, KIND, "--out", inputs=[dataset_root(request.dataset), *_named_paths(request.estimators)])
    if request.devkit not in DEVKIT_MODES:
        raise InputError(f"--devkit {request.devkit!r}: choose one of {', '.join(DEVKIT_MODES)}")
    bad_formats = set(request.save_format) - set(SAVE_FORMATS)
    if bad_formats or not request.save_format:
        raise InputError(f"--save-format: choose from {', '.join(SAVE_FORMATS)}")
    dataset = open_dataset(request.dataset)
    sequences = [dataset.sequence(s) for s in select_sequences(dataset, request.sequences)]
    frames = None
    if request.frames is not None:
        frames = parse_frame_range(request.frames, "--frames", open_ended=True, min_frames=2)
    labels = labels_for([spec for spec, _ in request.estimators])
    for i, given in enumerate(request.labels or []):
        if given is not None:
            if not re.fullmatch(r"[A-Za-z0-9_.+-]+", given) or set(given) == {"."} or given == STORE:
                raise InputError(f"--label {given!r}: use letters, digits and . _ + - only, not . or .. alone "
                                 f"and not {STORE} (it names a folder inside --out)")
            labels[i] = given
    if len(set(labels)) != len(labels):
        raise InputError(f"--label: two estimators are called the same ({', '.join(labels)})")
    methods = [Method(label, spec, dict(params), registry.create(spec, params))
               for label, (spec, params) in zip(labels, request.estimators, strict=True)]
    for seq in sequences:  # every ground truth and calibration up front: a bad file fails before any work
        if seq.has_poses:
            _ = seq.ground_truth
    if any(not m.reads_files for m in methods):
        for seq in sequences:
            _ = seq.Tr
    if "tum" in request.save_format:
        for seq in sequences:
            _check_increasing_times(seq)
    return Plan(request, out, sequences, methods, frames)


def _check_increasing_times(seq: Sequence) -> None:
    """Refuse a ``times.txt`` whose timestamps do not increase (written into ``NN.tum``, they would
    make a file that TUM tools misread)."""
    times = seq.times
    if not seq.times_file.is_file() or len(times) < 2:
        return
    bad = np.flatnonzero(np.diff(times) <= 0)
    if len(bad):
        i = int(bad[0])
        raise InputError(f"line {i + 2}: timestamp {times[i + 1]:g} s is not after the previous line's "
                         f"{times[i]:g} s; --save-format tum needs increasing times", seq.times_file)


# --- 2. estimate ----------------------------------------------------------------------------


def producer_state(producer: Any) -> dict[str, Any]:
    """What of an estimator decides its estimates, for the resume key: its resolved configuration,
    the versions of kittiodom and of the package it wraps, and the content of its input files."""
    from kittiodom import __version__
    from kittiodom.estimators.registry import installed_packages

    files = {str(p): sha256_file(p) for p in sorted({Path(p).resolve() for p in producer.input_files()})}
    return {"name": producer.name, "config": producer.describe_config(), "kittiodom": __version__,
            "packages": installed_packages(producer.name), "files": files}



class EstimateStore:
    """Estimates in a folder by row key (:meth:`Plan.row_key`): ``KEY/NN.txt`` (poses with frame
    numbers) and ``KEY/NN.json`` (timings, failures, gaps, the inputs' identity, whether it was
    taken from an earlier run's results by ``--reuse``)."""

    def __init__(self, entries: Path):
        self.entries = entries

    def paths(self, key: str, seq: str) -> tuple[Path, Path]:
        """The trajectory and metadata files of row ``key``'s estimate of ``seq``."""
        return self.entries / key / f"{seq}.txt", self.entries / key / f"{seq}.json"

    def get(self, key: str, seq: str, inputs: str | None = None, reused: bool = True) -> Estimate | None:
        """The stored estimate, if there is one computed from inputs of identity ``inputs``
        (:func:`kittiodom.validate.files_identity`: a scan replaced since is estimated afresh);
        with ``reused=False`` not one that ``--reuse`` took from an earlier run."""
        traj_file, meta_file = self.paths(key, seq)
        if not (traj_file.is_file() and meta_file.is_file()):
            return None
        meta = read_json(meta_file, "cached run")
        if (inputs is not None and meta.get("inputs") != inputs) or (meta.get("reused") and not reused):
            return None
        timings = np.array(meta["timings"]) if meta.get("timings") is not None else None
        return Estimate(kitti.read_poses(traj_file), timings, meta["failures"], gaps=meta.get("gaps", []))

    def put(self, key: str, seq: str, estimate: Estimate, inputs: str | None = None, reused: bool = False) -> Estimate:
        traj_file, meta_file = self.paths(key, seq)
        kitti.write_poses(traj_file, estimate.trajectory, with_index=True)
        timings = None if estimate.timings is None else estimate.timings.tolist()
        meta = {"timings": timings, "failures": estimate.failures, "gaps": estimate.gaps, "inputs": inputs}
        write_json(meta_file, {**meta, "reused": True} if reused else meta)
        return self.get(key, seq, inputs)  # exactly what a resumed run reads back


class EstimateCache(EstimateStore):
    """Finished estimates of an interrupted run, in ``.OUT_DIR.partial-KEY`` beside ``OUT_DIR``."""

    def __init__(self, out: Path, key: str):
        self.folder = out.parent / f".{out.name}.partial-{key}"
        super().__init__(self.folder / "cache")
        for old in out.parent.glob(f".{out.name}.partial-*"):
            if old != self.folder and output_kind(old) == "evaluate-cache":
                shutil.rmtree(old, ignore_errors=True)
        self.folder.mkdir(parents=True, exist_ok=True)
        mark_output_dir(self.folder, "evaluate-cache")

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


_SHARED: dict[tuple[str, str, str], dict] = {}
"""Network estimates shared by the rows of this process's evaluation (or task) with equal
``network_key()``, per (key, sequence, scans' identity)
(:attr:`~kittiodom.estimators.deep.estimator.DeepEstimator.shared_network`)."""


def network_key(producer: Any) -> str | None:
    """The producer's ``network_key()`` (rows of equal key share each pair's network estimate), or
    ``None`` for an estimator without one."""
    key = getattr(producer, "network_key", None)
    return key() if callable(key) else None


def scan_selection(seq: Sequence, plan_: Plan) -> np.ndarray:
    """The frames of ``seq``'s scans an estimator runs on (``--frames`` of them)."""
    sel = seq.scan_frames
    if plan_.frames is not None:
        sel = sel[(sel >= plan_.frames[0]) & (sel < plan_.frames[1])]
        if len(sel) < 2:
            raise InputError(f"sequence {seq.id}: fewer than two scans in frames {plan_.request.frames}", seq.velodyne_dir)
    return sel


def inputs_identity(seq: Sequence, sel: np.ndarray) -> str:
    """What the cached estimates of ``seq`` are keyed on besides the row: the scans of ``sel``, the
    calibration and the times (:func:`kittiodom.validate.files_identity`), so that files replaced
    since are estimated afresh."""
    return files_identity([*(seq.scan_file(int(f)) for f in sel), seq.calib_file, seq.times_file])


def reuse_previous(plan_: Plan, cache: EstimateCache) -> int:
    """Copy into ``cache`` the estimates that ``plan_.out``'s results hold for an unchanged row
    (:meth:`Plan.row_key`) on unchanged scans; returns how many. Nothing when ``out`` is not an
    evaluation's results or was written without ``.estimates``."""
    store = plan_.out / STORE
    if not store.is_dir() or output_kind(plan_.out) != KIND or all(m.reads_files for m in plan_.methods):
        return 0
    previous = EstimateStore(store)
    reused = 0
    for seq in plan_.sequences:
        if not seq.has_scans:
            continue
        inputs = inputs_identity(seq, scan_selection(seq, plan_))
        for m in plan_.methods:
            if m.reads_files:
                continue
            key = plan_.row_key(m)
            if cache.get(key, seq.id, inputs) is not None:
                continue
            found = previous.get(key, seq.id, inputs)
            if found is not None and not found.failures:  # a failed frame may pass on a rerun
                cache.put(key, seq.id, found, inputs, reused=True)
                reused += 1
    return reused


def keep_estimates(folder: Path, plan_: Plan, cache: EstimateCache) -> None:
    """``folder/.estimates/ROW_KEY/NN.{txt,json}``: this run's estimates, for a later ``--reuse``."""
    store = EstimateStore(folder / STORE)
    for m in plan_.methods:
        if m.reads_files:
            continue
        key = plan_.row_key(m)
        for seq in plan_.sequences:
            for source, target in zip(cache.paths(key, seq.id), store.paths(key, seq.id), strict=True):
                if source.is_file():
                    target.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(source, target)


def estimate(method: Method, seq: Sequence, plan_: Plan, cache: EstimateCache, key: str | None = None) -> Estimate:
    """The estimate of ``seq``: read afresh from trajectory files, from the cache, or by running.
    ``key`` is the method's :meth:`Plan.row_key` (a worker task is given it; computed when not)."""
    from kittiodom.estimators.runner import run_sequence

    if method.reads_files:
        traj = method.producer.trajectory(seq)
        association = getattr(method.producer, "associations", {}).get(seq.id)
        source = method.producer.trajectory_file(seq.id)
        if seq.has_poses and traj.is_dense and seq.ground_truth.is_dense and len(traj) != len(seq.ground_truth):
            raise InputError(f"estimate has {len(traj)} poses but the ground truth {seq.poses_file} has "
                             f"{len(seq.ground_truth)}", source)
        if plan_.frames is not None:  # --frames scores a file's poses of those frames only
            keep = (traj.frames >= plan_.frames[0]) & (traj.frames < plan_.frames[1])
            if np.count_nonzero(keep) < 2:
                raise InputError(f"fewer than two poses in frames {plan_.request.frames}", source)
            traj = Trajectory(traj.poses[keep], traj.frames[keep])
        return Estimate(traj, source_file=source, association=association)
    if not seq.has_scans:
        raise InputError(f"sequence {seq.id} has no scans for estimator {method.label!r}", seq.velodyne_dir)
    sel = scan_selection(seq, plan_)
    inputs = inputs_identity(seq, sel)
    row = key if key is not None else plan_.row_key(method)
    cached = cache.get(row, seq.id, inputs, reused=plan_.request.reuse)
    if cached is not None:
        return cached
    shared = network_key(method.producer)
    if shared is not None:
        method.producer.shared_network = _SHARED.setdefault((shared, seq.id, inputs), {})
    try:
        result = run_sequence(method.producer, seq, sel, keep_going=plan_.request.keep_going,
                              show_progress=plan_.request.progress)
    finally:
        if shared is not None:
            method.producer.shared_network = None
    timings = np.stack([result.trajectory.frames, result.step_seconds, result.load_seconds], axis=1)
    return cache.put(row, seq.id, Estimate(result.trajectory, timings, result.failures, gaps=result.gaps), inputs)


# --- 3. score -------------------------------------------------------------------------------


def _check_estimate(est: Trajectory, seq: Sequence, source: Path | None) -> None:
    gt = seq.ground_truth
    where = source if source is not None else seq.poses_file
    if len(est) and est.frames[-1] > gt.frames[-1]:
        raise InputError(f"estimate has frame {int(est.frames[-1])}; the ground truth has {len(gt)} frames", where)
    if len(est) < 2:
        raise InputError("estimate needs at least two poses", where)


def runtime_values(estimate_: Estimate) -> dict[str, Any]:
    """``runtime_ms_per_frame``, ``fps`` (the first frame only initializes) and ``failed_frames``."""
    out: dict[str, Any] = {"runtime_ms_per_frame": None, "fps": None,
                           "failed_frames": len({f["frame"] for f in estimate_.failures})}
    t = estimate_.timings
    if t is not None and len(t) > 1:
        step = t[1:, 1]
        out["runtime_ms_per_frame"] = float(step.mean() * 1000.0)
        out["fps"] = float(1.0 / step.mean()) if step.mean() > 0 else None
    return out


def score(estimate_: Estimate, seq: Sequence, align: str, devkit: str = "float64") -> Scored:
    """The metrics of one estimate against the sequence's ground truth (if it has one).

    ``devkit`` is the drift arithmetic (:data:`kittiodom.eval.metrics.DEVKIT_MODES`).
    """
    from kittiodom.eval.metrics import METRIC_KEYS, evaluate_sequence

    extra = runtime_values(estimate_)
    if estimate_.association is not None:
        extra["association"] = estimate_.association
    if estimate_.gaps:
        extra["skipped_pairs"] = len(estimate_.gaps)
    if not seq.has_poses:
        values = {**dict.fromkeys(METRIC_KEYS), "ground_truth": False, "frames": len(estimate_.trajectory), **extra}
        return Scored(seq.id, estimate_, _with_pitfalls(values, estimate_, seq))
    _check_estimate(estimate_.trajectory, seq, estimate_.source_file)
    try:
        m = evaluate_sequence(seq.ground_truth, estimate_.trajectory, align, devkit=devkit,
                              breaks=[g["frame"] for g in estimate_.gaps])
    except ValueError as exc:
        raise InputError(str(exc), estimate_.source_file or seq.poses_file) from None
    return Scored(seq.id, estimate_, _with_pitfalls({**m.values, **extra, "ground_truth": True}, estimate_, seq), m)


def pitfalls_of(estimate_: Estimate, seq: Sequence, values: dict[str, Any]) -> list:
    """The :mod:`kittiodom.eval.pitfalls` that one scored estimate raises (docs/interop.md, "Warnings")."""
    from kittiodom.eval import pitfalls

    est = estimate_.trajectory
    simulated = pitfalls.simulation_pitfalls(_simulation_complete(seq))
    if not values.get("ground_truth"):
        found = simulated + pitfalls.time_span_pitfalls(estimate_.association) + pitfalls.gap_pitfalls(estimate_.gaps)
        return found if not seq.odometry_benchmark else found + pitfalls.missing_ground_truth_pitfalls(
            seq.id, seq.poses_file)
    found = (simulated + pitfalls.time_span_pitfalls(estimate_.association)
             + pitfalls.frame_pitfalls(est, seq.ground_truth)
             + pitfalls.short_drive_pitfalls(values["path_length_m"]) + pitfalls.gap_pitfalls(estimate_.gaps)
             + pitfalls.ground_truth_pitfalls(seq.ground_truth, _times_count(seq)))
    if estimate_.source_file is None:  # an estimator ran on the scans
        found += pitfalls.unscanned_pitfalls(seq.ground_truth.frames, seq.scan_frames, est.frames)
    if estimate_.source_file is not None:
        found += pitfalls.rotation_pitfalls(est)
    return found


def _simulation_complete(seq: Sequence) -> bool | None:
    """``complete`` of a simulated KITTI sequence's ``simulation.json`` (``None``: not simulated, or unreadable)."""
    folder = getattr(seq, "dir", None)
    if folder is None or not (Path(folder) / "simulation.json").is_file():
        return None
    try:
        value = json.loads((Path(folder) / "simulation.json").read_text()).get("complete")
    except (OSError, ValueError, AttributeError):
        return None
    return value if isinstance(value, bool) else None


def _times_count(seq: Sequence) -> int | None:
    """Lines of a KITTI sequence's ``times.txt`` (``None`` without one, or for another dataset's sequence)."""
    if not seq.odometry_benchmark or not seq.times_file.is_file():
        return None
    return len(seq.times)


def _with_pitfalls(values: dict[str, Any], estimate_: Estimate, seq: Sequence) -> dict[str, Any]:
    """``values`` with the pitfalls found (``warnings``; printed once the results are written)."""
    found = pitfalls_of(estimate_, seq, values)
    return {**values, "warnings": [p.as_dict() for p in found]} if found else values


def print_warnings(scored: dict[str, list[Scored]]) -> None:
    """One stderr line per pitfall found, naming the estimate's file (or the sequence) and the fix."""
    from kittiodom.eval.pitfalls import Pitfall

    for items in scored.values():
        for s in items:
            where = s.estimate.source_file or f"sequence {s.sequence}"
            for w in s.values.get("warnings", []):
                print(Pitfall(**w).line(where), file=sys.stderr)


# --- 4. write -------------------------------------------------------------------------------

SAVE_FORMATS = ("kitti", "tum")


def write_trajectory(folder: Path, name: str, traj: Trajectory, seq: Sequence, formats: tuple[str, ...]) -> None:
    """``folder/NAME.txt`` (KITTI) and/or ``folder/NAME.tum`` (TUM, times from the sequence's ``times.txt``)."""
    if "kitti" in formats:
        kitti.write_poses(folder / f"{name}.txt", traj)
    if "tum" in formats:
        from kittiodom import tum

        times = seq.times
        if len(times) <= int(traj.frames[-1]):
            raise InputError(f"{len(times)} timestamps, but the trajectory has frame {int(traj.frames[-1])}",
                             seq.times_file)
        tum.write_tum(folder / f"{name}.tum", times[traj.frames], traj.poses)


def pose_frame(seq: Sequence) -> str:
    """The frame of ``seq``'s poses (:data:`kittiodom.eval.style.POSE_FRAMES`): camera-0 for KITTI, or
    a scan folder with a ``calib.txt``; the scanner's own for a folder without one and a bag (``Tr`` = I)."""
    return seq.pose_frame


def _gt_info(seq: Sequence) -> dict:
    frame = pose_frame(seq)
    if not seq.has_poses:
        return {"ground_truth_sha256": None, "frames": len(seq), "pose_frame": frame}
    return {"ground_truth_sha256": sha256_file(seq.poses_file), "frames": len(seq.ground_truth), "pose_frame": frame}


def _plot_sequence(folder: Path, seq: Sequence, scored: dict[str, Scored]) -> None:
    """Trajectories and the two drift curves of one sequence, one line per method, in the frame of its
    poses (without ground truth: the estimates alone, each from its first pose)."""
    from kittiodom.eval.plots import plot_drift, plot_trajectories

    have = {label: s.metrics for label, s in scored.items() if s.metrics is not None}
    trajectory = folder / f"{seq.id}_trajectory.png"
    if not have:
        alone = {label: np.linalg.inv(s.estimate.trajectory.poses[0]) @ s.estimate.trajectory.poses
                 for label, s in scored.items()}
        plot_trajectories(trajectory, seq.id, None, alone, pose_frame(seq))
        return
    gt = next(iter(have.values())).gt_aligned.poses
    plot_trajectories(trajectory, seq.id, gt, {lab: m.est_aligned.poses for lab, m in have.items()}, pose_frame(seq))
    for by in ("length", "speed"):
        curves = {lab: (m.segments.by_length() if by == "length" else m.segments.by_speed()) for lab, m in have.items()}
        plot_drift(folder / f"{seq.id}_drift_{by}.png", seq.id, curves, by)


def write_results(folder: Path, method: Method, scored: list[Scored], plan_: Plan) -> dict:
    """Every file of one method's results (README, "Evaluate"); returns its metrics document."""
    import pandas as pd

    from kittiodom.estimators.registry import installed_packages
    from kittiodom.eval.drift import pool
    from kittiodom.eval.results import RUN_KIND, write_csv, write_metrics, write_run, write_sequence_tables

    folder.mkdir(parents=True, exist_ok=True)
    failures = []
    for s in scored:
        failures += [{"sequence": s.sequence, **f} for f in s.estimate.failures]
        seq = next(q for q in plan_.sequences if q.id == s.sequence)
        write_trajectory(folder, s.sequence, s.estimate.trajectory, seq, plan_.request.save_format)
        t = s.estimate.timings
        if t is not None and len(t) > 1:
            write_csv(folder / f"{s.sequence}_timings.csv",
                      pd.DataFrame(t, columns=["frame", "step_s", "load_s"]).astype({"frame": int}))
        if plan_.request.plots:
            _plot_sequence(folder / "plots", seq, {method.label: s})
        if s.metrics is None:
            continue
        est = s.estimate.trajectory  # the ground truth of the same frames, in the same layout: a devkit-readable pair
        write_trajectory(folder / "gt", s.sequence, seq.ground_truth.select(est.frames), seq,
                         plan_.request.save_format)
        write_sequence_tables(folder, s.sequence, s.metrics)
    if failures:
        write_json(folder / "failures.json", failures)
    pooled = pool([s.metrics.segments for s in scored if s.metrics is not None])
    pooled_values = {"t_rel_pct": pooled.t_rel_pct if len(pooled) else None,
                     "r_rel_deg_per_100m": pooled.r_rel_deg_per_100m if len(pooled) else None,
                     "segments": len(pooled), "devkit": plan_.request.devkit}
    doc = write_metrics(folder, method.label, plan_.request.align, {s.sequence: s.values for s in scored}, pooled_values)
    write_run(folder, {
        "provenance": header(RUN_KIND, plan_.request.command),
        "estimator": {"name": method.producer.name, "label": method.label, "spec": method.spec,
                      "params": method.params, "config": method.producer.describe_config(),
                      "packages": installed_packages(method.producer.name)},
        "align": plan_.request.align, "frames": plan_.request.frames, "devkit": plan_.request.devkit,
        "save_format": list(plan_.request.save_format),
        "dataset": {"root": dataset_ref(plan_.request.dataset),
                    "sequences": {s.id: _gt_info(s) for s in plan_.sequences}},
    })
    return doc


def write_comparison(folder: Path, docs: dict[str, dict], scored: dict[str, list[Scored]], plan_: Plan) -> None:
    """``comparison.json``, ``comparison.csv``, ``benchmark.csv`` and the overlaid plots of several methods."""
    import pandas as pd

    from kittiodom.app.benchmark import benchmark_frame
    from kittiodom.eval.results import ALL_KEYS, COMPARISON_KIND, write_csv
    from kittiodom.eval.results import write_comparison as comparison_record

    rows = [{"estimator": label, "sequence": seq, **{k: values.get(k) for k in ALL_KEYS}}
            for label, doc in docs.items() for seq, values in [*doc["sequences"].items(), ("mean", doc["mean"])]]
    write_csv(folder / "comparison.csv", pd.DataFrame(rows, columns=["estimator", "sequence", *ALL_KEYS]))
    best = {}
    for seq in [s.id for s in plan_.sequences] + ["mean"]:
        vals = {lab: (d["mean"] if seq == "mean" else d["sequences"].get(seq, {})).get("t_rel_pct")
                for lab, d in docs.items()}
        vals = {k: v for k, v in vals.items() if v is not None}
        if vals:
            best[seq] = min(vals, key=vals.get)
    comparison_record(folder, {
        "provenance": header(COMPARISON_KIND, plan_.request.command),
        "estimators": list(docs), "sequences": [s.id for s in plan_.sequences], "align": plan_.request.align,
        "best_t_rel": best, "mean": {label: d["mean"] for label, d in docs.items()},
    })
    from kittiodom.eval.results import load_evaluation

    write_csv(folder / "benchmark.csv", benchmark_frame(load_evaluation(folder)))
    if plan_.request.plots:
        for seq in plan_.sequences:
            _plot_sequence(folder / "plots", seq,
                           {label: s for label, items in scored.items() for s in items if s.sequence == seq.id})


# --- the job --------------------------------------------------------------------------------


def evaluate(request: EvaluateRequest) -> dict[str, dict]:
    """Run the request; returns ``{label: metrics document}``. Raises :class:`KittiodomError`.

    One run at a time writes an ``OUT_DIR`` (:func:`kittiodom.atomic.output_lock`).
    """
    with output_lock(Path(request.out), "--out"):
        try:
            return _evaluate(request)
        except BaseException:
            _remove_empty_caches(Path(request.out).resolve())
            raise


def _remove_empty_caches(out: Path) -> None:
    """After a failed run: remove the estimate caches beside ``out`` that hold no finished estimate
    (nothing to resume from; a cache with one is kept for the rerun)."""
    for folder in out.parent.glob(f".{out.name}.partial-*"):
        if output_kind(folder) == "evaluate-cache" and not any((folder / "cache").rglob("*.json")):
            shutil.rmtree(folder, ignore_errors=True)


def _evaluate(request: EvaluateRequest) -> dict[str, dict]:
    check_workers(request.workers, request.scheduler)
    try:
        return _evaluate_planned(request)
    finally:
        _SHARED.clear()


def _evaluate_planned(request: EvaluateRequest) -> dict[str, dict]:
    from kittiodom.eval.results import format_table

    plan_ = plan(request)
    cache = EstimateCache(plan_.out, plan_.state_key())
    if request.reuse:
        reused = reuse_previous(plan_, cache)
        print(f"{plan_.out}: reusing {reused} finished estimate{'s' if reused != 1 else ''} of unchanged "
              "estimators (--reuse)", file=sys.stderr)
    if request.workers > 1 or request.scheduler is not None:
        _estimate_in_parallel(plan_, cache)  # into the cache, read back below as a resumed run would
    scored: dict[str, list[Scored]] = {m.label: [] for m in plan_.methods}
    runs = [(m, seq) for m in plan_.methods for seq in plan_.sequences]
    for m, seq in progress(runs, "evaluate", unit="run", leave=True) if request.progress else runs:
        scored[m.label].append(score(estimate(m, seq, plan_, cache), seq, request.align, request.devkit))
    multi = len(plan_.methods) > 1
    with atomic_dir(plan_.out, remove_stale=True) as build:  # under the output lock
        docs = {m.label: write_results(build / m.label if multi else build, m, scored[m.label], plan_)
                for m in plan_.methods}
        if multi:
            write_comparison(build, docs, scored, plan_)
        keep_estimates(build, plan_, cache)
        mark_output_dir(build, KIND)
    cache.remove()
    print_warnings(scored)
    print(format_table(docs))
    print(f"results written to {plan_.out}")
    return docs



Rows = tuple[tuple[str, int, str], ...]
"""The (label, estimator index, row key) of each estimate of one worker task."""


def estimate_task(task: tuple[EvaluateRequest, Rows, str, str, str]) -> str:
    """Worker task ``(request, ((label, index, row key), ...), sequence id, out, cache key)``: the
    estimates of estimators ``index`` (``label``) on one sequence over ``--frames``, one after the other,
    written to the job's cache (an odometry estimator is a chain over consecutive frames, so a
    sequence is not cut further). The estimators of one task share a network
    (:func:`tasks_of`): the first predicts each pair, the others reuse its estimates."""
    from kittiodom.estimators import registry
    from kittiodom.folder_dataset import open_dataset

    request, rows, seq_id, out, key = task
    seq = open_dataset(request.dataset).sequence(seq_id)
    frames = None
    if request.frames is not None:
        frames = parse_frame_range(request.frames, "--frames", open_ended=True, min_frames=2)
    quiet = dataclasses.replace(request, progress=False)
    try:
        for label, index, row in rows:
            spec, params = request.estimators[index]
            method = Method(label, spec, dict(params), registry.create(spec, params))
            estimate(method, seq, Plan(quiet, Path(out), [seq], [method], frames), EstimateCache(Path(out), key), row)
    finally:
        _SHARED.clear()
    return " ".join(label for label, _, _ in rows) + f" {seq_id}"


def tasks_of(todo: list[tuple[int, str, Sequence, str | None]], workers: int) -> list[tuple[Rows, Sequence]]:
    """The worker tasks of ``todo`` ((index, label, sequence, network key) per estimate): the
    estimates of one sequence by estimators of equal network key in one task (in ``todo``'s
    order), every other estimate alone; a group is halved while there are fewer tasks than
    ``workers``. Longest first (rows × frames), so that the last to finish is a short one."""
    groups: dict[tuple, list[tuple[str, int]]] = {}
    sequences: dict[str, Sequence] = {}
    for index, label, seq, key in todo:
        sequences[seq.id] = seq
        groups.setdefault((seq.id, key if key is not None else f"row {index}"), []).append((label, index))
    tasks = [(rows, sequences[seq_id]) for (seq_id, _), rows in groups.items()]
    while len(tasks) < workers:
        largest = max(range(len(tasks)), key=lambda t: len(tasks[t][0]), default=None)
        if largest is None or len(tasks[largest][0]) < 2:
            break
        rows, seq = tasks.pop(largest)
        half = (len(rows) + 1) // 2
        tasks += [(rows[:half], seq), (rows[half:], seq)]
    tasks.sort(key=lambda t: -len(t[0]) * len(t[1].scan_frames))
    return [(tuple(rows), seq) for rows, seq in tasks]


def _estimate_in_parallel(plan_: Plan, cache: EstimateCache) -> None:
    """Run every estimate of ``plan_`` that is neither a trajectory file nor cached yet in
    ``--workers`` processes or on ``--scheduler``'s Dask workers; the client then scores them from
    the cache and writes the metrics last, exactly as a serial run does."""
    from kittiodom.folder_dataset import dataset_root

    request = plan_.request
    keys = {i: plan_.row_key(m) for i, m in enumerate(plan_.methods) if not m.reads_files}
    inputs = {seq.id: inputs_identity(seq, scan_selection(seq, plan_)) if seq.has_scans and keys else None
              for seq in plan_.sequences}
    todo, seen = [], set()
    for i, m in enumerate(plan_.methods):
        for seq in plan_.sequences if i in keys else ():
            # rows of equal key (the same estimator under two labels) are estimated once
            if (keys[i], seq.id) not in seen and cache.get(keys[i], seq.id, inputs[seq.id], reused=request.reuse) is None:
                seen.add((keys[i], seq.id))
                todo.append((i, m.label, seq, network_key(m.producer)))
    for _, label, seq, _ in todo:
        if not seq.has_scans:  # the serial run's error, before any task starts
            raise InputError(f"sequence {seq.id} has no scans for estimator {label!r}", seq.velodyne_dir)
    tasks = [(request, tuple((label, i, keys[i]) for label, i in rows), seq.id, str(plan_.out), plan_.state_key())
             for rows, seq in tasks_of(todo, request.workers)]
    shared = {"--dataset": (dataset_root(request.dataset), "dir"), "--out (write)": (plan_.out.parent, "dir")}
    with scheduled(request.scheduler if tasks else None, shared) as client, \
            results(Work(estimate_task), tasks, request.workers, desc="evaluate", unit="run",
                    progress=request.progress, ordered=False, client=client) as done:
        for _ in done:
            pass

__all__ = ["EvaluateRequest", "Estimate", "Method", "Plan", "Scored", "evaluate", "estimate", "plan", "score",
           "write_comparison", "write_results", "KittiodomError"]
