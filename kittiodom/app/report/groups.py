"""Several runs of one method: results that share a label, or a ``--group``, summarised over the runs.

A learned method's figures vary with the training seed and with the FPS draw; one run says little.
Results of different evaluate folders with the same recorded label (``--label``), or the labels a
``--group NAME=LABEL,LABEL,…`` names, form a group. Each figure is summarised over the group's
runs as mean ± standard deviation (ddof 1) and the Student-t interval of the mean,
``mean ± t_{(1+level)/2, n−1} · s / √n``: it describes the spread from run to run (seeds, draws),
which the bootstraps of one run do not (``docs/report.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from kittiodom.app.report.runs import EstimatorResult
from kittiodom.app.report.statistics import Scored
from kittiodom.app.report.tables import SUMMARISED, row_value
from kittiodom.errors import InputError


@dataclass
class Group:
    name: str
    members: list[EstimatorResult]


def parse_group(spec: str) -> tuple[str, list[str]]:
    """``NAME=LABEL,LABEL,…`` → (name, labels)."""
    name, sep, labels = spec.partition("=")
    members = [x.strip() for x in labels.split(",") if x.strip()]
    if not sep or not name.strip() or len(members) < 2:
        raise InputError(f"--group {spec!r}: expected NAME=LABEL,LABEL[,…] with at least two labels")
    return name.strip(), members


def find_groups(results: list[EstimatorResult], specs: list[str] | None = None) -> list[Group]:
    """The groups of ``results``: those of ``specs`` (labels as shown in the report), else the results
    of different folders that share a recorded label (at least two)."""
    if specs:
        by_label = {r.label: r for r in results}
        groups, used = [], set()
        for spec in specs:
            name, labels = parse_group(spec)
            missing = [x for x in labels if x not in by_label]
            if missing:
                raise InputError(f"--group {name}: no result labelled {', '.join(map(repr, missing))}; labels: "
                                 + ", ".join(by_label))
            twice = [x for x in labels if x in used]
            if twice:
                raise InputError(f"--group {name}: {', '.join(twice)} already in another group")
            used.update(labels)
            groups.append(Group(name, [by_label[x] for x in labels]))
        return groups
    shared: dict[str, list[EstimatorResult]] = {}
    for r in results:
        shared.setdefault(r.recorded_label, []).append(r)
    return [Group(name, members) for name, members in shared.items() if len(members) > 1]


def summary(values: list[float], level: float) -> dict[str, float]:
    """Mean, standard deviation (ddof 1) and the Student-t interval of the mean of the runs' ``values``."""
    from scipy import stats

    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], float)
    n = len(x)
    if n == 0:
        return {"runs": 0, "mean": math.nan, "std": math.nan, "low": math.nan, "high": math.nan}
    mean = float(x.mean())
    if n == 1:
        return {"runs": 1, "mean": mean, "std": math.nan, "low": math.nan, "high": math.nan}
    std = float(x.std(ddof=1))
    half = float(stats.t.ppf((1.0 + level) / 2.0, n - 1)) * std / math.sqrt(n)
    return {"runs": n, "mean": mean, "std": std, "low": mean - half, "high": mean + half}


def group_frame(groups: list[Group], rows: list[tuple[str, list[str], str]], level: float,
                scored: Scored | None = None) -> pd.DataFrame:
    """One record per group, row and figure: ``group, row, statistic, runs, mean, std, low, high, level``
    and the runs' own values (``values``, in the group's order)."""
    records = []
    for g in groups:
        for row, over, pooling in rows:
            for key, _, _ in SUMMARISED:
                values = [row_value(r, key, over, pooling, scored) for r in g.members]
                if all(v is None for v in values):
                    continue
                s = summary([v for v in values if v is not None], level)
                records.append({"group": g.name, "row": row, "statistic": key, **s, "level": level,
                                "values": ";".join("" if v is None else f"{v:.10g}" for v in values),
                                "members": ";".join(r.label for r in g.members)})
    return pd.DataFrame.from_records(records, columns=["group", "row", "statistic", "runs", "mean", "std", "low",
                                                       "high", "level", "values", "members"])
