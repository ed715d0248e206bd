"""``kittiodom evaluate``: run or read estimators on sequences and score them like the KITTI devkit."""

from __future__ import annotations

import argparse

HELP = "score estimators (or trajectory files) against KITTI ground truth: drift, ATE, RTE/RRE, plots"


class _EstimatorAction(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):
        items = getattr(namespace, "estimators", None) or []
        items.append({"spec": values, "params": {}, "label": None})
        namespace.estimators = items


class _LabelAction(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):
        items = getattr(namespace, "estimators", None)
        if not items:
            parser.error("--label must follow the --estimator it names")
        items[-1]["label"] = values


class _ParamAction(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):
        items = getattr(namespace, "estimators", None)
        if not items:
            parser.error("--param must follow the --estimator it belongs to")
        from kittiodom.errors import InputError
        from kittiodom.parsing import parse_key_value

        try:
            key, value = parse_key_value(values)
        except InputError as exc:
            parser.error(str(exc))
        items[-1]["params"][key] = value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--estimator",
        dest="estimators",
        action=_EstimatorAction,
        required=True,
        metavar="SPEC",
        help="estimator NAME or NAME:ARG (file:RESULTS_DIR, deep:RUN_DIR); repeat to compare several",
    )
    p.add_argument(
        "--param",
        action=_ParamAction,
        metavar="KEY=VALUE",
        help="a parameter of the --estimator before it (see `kittiodom estimators --verbose`)",
    )
    p.add_argument(
        "--label",
        action=_LabelAction,
        metavar="NAME",
        help="name of the --estimator before it in results and reports (default: from its spec)",
    )
    p.add_argument("--dataset", required=True, metavar="KITTI_ROOT",
                   help="folder holding poses/ and sequences/; folder:PATH, a folder of .bin/.pcd/.ply scans; "
                        "kitti360:ROOT; or 'bag:PATH[?topic=…&poses=…]', a ROS 1/2 bag or MCAP file (docs/interop.md)")
    p.add_argument("--sequences", nargs="+", metavar="SEQ",
                   help="ids or ranges: 09 10, 00-10 (required for a KITTI_ROOT; a scan folder is one sequence)")
    p.add_argument("--align", default="none", choices=("none", "se3", "sim3", "scale"), help="alignment (default none)")
    p.add_argument(
        "--out",
        required=True,
        metavar="OUT_DIR",
        help="output folder (replaced if it holds an earlier evaluation)",
    )
    p.add_argument("--frames", metavar="A:B", help="only frames A..B-1 of each sequence (the scans run, or a file: estimate's "
                   "poses scored)")
    p.add_argument("--keep-going", action="store_true", help="record failed frames and go on instead of stopping")
    p.add_argument("--reuse", action="store_true",
                   help="take the estimates of estimators unchanged since the results already in --out (same "
                        "estimator, parameters, resolved configuration, versions, model files, scans, --frames) "
                        "instead of running them again; their timings are those of the run that made them")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--devkit", default="float64", choices=("float64", "float32"),
                   help="drift arithmetic: float64 (devkit definition, default) or float32 (the official binary's)")
    p.add_argument("--format", dest="trajectory_format", choices=("kitti", "tum"),
                   help="format of file: trajectories (default: told from the content; tum: matched to times.txt "
                        "by timestamp)")
    p.add_argument("--max-time-diff", type=float, metavar="S",
                   help="TUM trajectories: seconds a timestamp may differ from its frame's (default 0.01)")
    p.add_argument("--save-format", nargs="+", default=["kitti"], choices=("kitti", "tum"),
                   help="formats of the trajectories written: kitti (NN.txt), tum (NN.tum), or both (default kitti)")
    p.add_argument("--workers", type=int, default=1, help="processes running the estimates, one "
                   "(estimator, sequence) each, the rows of one deep network together (default 1)")
    from kittiodom.executor import SCHEDULER_HELP

    p.add_argument("--scheduler", metavar="ADDRESS|local:N", help=SCHEDULER_HELP)
    p.epilog = ("Reproducibility: a rerun gives the same files except timestamps (created) and measured speed "
                "(runtime_ms_per_frame, fps, *_timings.csv); icp and kiss-icp run multi-threaded (Open3D, "
                "kiss-icp's max_num_threads=0), so their poses agree to about 1e-12, not bit for bit "
                "(kiss-icp: --param max_num_threads=1 makes it bit-identical). An interrupted run resumes "
                "from the estimates it finished, unless their scans changed since; --reuse also takes those of "
                "a finished run in --out for every estimator unchanged since.")


def run(args: argparse.Namespace) -> int:
    from kittiodom.app.evaluation import EvaluateRequest, evaluate
    from kittiodom.errors import InputError

    has_files = any(e["spec"].partition(":")[0] == "file" for e in args.estimators)
    if not has_files and (args.trajectory_format is not None or args.max_time_diff is not None):
        raise InputError("--format and --max-time-diff apply to file:DIR estimators only")
    for e in args.estimators:  # --format / --max-time-diff are the defaults of every file: source
        if e["spec"].partition(":")[0] == "file":
            if args.trajectory_format is not None:
                e["params"].setdefault("format", args.trajectory_format)
            if args.max_time_diff is not None:
                e["params"].setdefault("max_time_diff", str(args.max_time_diff))
    request = EvaluateRequest(
        estimators=[(e["spec"], e["params"]) for e in args.estimators],
        labels=[e["label"] for e in args.estimators],
        dataset=args.dataset,
        sequences=args.sequences,
        align=args.align,
        out=args.out,
        frames=args.frames,
        keep_going=args.keep_going,
        plots=not args.no_plots,
        progress=not args.quiet,
        command=list(getattr(args, "_argv", [])),
        devkit=args.devkit,
        save_format=tuple(dict.fromkeys(args.save_format)),
        workers=args.workers,
        scheduler=args.scheduler,
        reuse=args.reuse,
    )
    evaluate(request)
    return 0
