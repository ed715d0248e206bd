"""``kittiodom demo``: the whole pipeline on a simulated drive, ending with a report."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "quick start: simulate a drive, evaluate every estimator (and a tiny deep model), write a report"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/demo", metavar="DIR",
                   help="working folder for simulated data, shards, model and results (default runs/demo)")
    p.add_argument("--report", default="reports/demo", metavar="DIR", help="report folder (default reports/demo)")
    p.add_argument("--frames", type=int, default=180, metavar="N", help="frames per simulated drive (default 180)")
    p.add_argument("--skip-deep", action="store_true", help="leave out training and evaluating the deep model")
    p.add_argument("--fresh", action="store_true", help="start over: delete the working folder first")
    p.add_argument("--workers", type=int, default=2, help="worker processes for simulate and prepare (default 2)")


def run(args: argparse.Namespace) -> int:
    from kittiodom.app.demo import DemoConfig, run_demo

    config = DemoConfig(work=Path(args.out), report=Path(args.report), frames=args.frames, deep=not args.skip_deep,
                        fresh=args.fresh, workers=args.workers)
    result = run_demo(config)
    ran = ", ".join(f"{k} {v:.0f} s" for k, v in result.steps.items())
    print(f"demo finished in {result.seconds:.0f} s ({ran or 'nothing to redo'})")
    print(f"report: {result.report}  (Markdown: {result.report.with_suffix('.md')})")
    return 0
