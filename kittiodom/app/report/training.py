"""The training runs behind the evaluated deep estimators, read through
:mod:`kittiodom.estimators.deep.runfolder` (the trainers' own reader of their folders)."""

from __future__ import annotations

from pathlib import Path

from kittiodom.app.report.runs import EstimatorResult
from kittiodom.estimators.deep.runfolder import RunFolder, run_folder_of


def find_training_runs(results: list[EstimatorResult]) -> list[RunFolder]:
    """The distinct run folders behind ``results`` that have logs, in first-use order; a relative
    folder is looked for below the working directory, the result folder and its RESULT_DIR's parent."""
    runs: dict[Path, RunFolder] = {}
    for r in results:
        run = run_folder_of(r.estimator, (r.folder, Path(r.source).parent))
        if run is None:
            continue
        run = runs.setdefault(run.folder.resolve(), run)
        run.used_by.append(r.label)
    return list(runs.values())


def run_of(result: EstimatorResult, runs: list[RunFolder]) -> RunFolder | None:
    """The run folder ``result`` was loaded from, among ``runs``."""
    return next((run for run in runs if result.label in run.used_by), None)
