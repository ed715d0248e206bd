"""``kittiodom report``: comparison reports from ``kittiodom evaluate`` outputs.

The report reads what the producers publish, through their own readers: evaluate's results
(:mod:`kittiodom.eval.results`), the deep model's run folders
(:mod:`kittiodom.estimators.deep.runfolder`), prepare's manifests (:mod:`kittiodom.shards`); it
names none of their files itself (``tests/test_layers.py``), and so sits in the app layer.

Modules: :mod:`runs` (the result folders of a report, checked alike), :mod:`tables`, :mod:`plots`,
:mod:`training` (the run folders behind deep estimators), :mod:`ablation`, :mod:`provenance`,
:mod:`literature` (quoted figures shipped in ``kittiodom/data``), :mod:`document` (Markdown and
self-contained HTML rendering) and :mod:`build`, which puts them together.
"""

from kittiodom.app.report.build import ReportRequest, build_report

__all__ = ["ReportRequest", "build_report"]
