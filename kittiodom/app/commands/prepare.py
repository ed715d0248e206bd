"""``kittiodom prepare``: sample frames, label and rebalance pairs, write HDF5 shards (docs/prepare.md).

The pipeline is :mod:`kittiodom.prepare`; this module maps the flags onto a ``PrepareRequest``.
"""

from __future__ import annotations

import argparse

HELP = "down-sample scans (crop, ground split, FPS), label and rebalance pairs, write HDF5 shards"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, metavar="KITTI_ROOT",
                        help="KITTI odometry root (poses/, sequences/), or folder:PATH, a folder of .bin/.pcd/.ply scans")
    parser.add_argument("--sequences", nargs="+",
                        help="sequences, e.g. 00-08 or 09 10 (default 00-08; a scan folder is one sequence)")
    parser.add_argument(
        "--sampling", default="8k4k", help="8k4k, 4k2k, 6k, N+M (non-ground+ground) or N (global); default 8k4k"
    )
    parser.add_argument("--out", required=True, metavar="SHARDS_DIR", help="output folder")
    parser.add_argument("--augment", action="store_true", help="rebalance training pairs and add identity pairs")
    parser.add_argument(
        "--train-sequences", default="00-08", help="sequences rebalanced by --augment and used for statistics (00-08)"
    )
    parser.add_argument("--a", type=float, default=0.75, help="rebalancing ratio a (default 0.75; refused when a pair "
                        "would be used over 100 times an epoch on average)")
    parser.add_argument("--D", type=float, default=4.0, help="rebalancing divisor D (default 4, the paper's)")
    parser.add_argument("--identity-probability", type=float, default=0.1, help="share of identity pairs (0.1)")
    parser.add_argument(
        "--rule", default="two-sided", choices=("two-sided", "upper", "printed"), help="rebalancing selection rule"
    )
    parser.add_argument("--crop", type=float, default=50.0, help="crop half-width in metres, |x|,|y| <= crop (50)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    from kittiodom.executor import SCHEDULER_HELP

    parser.add_argument("--scheduler", metavar="ADDRESS|local:N", help=SCHEDULER_HELP)
    parser.add_argument("--seed", type=int, default=0, help="seed of FPS start points and identity pairs (0)")
    parser.add_argument("--dry-run", action="store_true", help="read poses only: labels, rebalancing, manifest")
    parser.add_argument("--skip-bad", action="store_true", help="skip bad or missing scans (listed in the manifest)")
    parser.add_argument("--max-shard-mb", type=float, default=256.0, help="bound of a frame shard's size, MiB (256)")
    parser.add_argument(
        "--compression", default="none", choices=("none", "lzf", "gzip"), help="HDF5 compression (default none)"
    )


    parser.epilog = ("Reproducibility: the same options and scans give bit-identical shards, whatever --workers "
                     "(manifest.json differs only in its provenance: time and command line); an interrupted run resumes, "
                     "reusing finished shards.")


def run(args: argparse.Namespace) -> int:
    from kittiodom.prepare import PrepareRequest, prepare, summary

    request = PrepareRequest(
        dataset=args.dataset,
        out=args.out,
        sequences=args.sequences,
        sampling=args.sampling,
        augment=args.augment,
        train_sequences=args.train_sequences,
        a=args.a,
        D=args.D,
        identity_probability=args.identity_probability,
        rule=args.rule,
        crop=args.crop,
        workers=args.workers,
        scheduler=args.scheduler,
        seed=args.seed,
        dry_run=args.dry_run,
        skip_bad=args.skip_bad,
        max_shard_mb=args.max_shard_mb,
        compression=None if args.compression == "none" else args.compression,
    )
    print(summary(prepare(request)))
    return 0
