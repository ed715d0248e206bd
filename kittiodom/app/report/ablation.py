"""Ablations: estimators of the same kind whose settings differ (the paper's Figures 5–9).

Settings are the estimator's ``config`` and ``params`` from its run record plus, for the deep
model, the training run's (:meth:`~kittiodom.estimators.deep.runfolder.RunFolder.settings`:
sampling ``8k4k``/``4k2k``/``6k``, loss ``comp``/``indiv``, labels ``euler``/``tmat``,
iterations). Paths, devices and bookkeeping fields are ignored: they differ between any two runs
without being a setting.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from kittiodom.app.report.runs import EstimatorResult
from kittiodom.app.report.training import run_of
from kittiodom.estimators.deep.runfolder import RunFolder

_IGNORED = ("checkpoint", "dir", "path", "shards", "out", "device", "created", "version", "workers", "resume",
            "best", "history", "command", "format", "complete", "elapsed", "progress", "quiet", "num_workers",
            "amp")


@dataclass
class Ablation:
    name: str
    """The estimator name whose variants are compared."""
    keys: list[str]
    """The settings that differ."""
    variants: list[tuple[EstimatorResult, dict[str, str]]]

    @property
    def setting(self) -> str:
        return display_key(self.keys[0]) if len(self.keys) == 1 else "variant"

    @property
    def headers(self) -> list[str]:
        return [display_key(k) for k in self.keys]

    def value(self, variant: dict[str, str]) -> str:
        return ", ".join(f"{variant[k]}" for k in self.keys)


def _flatten(obj, prefix: str, out: dict[str, str]) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    elif isinstance(obj, (str, int, float, bool)) or obj is None:
        out[prefix] = str(obj)
    elif isinstance(obj, list) and all(isinstance(x, (str, int, float, bool)) for x in obj):
        out[prefix] = json.dumps(obj)


def _ignored(key: str) -> bool:
    leaf = key.rsplit(".", 1)[-1].lower()
    words = set(leaf.split("_"))
    return leaf in _IGNORED or bool(words & set(_IGNORED))


def settings(result: EstimatorResult, training: list[RunFolder] = ()) -> dict[str, str]:
    """Flat ``{setting: value}`` of an estimator (training settings prefixed ``train.``)."""
    est = result.estimator
    flat: dict[str, str] = {}
    _flatten(est.get("config") or {}, "", flat)
    _flatten(est.get("params") or {}, "", flat)
    run = run_of(result, list(training))
    if run is not None:
        _flatten(run.settings(), "train", flat)
    if "iterations" in flat:  # what the estimator used, not how many the run holds
        flat.pop("train.train_config.iterations", None)
    return {k: v for k, v in flat.items() if not _ignored(k)}


def find_ablations(results: list[EstimatorResult], training: list[RunFolder]) -> list[Ablation]:
    """One :class:`Ablation` per estimator name with at least two variants that differ in settings."""
    groups: dict[str, list[EstimatorResult]] = {}
    for r in results:
        groups.setdefault(r.name, []).append(r)
    out = []
    for name, members in groups.items():
        if len(members) < 2:
            continue
        flat = [settings(r, training) for r in members]
        keys = sorted({k for f in flat for k in f})
        differing = _representatives([k for k in keys if len({f.get(k, "—") for f in flat}) > 1], flat)
        if not differing:
            continue
        variants = [(r, {k: f.get(k, "—") for k in differing}) for r, f in zip(members, flat, strict=True)]
        if len(differing) == 1:
            variants.sort(key=lambda rv: _sort_key(rv[1][differing[0]]))
        out.append(Ablation(name=name, keys=differing, variants=variants))
    return out


_PRIMARY = ("iterations", "sampling.name", "loss", "labels", "preset")


def _rank(key: str) -> tuple[int, int]:
    for i, p in enumerate(_PRIMARY):
        if key == p or key.endswith("." + p):
            return (i, len(key))
    return (len(_PRIMARY), len(key))


def _representatives(keys: list[str], flat: list[dict[str, str]]) -> list[str]:
    """One key per group of settings that vary together (e.g. sampling name and its point counts)."""
    groups: dict[tuple, list[str]] = {}
    for k in keys:
        values = [f.get(k, "—") for f in flat]
        first_seen: dict[str, int] = {}
        partition = tuple(first_seen.setdefault(v, len(first_seen)) for v in values)
        groups.setdefault(partition, []).append(k)
    return sorted((min(g, key=_rank) for g in groups.values()), key=_rank)


def display_key(key: str) -> str:
    """``train.sampling.name`` → ``sampling``, ``train.train_config.loss`` → ``loss``."""
    parts = key.split(".")
    if parts[-1] == "name" and len(parts) > 1:
        return parts[-2]
    return parts[-1]


def _sort_key(value: str):
    try:
        return (0, float(value), "")
    except ValueError:
        return (1, 0.0, value)
