"""Result files of ``kittiodom evaluate`` (layout in the README, "Evaluate"): their writer and reader.

An estimator's folder holds ``metrics.json`` / ``metrics.csv`` (figures), ``run.json`` (the run
record), ``NN.txt`` (estimates), ``gt/NN.txt`` (the ground truth as scored) and the per-sequence
tables :data:`TABLES`; a multi-estimator ``OUT_DIR`` adds ``comparison.json`` / ``comparison.csv``
and one such folder per estimator. Everything is written into a staging folder by the command and
moved into place when complete; the functions here only write into the folder they are given.
:func:`load_evaluation` reads an ``OUT_DIR`` back (the report uses it; nothing else needs the names).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from kittiodom.atomic import write_json, write_text
from kittiodom.errors import InputError
from kittiodom.eval.drift import LENGTHS
from kittiodom.eval.metrics import METRIC_KEYS, SequenceMetrics
from kittiodom.provenance import jsonable
from kittiodom.provenance import sha256_file as sha256_file  # re-exported: its home is kittiodom.provenance
from kittiodom.validate import member_path, sequence_key

EXTRA_KEYS = ("runtime_ms_per_frame", "fps", "failed_frames")
ALL_KEYS = METRIC_KEYS + EXTRA_KEYS

METRICS_FILE = "metrics.json"
METRICS_TABLE = "metrics.csv"
RUN_FILE = "run.json"
COMPARISON_FILE = "comparison.json"
COMPARISON_TABLE = "comparison.csv"
GROUND_TRUTH_DIR = "gt"
"""Where an estimator's folder keeps the ground truth of its sequences (``gt/NN.txt``)."""
RUN_KIND = "kittiodom-evaluate"
COMPARISON_KIND = "kittiodom-comparison"
TABLES = ("drift", "drift_length", "drift_speed", "errors")
"""The per-sequence tables, ``NN_<table>.csv``: every segment, drift per length, per speed, frame-to-frame errors."""


def trajectory_name(sequence: str) -> str:
    """File name of a sequence's trajectory (``NN.txt``), in an estimator's folder and in ``gt/``."""
    return f"{sequence}.txt"


def table_name(sequence: str, table: str) -> str:
    """File name of a per-sequence table (one of :data:`TABLES`)."""
    if table not in TABLES:
        raise ValueError(f"unknown table {table!r}; one of {', '.join(TABLES)}")
    return f"{sequence}_{table}.csv"


def write_csv(path: Path, frame: pd.DataFrame) -> None:
    """Write a table as CSV (no index, 10 significant digits) atomically."""
    write_text(path, frame.to_csv(index=False, float_format="%.10g"))


def write_sequence_tables(folder: Path, seq: str, m: SequenceMetrics) -> None:
    """NN_drift.csv, NN_drift_length.csv, NN_drift_speed.csv and NN_errors.csv."""
    s = m.segments
    write_csv(
        folder / table_name(seq, "drift"),
        pd.DataFrame(
            {
                "first_frame": s.first_frame,
                "length_m": s.length,
                "speed_mps": s.speed,
                "t_err_pct": s.t_err * 100.0,
                "r_err_deg_per_100m": np.degrees(s.r_err) * 100.0,
            }
        ),
    )
    cols = ["t_rel_pct", "r_rel_deg_per_100m", "segments"]
    write_csv(folder / table_name(seq, "drift_length"), pd.DataFrame(s.by_length(), columns=["length_m", *cols]))
    write_csv(folder / table_name(seq, "drift_speed"), pd.DataFrame(s.by_speed(), columns=["speed_mps", *cols]))
    write_csv(folder / table_name(seq, "errors"),
              pd.DataFrame({"frame": m.pair_frames, "rte_m": m.rte_m, "rre_deg": m.rre_deg}))


def mean_row(per_sequence: dict[str, dict]) -> dict:
    """Unweighted mean over sequences of every key that has a value."""
    out = {}
    for key in ALL_KEYS:
        vals = [v[key] for v in per_sequence.values() if v.get(key) is not None and not _isnan(v[key])]
        out[key] = float(np.mean(vals)) if vals else None
    for key in ("frames", "segments", "failed_frames"):
        vals = [v[key] for v in per_sequence.values() if v.get(key) is not None]
        out[key] = int(np.sum(vals)) if vals else None
    return out


def _isnan(x) -> bool:
    return isinstance(x, float) and math.isnan(x)


def write_metrics(folder: Path, label: str, align: str, per_sequence: dict[str, dict], pooled: dict) -> dict:
    """metrics.json and metrics.csv; returns the metrics document."""
    doc = {
        "estimator": label,
        "align": align,
        "sequences": jsonable(per_sequence),
        "mean": mean_row(per_sequence),
        "pooled": pooled,
    }
    write_json(folder / METRICS_FILE, doc)
    rows = [{"sequence": k, **{key: v.get(key) for key in ALL_KEYS}} for k, v in doc["sequences"].items()]
    rows.append({"sequence": "mean", **doc["mean"]})
    write_csv(folder / METRICS_TABLE, pd.DataFrame(rows, columns=["sequence", *ALL_KEYS]))
    return doc


def write_run(folder: Path, record: dict) -> None:
    """``run.json``: ``record`` (provenance, estimator, dataset, settings) marked as an evaluate run."""
    write_json(folder / RUN_FILE, {"kind": RUN_KIND, **record})


def write_comparison(folder: Path, record: dict) -> None:
    """``comparison.json`` of a multi-estimator ``OUT_DIR``; ``record["estimators"]`` lists the folders."""
    write_json(folder / COMPARISON_FILE, {"kind": COMPARISON_KIND, **record})


def _fmt(value, digits: int) -> str:
    if value is None or _isnan(value):
        return "—"
    return f"{value:.{digits}f}"


def format_table(docs: dict[str, dict]) -> str:
    """A readable table of {label: metrics document}: one row per sequence and estimator.

    With several estimators the best t_rel of each sequence is starred. Over several sequences,
    row ``mean`` is the per-sequence (unweighted) mean and row ``pooled`` the devkit's mean over
    all segments; a footnote says so.
    """
    header = ["seq", "estimator", "t_rel %", "r_rel °/100m", "ATE m", "RTE m", "RRE °", "frames", "fps"]
    rows: list[list[str]] = []
    starred = False
    sequences = sorted({s for d in docs.values() for s in d["sequences"]})
    for seq in [*sequences, "mean"]:
        entries = {lab: (d["mean"] if seq == "mean" else d["sequences"].get(seq)) for lab, d in docs.items()}
        trels = {lab: e["t_rel_pct"] for lab, e in entries.items() if e and e.get("t_rel_pct") is not None}
        best = min(trels, key=trels.get) if len(docs) > 1 and trels else None
        for lab, e in entries.items():
            if not e:
                continue
            star = "*" if lab == best else ""
            starred = starred or bool(star)
            rows.append(
                [
                    seq,
                    lab + star,
                    _fmt(e.get("t_rel_pct"), 3),
                    _fmt(e.get("r_rel_deg_per_100m"), 3),
                    _fmt(e.get("ate_m"), 3),
                    _fmt(e.get("rte_m"), 4),
                    _fmt(e.get("rre_deg"), 4),
                    str(e.get("frames") if e.get("frames") is not None else "—"),
                    _fmt(e.get("fps"), 1),
                ]
            )
    for lab, d in docs.items():
        pooled = d.get("pooled") or {}
        if len(d["sequences"]) > 1 and pooled.get("t_rel_pct") is not None:
            rows.append(["pooled", lab, _fmt(pooled.get("t_rel_pct"), 3), _fmt(pooled.get("r_rel_deg_per_100m"), 3),
                         *["—"] * 5])
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    line = "  ".join(h.ljust(w) if i < 2 else h.rjust(w) for i, (h, w) in enumerate(zip(header, widths, strict=True)))
    out = [line, "-" * len(line)]
    for r in rows:
        out.append("  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))))
    if starred:
        out.append("* lowest t_rel of the sequence")
    if any(e.get("t_rel_pct") is None and e.get("ground_truth") is not False
           for d in docs.values() for e in d["sequences"].values()):
        out.append(f"t_rel —: the drive is shorter than the shortest devkit segment ({min(LENGTHS):g} m) "
                   "or has no segment both of whose ends were estimated")
    if any(len(d["sequences"]) > 1 for d in docs.values()):
        out.append("mean: per-sequence mean (unweighted over sequences); "
                   "pooled: the devkit's mean over all segments (the leaderboard's figure)")
    return "\n".join(out)


# --- the reader -----------------------------------------------------------------------------


def read_json(path: Path) -> Any:
    """Parse a JSON file; a missing or malformed file is an :class:`InputError` naming it."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", path) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON: {exc.msg}", path, exc.lineno) from None


@dataclass
class Evaluation:
    """One estimator's folder of an evaluate ``OUT_DIR``: its run record and figures, checked."""

    folder: Path
    run: dict
    """``run.json`` as written by :func:`write_run`."""
    metrics: dict
    """``metrics.json`` as written by :func:`write_metrics`."""
    comparison: dict | None = None
    """The ``comparison.json`` of the ``OUT_DIR`` the folder belongs to (``None`` for a lone folder)."""

    @property
    def run_path(self) -> Path:
        return self.folder / RUN_FILE

    @property
    def metrics_path(self) -> Path:
        return self.folder / METRICS_FILE

    @property
    def estimator(self) -> dict:
        """The run record's estimator: ``name``, ``label``, ``spec``, ``params``, ``config``."""
        return self.run.get("estimator") or {}

    @property
    def name(self) -> str:
        """Registry name of the estimator (``icp``, ``deep``, ``file`` …)."""
        return str(self.estimator.get("name") or self.metrics.get("estimator") or self.folder.name)

    @property
    def recorded_label(self) -> str:
        """The label evaluate gave the estimator."""
        return str(self.estimator.get("label") or self.metrics.get("estimator") or self.folder.name)

    @property
    def align(self) -> str:
        return str(self.run.get("align") or self.metrics.get("align") or "none")

    @property
    def devkit(self) -> str:
        """The drift arithmetic it was scored with: ``float64`` (the devkit's definition) or ``float32``."""
        return str(self.run.get("devkit") or "float64")

    @property
    def sequences(self) -> list[str]:
        return sorted(self.metrics["sequences"])

    @property
    def dataset(self) -> dict:
        """``root`` (as recorded) and ``sequences`` (``{NN: {frames, ground_truth_sha256}}``)."""
        d = self.run.get("dataset")
        return d if isinstance(d, dict) else {}

    def value(self, sequence: str, key: str) -> float | None:
        """A per-sequence figure of ``metrics.json`` (``None`` where it has none)."""
        v = (self.metrics["sequences"].get(sequence) or {}).get(key)
        return None if v is None else float(v)

    def mean(self, key: str) -> float | None:
        v = (self.metrics.get("mean") or {}).get(key)
        return None if v is None else float(v)

    def has_ground_truth(self, sequence: str) -> bool:
        return (self.metrics["sequences"].get(sequence) or {}).get("ground_truth", True) is not False

    def ground_truth_sha256(self, sequence: str) -> str | None:
        """The checksum run.json records for the sequence's ground truth (else of ``gt/NN.txt``)."""
        info = (self.dataset.get("sequences") or {}).get(sequence) or {}
        if "ground_truth_sha256" in info:
            return info["ground_truth_sha256"]
        gt = self.ground_truth_file(sequence)
        return sha256_file(gt) if gt is not None else None

    def pose_frame(self, sequence: str) -> str:
        """The frame the sequence's poses are in: ``camera-0`` (KITTI) or ``scanner`` (a scan folder
        without ``calib.txt``), as evaluate recorded it (:data:`kittiodom.eval.style.POSE_FRAMES`)."""
        info = (self.dataset.get("sequences") or {}).get(sequence) or {}
        return str(info.get("pose_frame") or "camera-0")

    def trajectory_file(self, sequence: str) -> Path | None:
        """The estimate of a sequence (``None`` if the folder has none)."""
        return _file(self.folder / trajectory_name(sequence))

    def ground_truth_file(self, sequence: str) -> Path | None:
        """The ground truth the sequence was scored against (``None`` without one)."""
        return _file(self.folder / GROUND_TRUTH_DIR / trajectory_name(sequence))

    def table(self, sequence: str, table: str) -> pd.DataFrame | None:
        """A per-sequence table (:data:`TABLES`); ``None`` when absent or empty."""
        path = _file(self.folder / table_name(sequence, table))
        if path is None:
            return None
        try:
            df = pd.read_csv(path)
        except (pd.errors.EmptyDataError, pd.errors.ParserError) as exc:
            raise InputError(f"cannot read CSV: {exc}", path) from None
        return df if len(df) else None


def _file(path: Path) -> Path | None:
    return path if path.is_file() else None


def read_estimator_folder(folder: Path, comparison: dict | None = None) -> Evaluation:
    """One estimator's folder; :class:`InputError` naming the file when it is not an evaluate output."""
    run_path, metrics_path = folder / RUN_FILE, folder / METRICS_FILE
    missing = [p.name for p in (run_path, metrics_path) if not p.is_file()]
    if missing:
        raise InputError(
            f"not a `kittiodom evaluate` output: {' and '.join(missing)} missing "
            f"(expected {METRICS_FILE} + {RUN_FILE}, or {COMPARISON_FILE} with one folder per estimator)",
            folder,
        )
    run = read_json(run_path)
    if _kind(run) != RUN_KIND:
        raise InputError(f'not a `kittiodom evaluate` run record (expected "kind": "{RUN_KIND}")', run_path)
    metrics = read_json(metrics_path)
    if not isinstance(metrics, dict) or not isinstance(metrics.get("sequences"), dict):
        raise InputError('not an evaluate metrics file (no "sequences" object)', metrics_path)
    if not metrics["sequences"]:
        raise InputError("holds no sequences", metrics_path)
    for seq, vals in metrics["sequences"].items():
        sequence_key(seq, metrics_path)  # it names files (plots, tables)
        if not isinstance(vals, dict):
            raise InputError(f"sequence {seq!r}: expected an object of metrics", metrics_path)
        _check_values(vals, f"sequence {seq}", metrics_path)
    for group in ("mean", "pooled"):
        if metrics.get(group) is not None:
            if not isinstance(metrics[group], dict):
                raise InputError(f'"{group}": expected an object of metrics', metrics_path)
            _check_values(metrics[group], f'"{group}"', metrics_path)
    for seq in ((run.get("dataset") or {}).get("sequences") or {}) if isinstance(run.get("dataset"), dict) else ():
        sequence_key(seq, run_path)
    return Evaluation(folder=folder, run=run, metrics=metrics, comparison=comparison)


def _kind(record: Any) -> str | None:
    """What a record says it is: its ``kind``, or its provenance header's."""
    if not isinstance(record, dict):
        return None
    head = record.get("provenance")
    return record.get("kind") or (head.get("kind") if isinstance(head, dict) else None)


def _check_values(values: dict, what: str, where: Path) -> None:
    """Every figure of a metrics entry is a number or null (a hand-edited string would reach the tables)."""
    for key in ALL_KEYS:
        v = values.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or v != v or abs(v) == float("inf")):
            raise InputError(f"{what}: {key} must be a finite number or null, not {v!r:.60}", where)


def load_evaluation(path: str | Path) -> list[Evaluation]:
    """The estimators of one ``kittiodom evaluate`` output folder, in the order evaluate wrote them."""
    path = Path(path)
    if not path.exists():
        raise InputError("no such result folder", path)
    if not path.is_dir():
        raise InputError("not a folder (give the OUT_DIR of `kittiodom evaluate`)", path)
    comparison_path = path / COMPARISON_FILE
    if not comparison_path.is_file():
        return [read_estimator_folder(path)]
    comparison = read_json(comparison_path)
    if _kind(comparison) != COMPARISON_KIND:
        raise InputError(f'not an evaluate comparison (expected "kind": "{COMPARISON_KIND}")', comparison_path)
    labels = comparison.get("estimators")
    if not isinstance(labels, list) or not labels:
        raise InputError('"estimators" must be a non-empty list of labels', comparison_path)
    out = []
    for label in labels:
        sub = member_path(path, label, "estimator folder", comparison_path)
        if not sub.is_dir():
            raise InputError(f"estimator folder {label!r} listed in {COMPARISON_FILE} is missing", sub)
        out.append(read_estimator_folder(sub, comparison))
    return out
