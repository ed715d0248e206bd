"""The report's tables: each as a rendered :class:`Table` block and as a tidy DataFrame for CSV.

Figures are taken from the ``metrics.json`` files as they are; the rendered tables round them
(2 decimals for drift, as the paper's Table 3; 3 for ATE; 4 for RTE / RRE), the CSVs keep full
precision. The best measured value of each row is bold; quoted columns never take part.
"""

from __future__ import annotations

import math

import pandas as pd

from kittiodom.app.report.document import Table
from kittiodom.app.report.literature import Literature
from kittiodom.app.report.runs import EstimatorResult, mean_sequences, summary_value

T_KEY, R_KEY = "t_rel_pct", "r_rel_deg_per_100m"
DASH = "—"
QUOTED_SUFFIX = " [quoted]"

ERROR_COLUMNS = [
    # (metrics key, header, decimals)
    ("ate_m", "ATE (m)", 3),
    ("rte_m", "RTE mean (m)", 4),
    ("rte_rmse_m", "RTE RMSE (m)", 4),
    ("rre_deg", "RRE mean (°)", 4),
    ("rre_rmse_deg", "RRE RMSE (°)", 4),
]


def fmt(value: float | None, decimals: int) -> str:
    if value is None or not math.isfinite(value):
        return DASH
    return f"{value:.{decimals}f}"


def _bold_min(values: list[float | None], decimals: int) -> list[str]:
    """Formatted values, the smallest in bold (only when there are at least two to compare)."""
    present = [v for v in values if v is not None and math.isfinite(v)]
    best = min(present) if len(present) >= 2 else None
    return [f"**{fmt(v, decimals)}**" if best is not None and v == best else fmt(v, decimals) for v in values]


def _rows(sequences: list[str]) -> list[tuple[str, list[str]]]:
    """``(row title, sequences averaged)``: each sequence, then the summary row."""
    rows = [(s, [s]) for s in sequences]
    if len(sequences) > 1:
        over, title = mean_sequences(sequences)
        rows.append((title, over))
    return rows


def _value(r: EstimatorResult, key: str, over: list[str]) -> float | None:
    return r.value(over[0], key) if len(over) == 1 else summary_value(r, key, over)


def _quoted(method, over: list[str]) -> tuple[float | None, float | None]:
    vals = [method.values[s] for s in over if s in method.values]
    if not vals or len(vals) != len(over):
        return None, None
    return sum(v[0] for v in vals) / len(vals), sum(v[1] for v in vals) / len(vals)


def drift_table(
    results: list[EstimatorResult], sequences: list[str], literature: Literature | None = None
) -> tuple[Table, pd.DataFrame]:
    """Table 3: rows = sequences (+ mean), columns = estimators, cells ``t_rel / r_rel``."""
    header = ["Sequence"] + [r.label for r in results]
    if literature:
        header += [m.label + QUOTED_SUFFIX for m in literature.methods]
    rows, records = [], []
    for title, over in _rows(sequences):
        t = [_value(r, T_KEY, over) for r in results]
        rr = [_value(r, R_KEY, over) for r in results]
        cells = [f"{a} / {b}" for a, b in zip(_bold_min(t, 2), _bold_min(rr, 2), strict=True)]
        for r, tv, rv in zip(results, t, rr, strict=True):
            records.append({"sequence": title, "kind": "measured", "method": r.label, T_KEY: tv, R_KEY: rv})
        if literature:
            for m in literature.methods:
                qt, qr = _quoted(m, over)
                cells.append(f"{fmt(qt, 2)} / {fmt(qr, 2)}")
                records.append({"sequence": title, "kind": "quoted", "method": m.label, T_KEY: qt, R_KEY: qr})
        rows.append([title] + cells)
    table = Table(header=header, rows=rows)
    if literature:
        n = len(results)
        table.groups = [("", 1), ("measured here", n), ("quoted from the literature (not measured)",
                                                         len(literature.methods))]
        table.muted_from = 1 + n
    return table, pd.DataFrame.from_records(records, columns=["sequence", "kind", "method", T_KEY, R_KEY])


def errors_table(results: list[EstimatorResult], sequences: list[str]) -> tuple[Table, pd.DataFrame]:
    """ATE / RTE / RRE per sequence (and the summary row) and estimator."""
    header = ["Sequence", "Estimator"] + [h for _, h, _ in ERROR_COLUMNS] + ["frames", "failed frames"]
    rows, records = [], []
    for title, over in _rows(sequences):
        columns = []
        for key, _, decimals in ERROR_COLUMNS:
            columns.append(_bold_min([_value(r, key, over) for r in results], decimals))
        for i, r in enumerate(results):
            frames = sum(int(r.value(s, "frames") or 0) for s in over)
            failed = sum(int(r.value(s, "failed_frames") or 0) for s in over)
            rows.append([title, r.label] + [c[i] for c in columns] + [str(frames), str(failed)])
            rec = {"sequence": title, "estimator": r.label}
            rec.update({key: _value(r, key, over) for key, _, _ in ERROR_COLUMNS})
            rec.update({"frames": frames, "failed_frames": failed})
            records.append(rec)
    align = ["l", "l"] + ["r"] * (len(header) - 2)
    return Table(header=header, rows=rows, align=align), pd.DataFrame.from_records(records)


def runtime_table(results: list[EstimatorResult], sequences: list[str]) -> tuple[Table, pd.DataFrame] | None:
    """Runtime per frame and frames/s per estimator (mean over sequences); ``None`` if no run was timed."""
    if all(r.mean("runtime_ms_per_frame") is None for r in results):
        return None
    rows, records = [], []
    for r in results:
        ms, fps = r.mean("runtime_ms_per_frame"), r.mean("fps")
        frames = sum(int(r.value(s, "frames") or 0) for s in sequences)
        rows.append([r.label, fmt(ms, 1), fmt(fps, 2), str(frames)])
        records.append({"estimator": r.label, "runtime_ms_per_frame": ms, "fps": fps, "frames": frames})
    table = Table(header=["Estimator", "runtime (ms/frame)", "frames/s", "frames"], rows=rows)
    return table, pd.DataFrame.from_records(records)


def pooled_row(results: list[EstimatorResult]) -> list[str]:
    """The devkit's pooled ``t_rel / r_rel`` over all segments of all sequences, per estimator."""
    out = []
    for r in results:
        pooled = r.metrics.get("pooled") or {}
        t, rr = pooled.get(T_KEY), pooled.get(R_KEY)
        out.append(f"{fmt(None if t is None else float(t), 2)} / {fmt(None if rr is None else float(rr), 2)}")
    return out
