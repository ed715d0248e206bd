"""The paper's temporal ablation (Section 4.3, Figure "Comparison of the performance of the temporal
model"): the temporal variants (``deep-temporal``, one per feature level) beside the registration
model after each iteration (``deep``), per sequence, with time per frame.
"""

from __future__ import annotations

from kittiodom.eval.report.runs import EstimatorResult, mean_sequences, summary_value
from kittiodom.eval.report.training import TrainingRun

KEYS = ("t_rel_pct", "r_rel_deg_per_100m", "rte_m", "rre_deg", "runtime_ms_per_frame")
HEADER = ["Sequence", "Estimator", "model", "t_rel (%)", "r_rel (deg/100 m)", "RTE mean (m)", "RRE mean (°)",
          "ms/frame"]


def _run_of(result: EstimatorResult, runs: list[TrainingRun]) -> TrainingRun | None:
    return next((run for run in runs if result.label in run.used_by), None)


def describe(result: EstimatorResult, runs: list[TrainingRun]) -> str | None:
    """``registration, iterations 1..K`` or ``temporal, LEVEL, window W``; ``None`` for other estimators."""
    run = _run_of(result, runs)
    config = (result.run.get("estimator") or {}).get("config") or {}
    if result.name == "deep":
        k = config.get("iterations")
        if k is None and run is not None:
            k = len(run.logs)
        return f"registration, iterations 1–{k}" if k and k > 1 else "registration, iteration 1"
    if result.name == "deep-temporal":
        model = (run.summary.get("config") if run is not None else None) or {}
        level = str(model.get("level", "?")).upper()
        return f"temporal, {level}, window {model.get('window', '?')}"
    return None


def temporal_table(results: list[EstimatorResult], runs: list[TrainingRun], sequences: list[str]):
    """``(header, rows, records)`` of the temporal ablation, or ``None`` without a ``deep-temporal`` result."""
    if not any(r.name == "deep-temporal" for r in results):
        return None
    chosen = [(r, describe(r, runs)) for r in results if r.name in ("deep", "deep-temporal")]
    groups = [(s, [s]) for s in sequences]
    if len(sequences) > 1:
        over, title = mean_sequences(sequences)
        groups.append((title, over))
    rows, records = [], []
    for title, over in groups:
        for r, what in chosen:
            v = {k: summary_value(r, k, over) if len(over) > 1 else r.value(over[0], k) for k in KEYS}
            rows.append([title, r.label, what, *(v[k] for k in KEYS)])
            records.append({"sequence": title, "estimator": r.label, "model": what, **v})
    return HEADER, rows, records
