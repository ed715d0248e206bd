"""``kittiodom report``: comparison reports from ``kittiodom evaluate`` outputs.

Modules: :mod:`runs` (loading and checking result folders), :mod:`tables`, :mod:`plots`,
:mod:`training` (logs of the deep model), :mod:`ablation`, :mod:`provenance`,
:mod:`literature` (quoted figures shipped in ``kittiodom/data``), :mod:`document` (Markdown and
self-contained HTML rendering) and :mod:`build`, which puts them together.
"""

from kittiodom.eval.report.build import ReportRequest, build_report

__all__ = ["ReportRequest", "build_report"]
