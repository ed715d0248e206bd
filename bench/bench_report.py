"""Benchmark: the report's figures on real data, 2 methods × 11 sequences (KITTI 00–10).

The inputs are two ``kittiodom evaluate`` outputs of the CVO trajectories of 00–10 (geometric and
LOAM variants, ``shared/data/trajectories``) scored against the official ground truth; they are
made in a temporary folder unless ``--eval DIR`` gives them. Timed in the same run:

- anchor: the three per-sequence figures the report drew before issue 29 (top view, drift
  curves, error histograms), PNG only, one process;
- figures: every figure the report draws now (:mod:`kittiodom.app.report.figures`: PNG, PDF and
  SVG, in worker processes), as ``kittiodom report`` draws them;
- with ``--whole``: the whole ``kittiodom report`` as a process, start to exit (must hold: < 30 s).

    python bench/bench_report.py [--eval DIR] [--whole]

Wall clock, seconds (CPU seconds of this process and its workers beside); the ratio figures /
anchor is the figure to compare across machines. On a shared machine timings are noisy.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data"
if not DATA.is_dir():
    DATA = Path("/work/shared/data")
SYSTEMS = ("cvo_geometric", "cvo_geometric_loam")


def evaluate(out: Path) -> Path:
    """Two evaluate outputs (one OUT_DIR) of the CVO trajectories of 00–10."""
    argv = [sys.executable, "-m", "kittiodom", "evaluate"]
    for system in SYSTEMS:
        argv += ["--estimator", f"file:{DATA / 'trajectories' / system}"]
    argv += ["--dataset", str(DATA / "kitti"), "--sequences", "00-10", "--out", str(out), "--no-plots", "--quiet"]
    subprocess.run(argv, check=True, env={**os.environ, "KITTIODOM_NO_PROGRESS": "1"}, stdout=subprocess.DEVNULL)
    return out


def _cpu() -> float:
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def timed(fn) -> tuple[float, float]:
    """Wall and CPU seconds of ``fn()`` (CPU including finished worker processes)."""
    wall, cpu = time.perf_counter(), _cpu()
    fn()
    return time.perf_counter() - wall, _cpu() - cpu


def anchor(results, sequences, colours, folder: Path) -> None:
    from kittiodom.app.report import plots

    saved, plots.FORMATS = plots.FORMATS, ("png",)
    try:
        for s in sequences:
            for fn in (plots.trajectory_plot, plots.drift_plot, plots.error_histogram):
                fn(results, s, colours, folder / f"{s}_{fn.__name__}.png")
    finally:
        plots.FORMATS = saved


def figures(results, sequences, colours, folder: Path) -> None:
    from kittiodom.app.report.document import Document
    from kittiodom.app.report.figures import add_plot_sections

    add_plot_sections(Document("bench"), folder, results, sequences, colours)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--eval", type=Path, help="an evaluate OUT_DIR to report (default: made from shared/data)")
    parser.add_argument("--whole", action="store_true", help="also time the whole `kittiodom report` process")
    args = parser.parse_args()
    os.environ.setdefault("KITTIODOM_NO_PROGRESS", "1")
    os.environ.setdefault("MPLBACKEND", "Agg")
    with tempfile.TemporaryDirectory(prefix="bench-report-") as tmp:
        tmp = Path(tmp)
        inputs = args.eval or evaluate(tmp / "eval")
        from kittiodom.app.report import plots
        from kittiodom.app.report.runs import load_results

        results, sequences = load_results([inputs])
        colours = plots.line_styles([r.label for r in results])
        print(f"{len(results)} estimators × {len(sequences)} sequences ({', '.join(sequences)}); "
              f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
        (tmp / "warm").mkdir()
        anchor(results, sequences[:1], colours, tmp / "warm")  # imports and font caches, outside the timings
        (tmp / "anchor").mkdir()
        t_anchor = timed(lambda: anchor(results, sequences, colours, tmp / "anchor"))
        t_figures = timed(lambda: figures(results, sequences, colours, tmp / "report"))
        files = sorted((tmp / "report" / "plots").iterdir())
        print(f"{'what':<58}{'wall s':>8}{'CPU s':>8}")
        print(f"{'anchor: 3 per-sequence figures, PNG only, 1 process':<58}{t_anchor[0]:8.2f}{t_anchor[1]:8.2f}")
        print(f"{f'figures: all of the report, PNG+PDF+SVG ({len(files)} files)':<58}"
              f"{t_figures[0]:8.2f}{t_figures[1]:8.2f}")
        print(f"ratio figures / anchor: {t_figures[0] / t_anchor[0]:.2f} (wall), {t_figures[1] / t_anchor[1]:.2f} (CPU)")
        if args.whole:
            argv = [sys.executable, "-m", "kittiodom", "report", str(inputs), "--out", str(tmp / "whole")]
            wall, _ = timed(lambda: subprocess.run(argv, check=True, stdout=subprocess.DEVNULL))
            print(f"whole `kittiodom report`: {wall:.2f} s wall (must hold: < 30 s)")


if __name__ == "__main__":
    main()
