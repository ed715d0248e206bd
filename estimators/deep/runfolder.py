"""The layout of the deep model's output folders, and their reader (torch is not needed to read them).

A training run folder (``kittiodom train --out RUN_DIR``)::

    RUN_DIR/run.json              training configuration, sampling, shards, per-iteration best figures
    RUN_DIR/iter_K/last.pt        state after the last finished epoch of iteration K (resume)
    RUN_DIR/iter_K/best.pt        state at the epoch with the best validation error
    RUN_DIR/iter_K/metrics.csv    one row per epoch, the columns :data:`METRIC_FIELDS`

A temporal model's folder (``kittiodom train-temporal --out TEMPORAL_DIR``) holds
``temporal.json`` (its summary), ``best.pt`` / ``last.pt`` and one ``metrics.csv``
(:data:`TEMPORAL_METRIC_FIELDS`). The trainers write these names; :func:`read_run_folder` reads
them back for ``kittiodom report``, and :func:`run_folder_of` reads the folder an evaluated
``deep`` / ``deep+icp`` / ``deep-temporal`` estimator was loaded from (``deep:pretrained`` is a
model shipped with kittiodom).
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

import kittiodom
from kittiodom.estimators.deep import shipped

RUN_FILE = "run.json"
RUN_FORMAT = "kittiodom-deep-run/1"
ITERATION_PREFIX = "iter_"
BEST_CHECKPOINT = "best.pt"
LAST_CHECKPOINT = "last.pt"
METRICS_FILE = "metrics.csv"
METRIC_FIELDS = (
    "epoch", "train_loss", "train_error", "val_error", "val_rte_mean", "val_rte_rmse", "val_rre_mean",
    "val_rre_rmse", "val_yaw_mean", "val_displacement_mean", "lr", "ohem_fraction", "w", "seconds",
)
"""The columns of a training iteration's ``metrics.csv``, in order (validation errors in m / degrees;
``val_yaw_mean`` the mean absolute yaw error, °; ``val_displacement_mean`` the mean
``RTE + 25 m·RRE``, m; both empty in the rows of runs trained before they were recorded)."""
TEMPORAL_SUMMARY = "temporal.json"
TEMPORAL_METRIC_FIELDS = ("epoch", "train_loss", "train_error", "val_error", "val_rte_mean", "val_rre_mean", "lr",
                          "ohem_fraction", "seconds")
"""The columns of a temporal model's ``metrics.csv``."""

REGISTRATION_ESTIMATOR = "deep"
"""The registration network alone; ``deep+icp`` refines its estimate with ICP."""
REGISTRATION_ESTIMATORS = (REGISTRATION_ESTIMATOR, "deep+icp")
TEMPORAL_ESTIMATOR = "deep-temporal"
CHECKPOINT_PARAM = "checkpoint"
"""The estimators' parameter that names their folder (their ``spec_param``: ``deep:RUN_DIR``)."""

CURVES = {"epoch": "epoch", "train_loss": "train_loss", "val_rte_mean": "val_rte_m", "val_rre_mean": "val_rre_deg"}
"""The log columns :attr:`RunFolder.curves` keeps: metric field → column (``val_rte_m`` in m, ``val_rre_deg`` in degrees)."""


def iteration_dir(run_dir: str | os.PathLike, k: int) -> Path:
    """The folder of iteration ``k`` (1-based) of a run folder."""
    return Path(run_dir) / f"{ITERATION_PREFIX}{k}"


def iteration_of(folder: Path) -> int | None:
    """``K`` for an iteration folder ``iter_K`` (``None`` for any other name)."""
    m = re.fullmatch(re.escape(ITERATION_PREFIX) + r"(\d+)", folder.name)
    return int(m.group(1)) if m else None


@dataclass
class RunFolder:
    """A training run folder or a temporal model's folder, as the report reads it."""

    folder: Path
    summary: dict
    """``run.json`` (training) or ``temporal.json`` (temporal model); empty when unreadable."""
    curves: dict[int, pd.DataFrame]
    """``{iteration: DataFrame[epoch, train_loss, val_rte_m, val_rre_deg]}`` (one row per epoch;
    a temporal model's log is iteration 1)."""
    shown: str = ""
    """The folder as the user named it (:func:`shown_name`)."""
    temporal: bool = False
    used_by: list[str] = field(default_factory=list)
    """Labels of the evaluated estimators loaded from it (filled by the caller)."""

    @property
    def record(self) -> Path:
        """The folder's summary file."""
        return self.folder / (TEMPORAL_SUMMARY if self.temporal else RUN_FILE)

    @property
    def provenance(self) -> dict:
        """The provenance header the trainer recorded (empty if none)."""
        head = self.summary.get("provenance")
        return head if isinstance(head, dict) else {}

    def settings(self) -> dict[str, Any]:
        """What the run was trained with: ``config`` (a temporal model's), ``train_config``,
        ``sampling`` and ``model.name``, as nested dicts."""
        out = {k: v for k, v in self.summary.items() if k in ("config", "train_config", "sampling")}
        model = self.summary.get("model_config")
        if isinstance(model, dict) and "name" in model:
            out["model"] = {"name": model["name"]}
        return out

    def compact(self) -> dict[str, Any]:
        """The summary's main entries: version, configuration, sampling, completeness, model and
        each iteration's best epoch."""
        out: dict[str, Any] = {}
        if self.provenance.get("version"):
            out["version"] = self.provenance["version"]
        out.update({k: self.summary[k] for k in ("train_config", "sampling", "complete") if k in self.summary})
        if isinstance(self.summary.get("model_config"), dict):
            out["model"] = self.summary["model_config"].get("name")
        if isinstance(self.summary.get("iterations"), list):
            out["iterations"] = [{k: it.get(k) for k in ("iteration", "best_epoch", "epochs_done")}
                                 for it in self.summary["iterations"] if isinstance(it, dict)]
        return out

    def shards(self) -> dict[str, str]:
        """``{"shards": path, "val_shards": path}`` as the run recorded them (where it did)."""
        return {k: self.summary[k] for k in ("shards", "val_shards") if isinstance(self.summary.get(k), str)}

    def temporal_model(self) -> tuple[str, Any]:
        """A temporal model's feature level (upper case) and window; ``("?", "?")`` if unrecorded."""
        config = self.summary.get("config") if isinstance(self.summary.get("config"), dict) else {}
        return str(config.get("level", "?")).upper(), config.get("window", "?")


def _read_summary(path: Path) -> dict | None:
    try:
        summary = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return summary if isinstance(summary, dict) else None


def _read_curves(path: Path) -> pd.DataFrame | None:
    """The curves of one ``metrics.csv`` (``None`` if unreadable or without epochs); a column the
    log lacks is NaN."""
    try:
        df = pd.read_csv(path)
    except (OSError, pd.errors.EmptyDataError, pd.errors.ParserError):
        return None
    if "epoch" not in df.columns or df.empty:
        return None
    out = pd.DataFrame({column: pd.to_numeric(df[name], errors="coerce") if name in df.columns else float("nan")
                        for name, column in CURVES.items()})
    out = out.dropna(subset=["epoch"])
    return out if len(out) else None


def read_run_folder(folder: str | os.PathLike, shown: str | None = None) -> RunFolder | None:
    """The logs and summary of a run folder (or a temporal model's folder); ``None`` if it holds no
    log. ``shown``: the folder as the user named it (default: ``folder`` as given)."""
    shown = str(folder) if shown is None else shown
    folder = Path(folder)
    if (folder / TEMPORAL_SUMMARY).is_file():
        summary = _read_summary(folder / TEMPORAL_SUMMARY)
        df = _read_curves(folder / METRICS_FILE)
        if summary is None or df is None:
            return None
        return RunFolder(folder=folder, summary=summary, curves={1: df}, shown=shown, temporal=True)
    curves: dict[int, pd.DataFrame] = {}
    for sub in sorted(folder.glob(ITERATION_PREFIX + "*")):
        k = iteration_of(sub)
        df = _read_curves(sub / METRICS_FILE) if k is not None and (sub / METRICS_FILE).is_file() else None
        if df is not None:
            curves[k] = df
    if not curves:
        return None
    return RunFolder(folder=folder, summary=_read_summary(folder / RUN_FILE) or {}, curves=curves, shown=shown)


def checkpoint_of(estimator: dict) -> str | None:
    """The folder argument of an evaluated deep estimator, as evaluate's run record holds it
    (``estimator``: its ``name``, ``spec``, ``params``, ``config``); ``None`` for other estimators."""
    if estimator.get("name") not in (*REGISTRATION_ESTIMATORS, TEMPORAL_ESTIMATOR):
        return None
    for section in (estimator.get("config") or {}, estimator.get("params") or {}):
        value = section.get(CHECKPOINT_PARAM)
        if isinstance(value, str) and value:
            return value
    _, sep, arg = str(estimator.get("spec") or "").partition(":")
    return arg if sep and arg else None


def used_iterations(estimator: dict) -> int | None:
    """How many iterations an evaluated registration estimator used (``None``: all the run has)."""
    k = (estimator.get("config") or {}).get("iterations")
    return int(k) if isinstance(k, int) else None


def resolve(checkpoint: str, bases: Sequence[Path] = ()) -> Path | None:
    """The run folder a deep estimator's argument names: a shipped model (``pretrained[:NAME]``),
    an absolute path, or a relative one below the working directory or one of ``bases`` (the
    first that exists); a checkpoint file inside ``RUN_DIR/iter_K/`` names its run. ``None`` if
    none is on this machine."""
    if shipped.is_shipped(checkpoint):
        folder = shipped.model_dir(checkpoint)
        return folder if folder.is_dir() else None
    p = Path(checkpoint)
    candidates = [p] if p.is_absolute() else [Path.cwd() / p, *(Path(b) / p for b in bases)]
    for c in candidates:
        if c.is_dir():
            return c
    for c in candidates:
        if c.is_file() and c.name in (BEST_CHECKPOINT, LAST_CHECKPOINT) and iteration_of(c.parent) is not None:
            return c.parent.parent
    return None


def shown_name(checkpoint: str) -> str:
    """A deep estimator's folder argument as reports show it: as given; a shipped model as its
    folder in the installed package (``kittiodom/data/pretrained/NAME``, the same on every machine)."""
    if not shipped.is_shipped(checkpoint):
        return checkpoint
    return shipped.model_dir(checkpoint).relative_to(Path(kittiodom.__file__).resolve().parents[1]).as_posix()


def run_folder_of(estimator: dict, bases: Sequence[Path] = ()) -> RunFolder | None:
    """The run folder an evaluated estimator was loaded from (:func:`checkpoint_of`, :func:`resolve`),
    read; ``None`` when it is not a deep estimator, the folder is not on this machine or holds no log."""
    checkpoint = checkpoint_of(estimator)
    folder = resolve(checkpoint, bases) if checkpoint else None
    return read_run_folder(folder, shown_name(checkpoint)) if folder is not None else None
