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
    stats = p.add_argument_group("statistics (docs/report.md)")
    stats.add_argument("--intervals", choices=("trajectory", "item", "none"), default="trajectory",
                       help="resampling of the t_rel, r_rel and ATE intervals: 'trajectory' (the per-frame error motions "
                            "replayed; default), 'item' (the scored segments; for loop-closing SLAM), 'none' (no "
                            "intervals and no paired tests; fastest)")
    stats.add_argument("--level", type=float, default=0.95, metavar="L",
                       help="confidence level of every interval, in (0, 1) (default 0.95)")
    stats.add_argument("--resamples", type=int, default=1000, metavar="N",
                       help="bootstrap resamples and sign flips (default 1000; at most 100000)")
    stats.add_argument("--block-frames", type=int, default=100, metavar="N",
                       help="block length of the bootstraps in consecutive frames (default 100)")
    stats.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the resampling (default 0)")
    stats.add_argument("--baseline", metavar="LABEL",
                       help="compare every method with this one only (default: every pair up to 8 methods, "
                            "else each with the one of lowest pooled t_rel)")
    stats.add_argument("--group", action="append", metavar="NAME=LABEL,LABEL", default=[],
                       help="summarise these results as runs of one method (repeatable; default: results of "
                            "different folders that share a label)")


MAX_RESAMPLES = 100_000


def statistics_settings(args: argparse.Namespace):
    """The :class:`~kittiodom.app.report.statistics.StatisticsSettings` of the options (one-line errors)."""
    from kittiodom.app.report.statistics import StatisticsSettings
    from kittiodom.errors import InputError
    from kittiodom.eval.intervals import BootstrapConfig

    if not 0.0 < args.level < 1.0:
        raise InputError(f"--level {args.level:g}: a confidence level strictly between 0 and 1, e.g. 0.95")
    if not 1 <= args.resamples <= MAX_RESAMPLES:
        raise InputError(f"--resamples {args.resamples}: between 1 and {MAX_RESAMPLES}")
    if args.block_frames < 1:
        raise InputError(f"--block-frames {args.block_frames}: at least 1 frame")
    if not 0 <= args.seed < 2**63:
        raise InputError(f"--seed {args.seed}: between 0 and 2^63 - 1")
    return StatisticsSettings(args.intervals, BootstrapConfig(args.level, args.resamples, args.block_frames, args.seed),
                              args.baseline)


def run(args: argparse.Namespace) -> int:
    from kittiodom.app.report import ReportRequest, build_report

    settings = statistics_settings(args)

    argv = ["kittiodom", "report", *args.results, "--out", args.out]
    if args.title:
        argv += ["--title", args.title]
    if args.literature:
        argv += ["--literature", args.literature]
    argv += ["--intervals", args.intervals, "--level", f"{args.level:g}", "--resamples", str(args.resamples),
             "--block-frames", str(args.block_frames), "--seed", str(args.seed)]
    if args.baseline:
        argv += ["--baseline", args.baseline]
    for g in args.group:
        argv += ["--group", g]
    html = build_report(ReportRequest(inputs=args.results, out=args.out, title=args.title,
                                      literature=args.literature, command=argv, statistics=settings,
                                      groups=args.group))
    print(f"report written to {html.parent}/ (open {html})", file=sys.stdout)
    return 0
