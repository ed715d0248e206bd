"""The paper's temporal ablation (Section 4.3, Figure "Comparison of the performance of the temporal
model"): the temporal variants (``deep-temporal``, one per feature level) beside the registration
model after each iteration (``deep``), per sequence, with time per frame.
"""

from __future__ import annotations

from kittiodom.app.report.runs import EstimatorResult, mean_sequences, summary_value
from kittiodom.app.report.training import run_of
from kittiodom.estimators.deep.runfolder import REGISTRATION_ESTIMATOR, TEMPORAL_ESTIMATOR, RunFolder, used_iterations

KEYS = ("t_rel_pct", "r_rel_deg_per_100m", "rte_m", "rre_deg", "runtime_ms_per_frame")
HEADER = ["Sequence", "Estimator", "model", "t_rel (%)", "r_rel (deg/100 m)", "RTE mean (m)", "RRE mean (°)",
          "ms/frame"]


def describe(result: EstimatorResult, runs: list[RunFolder]) -> str | None:
    """``registration, iterations 1..K`` or ``temporal, LEVEL, window W``; ``None`` for other estimators."""
    run = run_of(result, runs)
    if result.name == REGISTRATION_ESTIMATOR:
        k = used_iterations(result.estimator)
        if k is None and run is not None:
            k = len(run.curves)
        return f"registration, iterations 1–{k}" if k and k > 1 else "registration, iteration 1"
    if result.name == TEMPORAL_ESTIMATOR:
        level, window = run.temporal_model() if run is not None else ("?", "?")
        return f"temporal, {level}, window {window}"
    return None


def temporal_table(results: list[EstimatorResult], runs: list[RunFolder], sequences: list[str]):
    """``(header, rows, records)`` of the temporal ablation, or ``None`` without a ``deep-temporal`` result."""
    if not any(r.name == TEMPORAL_ESTIMATOR for r in results):
        return None
    chosen = [(r, describe(r, runs)) for r in results if r.name in (REGISTRATION_ESTIMATOR, TEMPORAL_ESTIMATOR)]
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
