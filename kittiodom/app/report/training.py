"""Training logs of the deep model, found through an evaluated estimator's checkpoint.

An evaluate run of ``deep`` / ``deep+icp`` records its checkpoint (the training ``RUN_DIR`` of
``kittiodom train``) in ``run.json`` (``estimator.config`` / ``params`` / the spec's argument).
``RUN_DIR/iter_K/metrics.csv`` holds one row per epoch; the columns are matched by name
(``epoch``, the training loss, validation RTE / RRE) so that extra columns do no harm.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from kittiodom.eval.report.runs import EstimatorResult

_CHECKPOINT_KEYS = ("checkpoint", "run_dir", "run")


@dataclass
class TrainingRun:
    folder: Path
    logs: dict[int, pd.DataFrame]
    """``{iteration: DataFrame[epoch, train_loss, val_rte_m, val_rre_deg]}``."""
    summary: dict = field(default_factory=dict)
    """The run folder's ``run.json`` (empty if absent)."""
    used_by: list[str] = field(default_factory=list)


def checkpoint_of(result: EstimatorResult) -> str | None:
    """The training RUN_DIR an estimator was loaded from, as run.json records it."""
    est = result.run.get("estimator") or {}
    for section in (est.get("params") or {}, est.get("config") or {}):
        for key in _CHECKPOINT_KEYS:
            if isinstance(section.get(key), str) and section[key]:
                return section[key]
    spec = est.get("spec") or ""
    name, sep, arg = str(spec).partition(":")
    if sep and name.startswith("deep") and arg:
        return arg
    return None


def _resolve(path: str, result: EstimatorResult) -> Path | None:
    from kittiodom import shipped

    if shipped.is_shipped(path):
        return shipped.model_dir(path) if shipped.model_dir(path).is_dir() else None
    p = Path(path)
    candidates = [p] if p.is_absolute() else [Path.cwd() / p, result.folder / p, result.source.parent / p]
    for c in candidates:
        if c.is_dir():
            return c
    # a checkpoint file inside RUN_DIR/iter_K/ (e.g. best.pt) also identifies the run
    for c in candidates:
        if c.is_file() and c.parent.name.startswith("iter_"):
            return c.parent.parent
    return None


def _column(df: pd.DataFrame, *patterns: str, exclude: str | None = None) -> str | None:
    for pat in patterns:
        for col in df.columns:
            name = str(col).lower()
            if re.search(pat, name) and not (exclude and re.search(exclude, name)):
                return col
    return None


def normalise_log(df: pd.DataFrame) -> pd.DataFrame | None:
    """``epoch, train_loss, val_rte_m, val_rre_deg`` from a metrics.csv (``None`` without epochs)."""
    epoch = _column(df, r"^epoch$", r"epoch")
    if epoch is None or df.empty:
        return None
    out = pd.DataFrame({"epoch": pd.to_numeric(df[epoch], errors="coerce")})
    for target, patterns in (
        ("train_loss", (r"^train_loss$", r"train.*loss", r"^loss$")),
        ("val_rte_m", (r"^val_rte_m$", r"val.*rte")),
        ("val_rre_deg", (r"^val_rre_deg$", r"val.*rre")),
    ):
        col = _column(df, *patterns, exclude="rmse")
        out[target] = pd.to_numeric(df[col], errors="coerce") if col is not None else float("nan")
    return out.dropna(subset=["epoch"])


TEMPORAL_SUMMARY = "temporal.json"
"""The summary of a ``kittiodom train-temporal`` folder (its log is ``metrics.csv`` beside it, shown as iteration 1)."""


def load_training_run(folder: Path) -> TrainingRun | None:
    """Logs of every ``iter_K/metrics.csv`` under ``folder`` (or the one ``metrics.csv`` of a
    temporal model's folder); ``None`` if it holds none."""
    if (folder / TEMPORAL_SUMMARY).is_file():
        return _load_temporal_run(folder)
    logs: dict[int, pd.DataFrame] = {}
    for sub in sorted(folder.glob("iter_*")):
        m = re.fullmatch(r"iter_(\d+)", sub.name)
        csv = sub / "metrics.csv"
        if not m or not csv.is_file():
            continue
        try:
            df = normalise_log(pd.read_csv(csv))
        except (pd.errors.EmptyDataError, pd.errors.ParserError):
            continue
        if df is not None and len(df):
            logs[int(m.group(1))] = df
    if not logs:
        return None
    summary = {}
    if (folder / "run.json").is_file():
        try:
            summary = json.loads((folder / "run.json").read_text())
        except (OSError, json.JSONDecodeError):
            summary = {}
    return TrainingRun(folder=folder, logs=logs, summary=summary if isinstance(summary, dict) else {})


def _load_temporal_run(folder: Path) -> TrainingRun | None:
    try:
        summary = json.loads((folder / TEMPORAL_SUMMARY).read_text())
        df = normalise_log(pd.read_csv(folder / "metrics.csv"))
    except (OSError, json.JSONDecodeError, pd.errors.EmptyDataError, pd.errors.ParserError):
        return None
    if df is None or not len(df) or not isinstance(summary, dict):
        return None
    return TrainingRun(folder=folder, logs={1: df}, summary=summary)


def find_training_runs(results: list[EstimatorResult]) -> list[TrainingRun]:
    """The distinct training runs behind ``results`` that have logs, in first-use order."""
    runs: dict[Path, TrainingRun] = {}
    for r in results:
        ckpt = checkpoint_of(r)
        folder = _resolve(ckpt, r) if ckpt else None
        if folder is None:
            continue
        key = folder.resolve()
        if key not in runs:
            run = load_training_run(folder)
            if run is None:
                continue
            runs[key] = run
        runs[key].used_by.append(r.label)
    return list(runs.values())
