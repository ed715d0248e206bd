"""The report's tables: each as a rendered :class:`Table` block and as a tidy DataFrame for CSV.

Figures are taken from the ``metrics.json`` files as they are; the rendered tables round them
(2 decimals for drift, as the paper's Table 3; 3 for ATE; 4 for RTE / RRE), the CSVs keep full
precision. The best measured value of each row is bold; quoted columns never take part.

Rows (:func:`kittiodom.app.report.runs.summary_rows`): each sequence, then over several the test
sequences' mean (09–10 among others), ``mean (macro)`` (unweighted over all sequences) and
``pooled (micro)`` (over every segment / pair / frame of all sequences; the devkit's pooled drift).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from kittiodom.app.report.document import Table
from kittiodom.app.report.literature import Literature
from kittiodom.app.report.runs import MICRO_ROW, EstimatorResult, summary_rows
from kittiodom.app.report.statistics import Scored, micro_values

T_KEY, R_KEY = "t_rel_pct", "r_rel_deg_per_100m"
DASH = "—"
QUOTED_SUFFIX = " [quoted]"

ATE_COLUMNS = [
    # (metrics key, header, decimals)
    ("ate_m", "ATE RMSE (m)", 3),
    ("ate_mean_m", "mean (m)", 3),
    ("ate_median_m", "median (m)", 3),
    ("ate_std_m", "std (m)", 3),
    ("ate_max_m", "max (m)", 3),
    ("ate_rot_deg", "rotational ATE RMSE (°)", 3),
    ("ate_rot_max_deg", "rotational max (°)", 3),
]
FRAME_COLUMNS = [
    ("rte_m", "RTE mean (m)", 4),
    ("rte_rmse_m", "RMSE (m)", 4),
    ("rte_median_m", "median (m)", 4),
    ("rte_std_m", "std (m)", 4),
    ("rte_max_m", "max (m)", 4),
    ("rre_deg", "RRE mean (°)", 4),
    ("rre_rmse_deg", "RMSE (°)", 4),
    ("rre_median_deg", "median (°)", 4),
    ("rre_std_deg", "std (°)", 4),
    ("rre_max_deg", "max (°)", 4),
]
SUMMARISED = (("t_rel_pct", "t_rel (%)", 2), ("r_rel_deg_per_100m", "r_rel (deg/100 m)", 2), ("ate_m", "ATE (m)", 3),
              ("rte_m", "RTE mean (m)", 4), ("rre_deg", "RRE mean (°)", 4))
"""(metrics key, header, decimals) of the headline figures: shown with intervals, summarised over runs."""
INTERVAL_COLUMNS = SUMMARISED


def fmt(value: float | None, decimals: int) -> str:
    if value is None or not math.isfinite(value):
        return DASH
    return f"{value:.{decimals}f}"


def fmt_interval(estimate: float, low: float, high: float, decimals: int) -> str:
    """``"1.13 [1.05, 1.22]"``."""
    if not math.isfinite(estimate):
        return DASH
    return f"{estimate:.{decimals}f} [{fmt(low, decimals)}, {fmt(high, decimals)}]"


def _bold_min(values: list[float | None], decimals: int) -> list[str]:
    """Formatted values, the smallest in bold (only when there are at least two to compare)."""
    present = [v for v in values if v is not None and math.isfinite(v)]
    best = min(present) if len(present) >= 2 else None
    return [f"**{fmt(v, decimals)}**" if best is not None and v == best else fmt(v, decimals) for v in values]


def _mean(r: EstimatorResult, key: str, over: list[str]) -> float | None:
    """Unweighted mean of ``key`` over the sequences of ``over`` that have it (as ``metrics.json``'s ``mean``)."""
    values = [v for s in over if (v := r.value(s, key)) is not None and math.isfinite(v)]
    return float(np.mean(values)) if values else None


def _pooled(r: EstimatorResult, key: str, over: list[str], scored: Scored | None) -> float | None:
    """``key`` pooled over every item of ``over`` (micro): the devkit's pooled drift, frame pairs from the
    scored tables, ATE statistics from each sequence's (count-weighted) moments."""
    if key in (T_KEY, R_KEY):
        value = (r.metrics.get("pooled") or {}).get(key)
        return None if value is None else float(value)
    if key.startswith(("rte", "rre")):
        return micro_values(scored, r.label).get(key) if scored is not None else None
    over = [s for s in over if r.value(s, "ate_m") is not None and math.isfinite(r.value(s, "ate_m"))]
    n = [r.value(s, "frames") for s in over]
    if key in ("ate_median_m",) or not over or any(v is None for v in n):
        return None
    n = np.asarray(n, float)

    def column(k: str) -> np.ndarray | None:
        values = [r.value(s, k) for s in over]
        return None if any(v is None or not math.isfinite(v) for v in values) else np.asarray(values, float)

    rms, mean, top = column("ate_m"), column("ate_mean_m"), column("ate_max_m")
    if key == "ate_m" and rms is not None:
        return float(np.sqrt((n * rms**2).sum() / n.sum()))
    if key == "ate_mean_m" and mean is not None:
        return float((n * mean).sum() / n.sum())
    if key == "ate_std_m" and rms is not None and mean is not None:
        pooled_mean = (n * mean).sum() / n.sum()
        return float(np.sqrt(max((n * rms**2).sum() / n.sum() - pooled_mean**2, 0.0)))
    if key == "ate_max_m" and top is not None:
        return float(top.max())
    rot, rot_max = column("ate_rot_deg"), column("ate_rot_max_deg")
    if key == "ate_rot_deg" and rot is not None:
        return float(np.sqrt((n * rot**2).sum() / n.sum()))
    if key == "ate_rot_max_deg" and rot_max is not None:
        return float(rot_max.max())
    return None


def row_value(r: EstimatorResult, key: str, over: list[str], pooling: str, scored: Scored | None = None
              ) -> float | None:
    """The figure ``key`` of a table row: one sequence's, the macro mean, or pooled (micro)."""
    if len(over) == 1:
        return r.value(over[0], key)
    if pooling == "micro":
        return _pooled(r, key, over, scored)
    return _mean(r, key, over)


def _quoted(method, over: list[str], pooling: str) -> tuple[float | None, float | None]:
    vals = [method.values[s] for s in over if s in method.values]
    if pooling == "micro" and len(over) > 1:
        return None, None  # quoted figures are per-sequence means: no segments to pool
    if not vals or len(vals) != len(over):
        return None, None
    return sum(v[0] for v in vals) / len(vals), sum(v[1] for v in vals) / len(vals)


def drift_table(
    results: list[EstimatorResult], sequences: list[str], literature: Literature | None = None
) -> tuple[Table, pd.DataFrame, Table]:
    """Table 3: rows = sequences and summary rows, columns = estimators, cells ``t_rel / r_rel``.

    Also returns the same figures with t_rel and r_rel in columns of their own (for LaTeX)."""
    header = ["Sequence"] + [r.label for r in results]
    if literature:
        header += [m.label + QUOTED_SUFFIX for m in literature.methods]
    split_header = ["Sequence"] + ["t_rel (%)", "r_rel (deg/100 m)"] * (len(header) - 1)
    rows, split_rows, records = [], [], []
    for title, over, pooling in summary_rows(sequences):
        t = [row_value(r, T_KEY, over, pooling) for r in results]
        rr = [row_value(r, R_KEY, over, pooling) for r in results]
        bt, br = _bold_min(t, 2), _bold_min(rr, 2)
        cells = [f"{a} / {b}" for a, b in zip(bt, br, strict=True)]
        split = [c for pair in zip(bt, br, strict=True) for c in pair]
        for r, tv, rv in zip(results, t, rr, strict=True):
            records.append({"sequence": title, "kind": "measured", "method": r.label, T_KEY: tv, R_KEY: rv})
        if literature:
            for m in literature.methods:
                qt, qr = _quoted(m, over, pooling)
                cells.append(f"{fmt(qt, 2)} / {fmt(qr, 2)}")
                split += [fmt(qt, 2), fmt(qr, 2)]
                records.append({"sequence": title, "kind": "quoted", "method": m.label, T_KEY: qt, R_KEY: qr})
        rows.append([title] + cells)
        split_rows.append([title] + split)
    table = Table(header=header, rows=rows, name="drift")
    latex = Table(header=split_header, rows=split_rows, name="drift",
                  groups=[("", 1)] + [(label, 2) for label in header[1:]])
    if literature:
        n = len(results)
        table.groups = [("", 1), ("measured here", n), ("quoted from the literature (not measured)",
                                                         len(literature.methods))]
        table.muted_from = 1 + n
    return table, pd.DataFrame.from_records(records, columns=["sequence", "kind", "method", T_KEY, R_KEY]), latex


def _errors(results: list[EstimatorResult], sequences: list[str], columns: list[tuple[str, str, int]], name: str,
            scored: Scored | None, counts: bool) -> tuple[Table, pd.DataFrame]:
    header = ["Sequence", "Estimator"] + [h for _, h, _ in columns] + (["frames", "failed frames"] if counts else [])
    rows, records = [], []
    for title, over, pooling in summary_rows(sequences):
        values = {key: [row_value(r, key, over, pooling, scored) for r in results] for key, _, _ in columns}
        shown = {key: _bold_min(values[key], d) for key, _, d in columns}
        for i, r in enumerate(results):
            frames = sum(int(r.value(s, "frames") or 0) for s in over)
            failed = sum(int(r.value(s, "failed_frames") or 0) for s in over)
            rows.append([title, r.label] + [shown[key][i] for key, _, _ in columns]
                        + ([str(frames), str(failed)] if counts else []))
            rec = {"sequence": title, "estimator": r.label, **{key: values[key][i] for key, _, _ in columns}}
            if counts:
                rec.update({"frames": frames, "failed_frames": failed})
            records.append(rec)
    align = ["l", "l"] + ["r"] * (len(header) - 2)
    return Table(header=header, rows=rows, align=align, name=name), pd.DataFrame.from_records(records)


def errors_table(results: list[EstimatorResult], sequences: list[str],
                 scored: Scored | None = None) -> tuple[Table, pd.DataFrame]:
    """ATE statistics (RMSE, mean, median, std, max; rotational RMSE and max) per row and estimator."""
    return _errors(results, sequences, ATE_COLUMNS, "ate", scored, counts=True)


def frame_errors_table(results: list[EstimatorResult], sequences: list[str],
                       scored: Scored | None = None) -> tuple[Table, pd.DataFrame]:
    """RTE and RRE statistics (mean, RMSE, median, std, max) per row and estimator."""
    return _errors(results, sequences, FRAME_COLUMNS, "errors", scored, counts=False)


DAGGER_KEYS = (T_KEY, R_KEY)
"""The figures whose cell is marked † where the item bootstrap stood in for the trajectory bootstrap
(the ATE then has no interval: its item bootstrap needs the positions)."""


def interval_table(frame: pd.DataFrame, results: list[EstimatorResult], sequences: list[str],
                   scheme: str = "trajectory") -> Table | None:
    """The headline figures with their intervals: rows (row, estimator), cells ``estimate [low, high]``;
    with ``scheme`` ``trajectory``, † marks drift and ATE cells the trajectory bootstrap could not give."""
    if frame.empty:
        return None
    by = {(row.row, row.estimator, row.statistic): row for row in frame.itertuples()}
    header = ["Sequence", "Estimator"] + [h for _, h, _ in INTERVAL_COLUMNS]
    rows = []
    for title, _, _ in summary_rows(sequences):
        for r in results:
            cells = []
            for key, _, decimals in INTERVAL_COLUMNS:
                x = by.get((title, r.label, key))
                cells.append(DASH if x is None else fmt_interval(x.estimate, x.low, x.high, decimals)
                             + ("†" if scheme == "trajectory" and x.scheme == "item" and key in DAGGER_KEYS else ""))
            if any(c != DASH for c in cells):
                rows.append([title, r.label] + cells)
    return Table(header=header, rows=rows, align=["l", "l"] + ["r"] * len(INTERVAL_COLUMNS), name="intervals")


_PAIRED_NAMES = {"t_rel_pct": ("t_rel", "percentage points", 3), "r_rel_deg_per_100m": ("r_rel", "deg/100 m", 3),
                 "rte_m": ("RTE", "m", 4), "rre_deg": ("RRE", "°", 4)}


def _p(p: float) -> str:
    return f"{p:.4f}" if p >= 0.0001 else f"{p:.1e}"


def paired_table(frame: pd.DataFrame, sequences: list[str]) -> Table | None:
    """Which differences hold: per compared pair and statistic, ``A − B`` with its interval, the p-value of
    the paired block test, Holm's adjusted p, and the verdict, on the pooled row (one sequence: that one)."""
    if frame.empty:
        return None
    row = sequences[0] if len(sequences) == 1 else MICRO_ROW
    shown = frame[frame["row"] == row]
    if shown.empty:
        return None
    level = float(shown["level"].iloc[0])
    header = ["A", "B", "statistic", "A − B [interval]", "p", "p (Holm)", f"at {level:.0%}"]
    rows = []
    for x in shown.itertuples():
        name, unit, decimals = _PAIRED_NAMES[x.statistic]
        if x.holds:
            verdict = "**A lower**" if x.difference < 0 else "**B lower**"
        else:
            verdict = "not different"
        rows.append([x.a, x.b, f"{name} ({unit})", fmt_interval(x.difference, x.low, x.high, decimals), _p(x.p_value),
                     _p(x.p_holm), verdict])
    return Table(header=header, rows=rows, align=["l", "l", "l", "r", "r", "r", "l"], name="paired")


def runs_table(frame: pd.DataFrame, sequences: list[str]) -> Table | None:
    """Several runs of one method: per group and row, each figure as ``mean ± std [interval over runs]``."""
    if frame.empty:
        return None
    by = {(x.group, x.row, x.statistic): x for x in frame.itertuples()}
    header = ["Group", "Sequence", "runs"] + [h for _, h, _ in SUMMARISED]
    rows = []
    for group in dict.fromkeys(frame["group"]):
        for title, _, _ in summary_rows(sequences):
            cells, runs = [], 0
            for key, _, d in SUMMARISED:
                x = by.get((group, title, key))
                if x is None or not math.isfinite(x.mean):
                    cells.append(DASH)
                    continue
                runs = max(runs, int(x.runs))
                spread = "" if not math.isfinite(x.std) else f" ± {x.std:.{d}f} [{x.low:.{d}f}, {x.high:.{d}f}]"
                cells.append(f"{x.mean:.{d}f}{spread}")
            if runs:
                rows.append([group, title, str(runs)] + cells)
    return Table(header=header, rows=rows, align=["l", "l", "r"] + ["r"] * len(SUMMARISED), name="runs")


def benchmark_table(results: list[EstimatorResult], sequences: list[str]) -> tuple[Table, pd.DataFrame]:
    """What ran, how well, how fast (:mod:`kittiodom.app.benchmark`): one row per estimator with its method,
    packages and versions as recorded, parameters, mean drift and errors over the sequences and ms/frame."""
    from kittiodom.app.benchmark import benchmark_frame

    frame = benchmark_frame(results, [r.label for r in results])
    rows = []
    columns = (("t_rel_pct", 2), ("r_rel_deg_per_100m", 2), ("rte_m", 4), ("rre_deg", 4))
    shown = {key: _bold_min([None if pd.isna(v) else float(v) for v in frame[key]], d) for key, d in columns}
    for i, x in enumerate(frame.itertuples()):
        ms = None if pd.isna(x.runtime_ms_per_frame) else float(x.runtime_ms_per_frame)
        rows.append([x.estimator, x.method, x.packages if isinstance(x.packages, str) else DASH, x.parameters,
                     *[shown[key][i] for key, _ in columns], fmt(ms, 1), str(x.frames)])
    over = f"mean over {len(sequences)} sequences (macro)" if len(sequences) > 1 else sequences[0]
    header = ["Estimator", "method", "packages", "parameters", f"t_rel (%), {over}", "r_rel (deg/100 m)",
              "RTE mean (m)", "RRE mean (°)", "runtime (ms/frame)", "frames"]
    return Table(header=header, rows=rows, align=["l"] * 4 + ["r"] * 6, name="benchmark"), frame
