"""``kittiodom train-temporal``: the paper's temporal model over a trained run's frozen features.

Parameters are the fields of :class:`kittiodom.estimators.deep.temporal.config.TemporalConfig`
(model) and :class:`~kittiodom.estimators.deep.temporal.config.TemporalTrainConfig` (training):
dedicated options for the common ones, ``--param KEY=VALUE`` for all, one validation for both.
"""

from __future__ import annotations

import argparse
import json

HELP = "train the temporal model (LSTM over a frozen deep model's PREF/POSF/FCLF features) on prepared shards"

OPTIONS = {
    "window": "frames per window (default 5: 4 pairs, the last one predicted)",
    "epochs": "epochs (default 20)",
    "batch_size": "windows per batch (default 32)",
    "lr": "Adam learning rate (default 1e-3)",
    "lr_step": "epochs between learning-rate decays (default 8)",
    "device": "cpu, cuda or cuda:N (default cpu)",
    "seed": "random seed (default 0)",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--from", dest="base", required=True, metavar="RUN_DIR",
                        help="finished kittiodom train run (its iteration 1 is the frozen base), or pretrained[:NAME]")
    parser.add_argument("--features", required=True, metavar="LEVEL",
                        help="feature level of the base: fclf, posf or pref (paper Section 4.3)")
    parser.add_argument("--shards", required=True, metavar="SHARDS_DIR", help="training shards (kittiodom prepare)")
    parser.add_argument("--val-shards", default=None, metavar="DIR", help="validation shards (best epoch by them)")
    parser.add_argument("--out", required=True, metavar="TEMPORAL_DIR", help="output folder")
    parser.add_argument("--cache", default=None, metavar="DIR",
                        help="where the feature caches live (default TEMPORAL_DIR/cache; share it between runs "
                             "over the same base and shards)")
    for field, text in OPTIONS.items():
        parser.add_argument("--" + field.replace("_", "-"), dest=field, default=None, metavar="VALUE", help=text)
    parser.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                        help="any model or training parameter (kittiodom train-temporal --help lists the options; "
                             "docs/temporal.md all of them)")
    parser.add_argument("--resume", action="store_true", help="continue the run in TEMPORAL_DIR exactly")
    parser.add_argument("--threads", default=None, metavar="N", help="CPU threads for torch (0 to 1024)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from kittiodom.errors import KittiodomError
    from kittiodom.estimators.deep.temporal.config import temporal_configs
    from kittiodom.parsing import parse_key_values
    from kittiodom.validate import check_number

    threads = None if args.threads is None else check_number("--threads", args.threads, 0, 1024, integer=True)
    values = {**parse_key_values(args.param), "level": args.features}
    values.update({k: getattr(args, k) for k in OPTIONS if getattr(args, k) is not None})
    config, train_config = temporal_configs(values)
    try:
        import torch
    except ImportError:
        raise KittiodomError("kittiodom train-temporal needs PyTorch: pip install 'kittiodom[deep]'") from None
    from kittiodom.estimators.deep.temporal.train import train_temporal

    if threads:
        torch.set_num_threads(threads)
    summary = train_temporal(args.base, args.shards, args.out, config, train_config, val_shards=args.val_shards,
                             cache_dir=args.cache, resume=args.resume, show_progress=not args.no_progress,
                             command=getattr(args, "_argv", None))
    best = next((r for r in summary["history"] if r["epoch"] == summary["best_epoch"]), {})
    if "val_rte_mean" in best:
        print(f"{config.level}: best epoch {summary['best_epoch']}/{train_config.epochs}  "
              f"val RTE {best['val_rte_mean']:.4f} m  RRE {best['val_rre_mean']:.4f} deg")
    print(json.dumps({"run": str(args.out), "complete": summary["complete"]}))
    return 0
