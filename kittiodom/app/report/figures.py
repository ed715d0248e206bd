"""The report's figure sections: which plots are drawn, for which sequences, and their captions.

Each plot function (:mod:`kittiodom.app.report.plots`) writes its figure as PNG (embedded in the
HTML), PDF and SVG (for papers) and returns ``False`` when it has nothing to draw; a section
appears only with at least one figure.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from kittiodom.app.report import plots
from kittiodom.app.report.document import Document, Heading, Image, Paragraph
from kittiodom.app.report.runs import EstimatorResult
from kittiodom.progress import progress

SUMMARY_SECTIONS = [
    ("Drift over all sequences", "drift_pooled", plots.pooled_drift_plot,
     "The devkit's four curves over every segment of every sequence together (pooled, then binned by "
     "segment length, 100–800 m, and by speed, ±2 m/s bins, as the devkit bins one sequence; a bin needs "
     "3 segments): translation drift (%) and rotation drift (deg/100 m), y from 0."),
    ("Frame-to-frame error distributions", "errors_box", plots.error_box_plot,
     "Box plots of RTE (m) and RRE (deg) per estimator, over every frame pair of every sequence (all) and per "
     f"sequence: box from the first to the third quartile, line at the median, whiskers to the farthest pair "
     f"within {plots.WHISKER_IQR:g} inter-quartile ranges of the box; pairs beyond are not drawn."),
]
"""Figures over all sequences: (heading, file stem, plot function, caption)."""

SECTIONS = [
    ("Trajectories", "trajectory", plots.trajectory_plot,
     "Top view of every estimate, and of the ground truth (black) where there is one, in the frame of "
     "the poses (its name in the title), metres."),
    ("Elevation", "elevation", plots.elevation_plot,
     "Side view: elevation (m; −y of camera-0, z of a scanner's frame) of the ground truth (black) and of each "
     "estimate as scored, against the distance travelled along the ground truth (m)."),
    ("Position error along the path", "error_map", plots.error_along_trajectory_plot,
     "Top view of each estimate coloured by its position error after the evaluation's alignment, "
     "|p_est − p_gt| (m), one panel per estimator on one colour scale; ground truth thin black; metres in "
     "the frame of the poses."),
    ("Drift curves", "drift", plots.drift_plot,
     "The devkit's four curves: translation drift (%) and rotation drift (deg/100 m) per segment length (m) "
     "and per speed (km/h), y from 0."),
    ("Frame-to-frame error distribution", "errors_hist", plots.error_histogram,
     "Histograms of RTE (m) and RRE (deg) over all frame pairs."),
]
"""Per-sequence sections: (heading, file stem, plot function, caption)."""


PARALLEL_FROM = 12
"""A report of at least this many figures draws them in worker processes (:data:`WORKERS`)."""
WORKERS = 2


def _draw(results: list[EstimatorResult], sequences: list[str], colours: dict, root: Path,
          sections: list[tuple], sequence: str | None) -> list[bool]:
    """Draw ``sections``' figures of ``sequence`` (``None``: the figures over all ``sequences``);
    whether each was drawn."""
    if sequence is None:
        return [fn(results, sequences, colours, root / f"plots/{stem}.png") for _, stem, fn, _ in sections]
    return [fn(results, sequence, colours, root / f"plots/{sequence}_{stem}.png") for _, stem, fn, _ in sections]


def _workers(tasks: int) -> int:
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    return min(WORKERS, cpus, tasks)


def _draw_all(results: list[EstimatorResult], sequences: list[str], colours: dict, root: Path) -> dict:
    """``{(stem, sequence or None): drawn}`` of every figure; in worker processes for large reports
    (each task one sequence's figures, or one figure over all sequences)."""
    tasks = [([section], None) for section in SUMMARY_SECTIONS] + [(SECTIONS, s) for s in sequences]
    count = len(SUMMARY_SECTIONS) + len(SECTIONS) * len(sequences)
    drawn: dict = {}
    bar = progress(range(count), "report figures", unit="figure", leave=True)
    workers = _workers(len(tasks)) if count >= PARALLEL_FROM else 1
    if workers < 2:
        for sections, s in tasks:
            for (_, stem, *_), ok in zip(sections, _draw(results, sequences, colours, root, sections, s), strict=True):
                drawn[stem, s] = ok
                bar.update(1)
        bar.close()
        return drawn
    # fork where there is one: the workers start at once with the modules already imported (a spawned
    # worker would spend seconds importing matplotlib); figures are drawn with Agg, no display
    methods = multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context("fork" if "fork" in methods else None)
    with ProcessPoolExecutor(workers, mp_context=context) as pool:
        futures = {pool.submit(_draw, results, sequences, colours, root, sections, s): (sections, s)
                   for sections, s in tasks}
        for future in as_completed(futures):
            sections, s = futures[future]
            for (_, stem, *_), ok in zip(sections, future.result(), strict=True):
                drawn[stem, s] = ok
            bar.update(len(sections))
    bar.close()
    return drawn


def add_plot_sections(doc: Document, root: Path, results: list[EstimatorResult], sequences: list[str],
                      colours: dict) -> None:
    """Draw every figure into ``root/plots`` (``NN_stem`` per sequence, ``stem`` over all of them)
    and add its section to ``doc``; ``colours`` is ``{label: plot keywords}`` (:func:`plots.line_styles`)."""
    drawn = _draw_all(results, sequences, colours, root)
    images: dict[str, list[Image]] = {}
    for title, stem, _, caption in SUMMARY_SECTIONS:
        images[title] = [Image(f"plots/{stem}.png", title, caption)] if drawn[stem, None] else []
    for title, stem, _, caption in SECTIONS:
        images[title] = [Image(f"plots/{s}_{stem}.png", f"{title}, sequence {s}", f"{caption} Sequence {s}.")
                         for s in sequences if drawn[stem, s]]
    note = Paragraph("Every figure is also in `plots/` as PDF and SVG (vector, for papers) beside its PNG, e.g. "
                     "`plots/NN_drift.pdf`. Each estimator keeps one colour and line style in all of them "
                     "(`tables/colours.json`); the ground truth is black.")
    for title, shown in images.items():
        if shown:
            doc.add(Heading(title), *([note] if note else []), *shown)
            note = None
