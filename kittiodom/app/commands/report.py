"""``kittiodom report``: a Markdown + self-contained HTML report from ``kittiodom evaluate`` outputs."""

from __future__ import annotations

import argparse
import sys

HELP = "write a comparison report (Markdown + self-contained HTML, plots, CSV tables) from evaluate outputs"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("results", nargs="+", metavar="RESULT_DIR",
                   help="OUT_DIR(s) of `kittiodom evaluate` (one or several estimators each)")
    p.add_argument("--out", required=True, metavar="DIR", help="report folder, e.g. reports/NAME (replaced as a whole)")
    p.add_argument("--title", help="report title (default: 'Odometry report')")
    p.add_argument("--literature", metavar="paper|FILE.json",
                   help="show quoted figures beside the measured ones: 'paper' = the seed paper's Table 3, "
                        "or a JSON file in the schema of kittiodom/data/literature.json")


def run(args: argparse.Namespace) -> int:
    from kittiodom.app.report import ReportRequest, build_report

    argv = ["kittiodom", "report", *args.results, "--out", args.out]
    if args.title:
        argv += ["--title", args.title]
    if args.literature:
        argv += ["--literature", args.literature]
    html = build_report(ReportRequest(inputs=args.results, out=args.out, title=args.title,
                                      literature=args.literature, command=argv))
    print(f"report written to {html.parent}/ (open {html})", file=sys.stdout)
    return 0
