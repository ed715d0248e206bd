"""Result files of ``kittiodom evaluate`` (layout in the README, "Evaluate").

Everything is written into a staging folder by the command and moved into place when complete;
the functions here only write into the folder they are given.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from kittiodom.atomic import write_json, write_text
from kittiodom.eval.metrics import METRIC_KEYS, SequenceMetrics
from kittiodom.provenance import jsonable
from kittiodom.provenance import sha256_file as sha256_file  # re-exported: its home is kittiodom.provenance

EXTRA_KEYS = ("runtime_ms_per_frame", "fps", "failed_frames")
ALL_KEYS = METRIC_KEYS + EXTRA_KEYS


def write_csv(path: Path, frame: pd.DataFrame) -> None:
    """Write a table as CSV (no index, 10 significant digits) atomically."""
    write_text(path, frame.to_csv(index=False, float_format="%.10g"))


def write_sequence_tables(folder: Path, seq: str, m: SequenceMetrics) -> None:
    """NN_drift.csv, NN_drift_length.csv, NN_drift_speed.csv and NN_errors.csv."""
    s = m.segments
    write_csv(
        folder / f"{seq}_drift.csv",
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
    write_csv(folder / f"{seq}_drift_length.csv", pd.DataFrame(s.by_length(), columns=["length_m", *cols]))
    write_csv(folder / f"{seq}_drift_speed.csv", pd.DataFrame(s.by_speed(), columns=["speed_mps", *cols]))
    write_csv(folder / f"{seq}_errors.csv", pd.DataFrame({"frame": m.pair_frames, "rte_m": m.rte_m, "rre_deg": m.rre_deg}))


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
    write_json(folder / "metrics.json", doc)
    rows = [{"sequence": k, **{key: v.get(key) for key in ALL_KEYS}} for k, v in doc["sequences"].items()]
    rows.append({"sequence": "mean", **doc["mean"]})
    write_csv(folder / "metrics.csv", pd.DataFrame(rows, columns=["sequence", *ALL_KEYS]))
    return doc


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
    sequences = sorted({s for d in docs.values() for s in d["sequences"]})
    for seq in [*sequences, "mean"]:
        entries = {lab: (d["mean"] if seq == "mean" else d["sequences"].get(seq)) for lab, d in docs.items()}
        trels = {lab: e["t_rel_pct"] for lab, e in entries.items() if e and e.get("t_rel_pct") is not None}
        best = min(trels, key=trels.get) if len(docs) > 1 and trels else None
        for lab, e in entries.items():
            if not e:
                continue
            star = "*" if lab == best else ""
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
    if len(docs) > 1:
        out.append("* lowest t_rel of the sequence")
    if any(len(d["sequences"]) > 1 for d in docs.values()):
        out.append("mean: per-sequence mean (unweighted over sequences); "
                   "pooled: the devkit's mean over all segments (the leaderboard's figure)")
    return "\n".join(out)
