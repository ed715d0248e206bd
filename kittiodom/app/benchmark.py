"""One row per estimator of an evaluation: what ran, how well, how fast — the table to cite.

Each row records the method, the packages whose code computed the estimates and their versions
(as recorded when ``evaluate`` ran: ``run.json``'s ``estimator.packages``, or, for older outputs,
the versions of its provenance header), the ``--param`` settings given (the rest are the
defaults, in ``run.json``'s ``config``), the drift and frame-to-frame errors (the mean over the
sequences, ``macro``, and the devkit's pooled t_rel, ``micro``) and the wall-clock time per frame.
``evaluate`` writes it as ``benchmark.csv`` beside ``comparison.csv``; ``report`` shows it.
"""

from __future__ import annotations

import json

import pandas as pd

from kittiodom.eval.results import Evaluation

COLUMNS = ["estimator", "method", "packages", "kittiodom", "parameters", "t_rel_pct", "r_rel_deg_per_100m",
           "t_rel_pooled_pct", "rte_m", "rre_deg", "runtime_ms_per_frame", "fps", "frames", "failed_frames",
           "sequences"]


def recorded_packages(ev: Evaluation) -> str | None:
    """The versions of the packages the estimator runs on, as recorded at evaluation time."""
    from kittiodom.estimators.registry import wrapped_packages

    packages = ev.estimator.get("packages")
    if packages:
        return str(packages)
    versions = (ev.run.get("provenance") or {}).get("versions") or {}
    names = wrapped_packages(ev.name)
    if not names or not all(n in versions for n in names):
        return None
    return ", ".join(f"{n} {versions[n]}" for n in names)


def parameters(ev: Evaluation) -> str:
    """The ``--param`` settings of the run, ``KEY=VALUE`` sorted, or ``defaults``."""
    params = ev.estimator.get("params") or {}
    if not params:
        return "defaults"
    return ", ".join(f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in sorted(params.items()))


def benchmark_frame(evaluations: list[Evaluation], labels: list[str] | None = None) -> pd.DataFrame:
    """The benchmark rows of ``evaluations`` (labelled ``labels``, default their recorded labels)."""
    records = []
    for i, ev in enumerate(evaluations):
        frames = [ev.value(s, "frames") for s in ev.sequences]
        failed = [ev.value(s, "failed_frames") for s in ev.sequences]
        pooled = (ev.metrics.get("pooled") or {}).get("t_rel_pct")
        records.append({
            "estimator": labels[i] if labels else ev.recorded_label,
            "method": ev.name,
            "packages": recorded_packages(ev),
            "kittiodom": (ev.run.get("provenance") or {}).get("version"),
            "parameters": parameters(ev),
            "t_rel_pct": ev.mean("t_rel_pct"),
            "r_rel_deg_per_100m": ev.mean("r_rel_deg_per_100m"),
            "t_rel_pooled_pct": None if pooled is None else float(pooled),
            "rte_m": ev.mean("rte_m"),
            "rre_deg": ev.mean("rre_deg"),
            "runtime_ms_per_frame": ev.mean("runtime_ms_per_frame"),
            "fps": ev.mean("fps"),
            "frames": int(sum(f for f in frames if f is not None)),
            "failed_frames": int(sum(f for f in failed if f is not None)),
            "sequences": " ".join(ev.sequences),
        })
    return pd.DataFrame.from_records(records, columns=COLUMNS)
