"""The ``kittiodom evaluate`` outputs of a report, read through :mod:`kittiodom.eval.results`.

Every estimator of every RESULT_DIR becomes one :class:`EstimatorResult` with a label unique in
the report; :func:`load_results` checks that all of them were scored on the same sequences and
frames against the same ground truth.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from kittiodom.errors import InputError
from kittiodom.eval.results import Evaluation, load_evaluation

TEST_SEQUENCES = ("09", "10")


@dataclass
class EstimatorResult(Evaluation):
    """One estimator's evaluate output, labelled for the report."""

    label: str = ""
    """Column label in the report; unique within a report."""
    source: str = ""
    """The RESULT_DIR this folder came from, as given on the command line."""

    def simulation(self, sequence: str) -> dict | None:
        """The ``kittiodom simulate`` configuration of a simulated sequence (``None`` for real data,
        or when the dataset is not on this machine)."""
        from kittiodom.sim.writer import MANIFEST

        root = self.dataset.get("root")
        path = Path(root) / "sequences" / sequence / MANIFEST if root else None
        if path is None or not path.is_file():
            return None
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return None
        return doc.get("config") if isinstance(doc, dict) and isinstance(doc.get("config"), dict) else None


def _unique_labels(results: list[EstimatorResult]) -> None:
    """Make labels unique across result folders: ``label (folder name)``, then ``-2``, ``-3``."""
    counts: dict[str, int] = {}
    for r in results:
        counts[r.label] = counts.get(r.label, 0) + 1
    seen: set[str] = set()
    for r in results:
        label = r.label
        if counts[label] > 1:
            label = f"{label} ({Path(r.source).name})"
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
                r.metrics_path,
            )
    for r in results[1:]:
        if r.run.get("frames") != first.run.get("frames"):
            raise InputError(
                f"results for different frame ranges: --frames {r.run.get('frames') or 'all'} here, "
                f"{first.run.get('frames') or 'all'} in {first.folder}",
                r.run_path,
            )
    for seq in sequences:
        ref = first.ground_truth_sha256(seq)
        for r in results[1:]:
            sha = r.ground_truth_sha256(seq)
            if sha != ref:
                raise InputError(
                    f"sequence {seq} was scored against a different ground truth "
                    f"(sha256 {str(sha)[:12]}… here, {str(ref)[:12]}… in {first.folder})",
                    r.run_path,
                )
    return sequences


def load_results(paths: list[str | Path]) -> tuple[list[EstimatorResult], list[str]]:
    """All estimators of the given result folders (labels made unique) and their sequences."""
    if not paths:
        raise InputError("no result folders given")
    results: list[EstimatorResult] = []
    seen_folders: set[Path] = set()
    for p in paths:
        for ev in load_evaluation(p):
            key = ev.folder.resolve()
            if key in seen_folders:
                continue
            seen_folders.add(key)
            fields = {f.name: getattr(ev, f.name) for f in dataclasses.fields(Evaluation)}
            results.append(EstimatorResult(**fields, label=ev.recorded_label, source=str(p)))
    sequences = check_consistent(results)
    _unique_labels(results)
    return results, sequences


MACRO_ROW = "mean (macro)"
"""Title of the row of the unweighted mean over all sequences of each sequence's figure."""
MICRO_ROW = "pooled (micro)"
"""Title of the row over every item of every sequence pooled (for the drift: the devkit's pooled mean)."""


def mean_sequences(sequences: list[str]) -> tuple[list[str], str]:
    """The sequences a single summary row averages (the test sequences 09–10 where present) and its title."""
    test = [s for s in sequences if s in TEST_SEQUENCES]
    if not test or len(test) == len(sequences):
        return list(sequences), MACRO_ROW
    return test, "mean " + ("–".join([test[0], test[-1]]) if len(test) > 1 else test[0]) + " (macro)"


def summary_rows(sequences: list[str]) -> list[tuple[str, list[str], str]]:
    """``(title, sequences, pooling)`` of every row of a table: each sequence; then, over several, the
    test sequences' mean (when 09–10 are among others), the mean over all (``macro``) and the pooled
    figure over all (``micro``)."""
    rows = [(s, [s], "micro") for s in sequences]
    if len(sequences) > 1:
        over, title = mean_sequences(sequences)
        if title != MACRO_ROW:
            rows.append((title, over, "macro"))
        rows += [(MACRO_ROW, list(sequences), "macro"), (MICRO_ROW, list(sequences), "micro")]
    return rows


def summary_value(result: EstimatorResult, key: str, over: list[str]) -> float | None:
    """Unweighted mean of ``key`` over the sequences ``over`` that have it.

    When ``over`` is every sequence of the run, this is the ``mean`` figure of its metrics.json.
    """
    if sorted(over) == result.sequences:
        return result.mean(key)
    values = [v for s in over if (v := result.value(s, key)) is not None]
    return sum(values) / len(values) if values else None
