"""Loading the outputs of ``kittiodom evaluate`` for a report.

A result folder is either a single-estimator folder (``metrics.json`` + ``run.json``) or a
multi-estimator folder (``comparison.json`` and one sub-folder per estimator). Every estimator
found becomes one :class:`EstimatorResult`; :func:`load_results` checks that all of them were
scored on the same sequences against the same ground truth.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kittiodom.errors import InputError
from kittiodom.provenance import sha256_file
from kittiodom.validate import member_path, sequence_key

RUN_KIND = "kittiodom-evaluate"
COMPARISON_KIND = "kittiodom-comparison"
TEST_SEQUENCES = ("09", "10")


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
class EstimatorResult:
    """One estimator's evaluate output (one folder with ``metrics.json`` and ``run.json``)."""

    label: str
    """Column label in the report; unique within a report."""
    folder: Path
    run: dict
    metrics: dict
    source: Path
    """The RESULT_DIR given on the command line that this folder came from."""
    comparison: dict | None = None
    extra: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        """Registry name of the estimator (``icp``, ``deep``, ``file`` …)."""
        est = self.run.get("estimator") or {}
        return str(est.get("name") or self.metrics.get("estimator") or self.label)

    @property
    def original_label(self) -> str:
        est = self.run.get("estimator") or {}
        return str(est.get("label") or self.metrics.get("estimator") or self.folder.name)

    @property
    def sequences(self) -> list[str]:
        return sorted(self.metrics["sequences"])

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
        seqs = ((self.run.get("dataset") or {}).get("sequences")) or {}
        info = seqs.get(sequence) or {}
        if "ground_truth_sha256" in info:
            return info["ground_truth_sha256"]
        gt = self.folder / "gt" / f"{sequence}.txt"
        if gt.is_file():
            return sha256_file(gt)
        return None

    def simulation(self, sequence: str) -> dict | None:
        """The ``kittiodom simulate`` configuration of a simulated sequence (``None`` for real data,
        or when the dataset is not on this machine)."""
        root = (self.run.get("dataset") or {}).get("root")
        path = Path(root) / "sequences" / sequence / "simulation.json" if root else None
        if path is None or not path.is_file():
            return None
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return None
        return doc.get("config") if isinstance(doc, dict) and isinstance(doc.get("config"), dict) else None

    def file(self, name: str) -> Path | None:
        p = self.folder / name
        return p if p.is_file() else None


def _load_estimator_folder(folder: Path, source: Path, comparison: dict | None = None) -> EstimatorResult:
    run_path, metrics_path = folder / "run.json", folder / "metrics.json"
    missing = [p.name for p in (run_path, metrics_path) if not p.is_file()]
    if missing:
        raise InputError(
            f"not a `kittiodom evaluate` output: {' and '.join(missing)} missing "
            "(expected metrics.json + run.json, or comparison.json with one folder per estimator)",
            folder,
        )
    run = read_json(run_path)
    if not isinstance(run, dict) or run.get("kind") != RUN_KIND:
        raise InputError(f'not a `kittiodom evaluate` run record (expected "kind": "{RUN_KIND}")', run_path)
    metrics = read_json(metrics_path)
    if not isinstance(metrics, dict) or not isinstance(metrics.get("sequences"), dict):
        raise InputError('not an evaluate metrics file (no "sequences" object)', metrics_path)
    if not metrics["sequences"]:
        raise InputError("holds no sequences", metrics_path)
    for seq, vals in metrics["sequences"].items():
        sequence_key(seq, metrics_path)  # it names files of the report (plots, tables)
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
    label = str((run.get("estimator") or {}).get("label") or metrics.get("estimator") or folder.name)
    return EstimatorResult(label=label, folder=folder, run=run, metrics=metrics, source=source, comparison=comparison)


def _check_values(values: dict, what: str, where: Path) -> None:
    """Every figure of a metrics entry is a number or null (a hand-edited string would reach the tables)."""
    from kittiodom.eval.results import ALL_KEYS

    for key in ALL_KEYS:
        v = values.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or v != v or abs(v) == float("inf")):
            raise InputError(f"{what}: {key} must be a finite number or null, not {v!r:.60}", where)


def load_result_dir(path: str | Path) -> list[EstimatorResult]:
    """The estimators of one ``kittiodom evaluate`` output folder, in the order evaluate wrote them."""
    path = Path(path)
    if not path.exists():
        raise InputError("no such result folder", path)
    if not path.is_dir():
        raise InputError("not a folder (give the OUT_DIR of `kittiodom evaluate`)", path)
    comparison_path = path / "comparison.json"
    if comparison_path.is_file():
        comparison = read_json(comparison_path)
        if not isinstance(comparison, dict) or comparison.get("kind") != COMPARISON_KIND:
            raise InputError(f'not an evaluate comparison (expected "kind": "{COMPARISON_KIND}")', comparison_path)
        labels = comparison.get("estimators")
        if not isinstance(labels, list) or not labels:
            raise InputError('"estimators" must be a non-empty list of labels', comparison_path)
        out = []
        for label in labels:
            sub = member_path(path, label, "estimator folder", comparison_path)
            if not sub.is_dir():
                raise InputError(f"estimator folder {label!r} listed in comparison.json is missing", sub)
            out.append(_load_estimator_folder(sub, path, comparison))
        return out
    return [_load_estimator_folder(path, path)]


def _unique_labels(results: list[EstimatorResult]) -> None:
    """Make labels unique across result folders: ``label (folder name)``, then ``-2``, ``-3``."""
    counts: dict[str, int] = {}
    for r in results:
        counts[r.label] = counts.get(r.label, 0) + 1
    seen: set[str] = set()
    for r in results:
        label = r.label
        if counts[label] > 1:
            label = f"{label} ({r.source.name})"
        base, n = label, 2
        while label in seen:
            label = f"{base}-{n}"
            n += 1
        seen.add(label)
        r.label = label


def check_consistent(results: list[EstimatorResult]) -> list[str]:
    """The common sequences of ``results``; an :class:`InputError` if they were scored differently."""
    if not results:
        raise InputError("no results to report (give one or more `kittiodom evaluate` output folders)")
    first = results[0]
    sequences = first.sequences
    for r in results[1:]:
        if r.sequences != sequences:
            raise InputError(
                f"results for different sequences: {' '.join(r.sequences)} here, "
                f"{' '.join(sequences)} in {first.folder}",
                r.folder / "metrics.json",
            )
    for r in results[1:]:
        if r.run.get("frames") != first.run.get("frames"):
            raise InputError(
                f"results for different frame ranges: --frames {r.run.get('frames') or 'all'} here, "
                f"{first.run.get('frames') or 'all'} in {first.folder}",
                r.folder / "run.json",
            )
    for seq in sequences:
        ref = first.ground_truth_sha256(seq)
        for r in results[1:]:
            sha = r.ground_truth_sha256(seq)
            if sha != ref:
                raise InputError(
                    f"sequence {seq} was scored against a different ground truth "
                    f"(sha256 {str(sha)[:12]}… here, {str(ref)[:12]}… in {first.folder})",
                    r.folder / "run.json",
                )
    return sequences


def load_results(paths: list[str | Path]) -> tuple[list[EstimatorResult], list[str]]:
    """All estimators of the given result folders (labels made unique) and their sequences."""
    if not paths:
        raise InputError("no result folders given")
    results: list[EstimatorResult] = []
    seen_folders: set[Path] = set()
    for p in paths:
        for r in load_result_dir(p):
            key = r.folder.resolve()
            if key in seen_folders:
                continue
            seen_folders.add(key)
            results.append(r)
    sequences = check_consistent(results)
    _unique_labels(results)
    return results, sequences


def mean_sequences(sequences: list[str]) -> tuple[list[str], str]:
    """The sequences the summary row averages (the test sequences 09–10 where present) and its title."""
    test = [s for s in sequences if s in TEST_SEQUENCES]
    if not test:
        return list(sequences), "mean"
    return test, "mean " + ("–".join([test[0], test[-1]]) if len(test) > 1 else test[0])


def summary_value(result: EstimatorResult, key: str, over: list[str]) -> float | None:
    """Unweighted mean of ``key`` over the sequences ``over`` that have it.

    When ``over`` is every sequence of the run, this is the ``mean`` figure of its metrics.json.
    """
    if sorted(over) == result.sequences:
        return result.mean(key)
    values = [v for s in over if (v := result.value(s, key)) is not None]
    return sum(values) / len(values) if values else None
