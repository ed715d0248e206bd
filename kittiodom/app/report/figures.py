"""The report's figure sections: which plots are drawn, for which sequences, and their captions.

Each plot function (:mod:`kittiodom.app.report.plots`) writes its files and returns ``False``
when it has nothing to draw; a section appears only with at least one figure.
"""

from __future__ import annotations

from pathlib import Path

from kittiodom.app.report import plots
from kittiodom.app.report.document import Document, Heading, Image
from kittiodom.app.report.runs import EstimatorResult
from kittiodom.progress import progress

SECTIONS = [
    ("Trajectories", "trajectory", plots.trajectory_plot,
     "Top view of every estimate, and of the ground truth (black) where there is one, in the frame of "
     "the poses (its name in the title), metres."),
    ("Drift curves", "drift", plots.drift_plot,
     "The devkit's four curves: translation and rotation drift per segment length and per speed."),
    ("Frame-to-frame error distribution", "errors_hist", plots.error_histogram,
     "Histograms of RTE and RRE over all frame pairs."),
]
"""Per-sequence sections: (heading, file stem, plot function, caption)."""


def add_plot_sections(doc: Document, root: Path, results: list[EstimatorResult], sequences: list[str],
                      colours: dict) -> None:
    """Draw every per-sequence figure into ``root/plots`` and add its section to ``doc``."""
    images: dict[str, list[Image]] = {title: [] for title, *_ in SECTIONS}
    figures = [(section, s) for section in SECTIONS for s in sequences]
    for (title, stem, fn, caption), s in progress(figures, "report figures", unit="figure", leave=True):
        rel = f"plots/{s}_{stem}.png"
        if fn(results, s, colours, root / rel):
            images[title].append(Image(rel, f"{title}, sequence {s}", f"{caption} Sequence {s}."))
    for title, shown in images.items():
        if shown:
            doc.add(Heading(title), *shown)
