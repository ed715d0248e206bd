"""``kittiodom train-refine``: the learned fine-level refinement on prepared shards.

Parameters are the fields of :class:`kittiodom.estimators.deep.refine.RefineConfig` (the
refinement) and :class:`~kittiodom.estimators.deep.refine_train.RefineTrainConfig` (training):
dedicated options for the common ones, ``--param KEY=VALUE`` for all.
"""

from __future__ import annotations

import argparse
import json

HELP = ("train the fine-level refinement (learned weighted point-to-plane Gauss-Newton on the input clouds) "
        "on prepared shards")

OPTIONS = {
    "epochs": "epochs (default 3)",
    "batch_size": "pairs per batch (default 8)",
    "lr": "Adam learning rate (default 1e-3)",
    "pairs_per_epoch": "pairs drawn per epoch (default 0: all)",
    "steps": "Gauss-Newton steps (default 3)",
    "seed": "random seed (default 0)",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards", required=True, metavar="SHARDS_DIR", help="training shards (kittiodom prepare)")
    parser.add_argument("--val-shards", default=None, metavar="DIR",
                        help="validation shards (best epoch by them; default: the training shards)")
    parser.add_argument("--out", required=True, metavar="REFINE_DIR",
                        help="output folder; RUN_DIR/refine is used by deep:RUN_DIR by itself")
    for field, text in OPTIONS.items():
        parser.add_argument("--" + field.replace("_", "-"), dest=field, default=None, metavar="VALUE", help=text)
    parser.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                        help="any refinement or training parameter (docs/deep.md, 'Fine-level refinement')")
    parser.add_argument("--resume", action="store_true", help="continue the run in REFINE_DIR exactly")
    parser.add_argument("--threads", default=None, metavar="N", help="CPU threads for torch (0 to 1024)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from kittiodom.errors import KittiodomError
    from kittiodom.parsing import parse_key_values
    from kittiodom.validate import check_number

    threads = None if args.threads is None else check_number("--threads", args.threads, 0, 1024, integer=True)
    values = dict(parse_key_values(args.param))
    values.update({k: getattr(args, k) for k in OPTIONS if getattr(args, k) is not None})
    try:
        import torch
    except ImportError:
        raise KittiodomError("kittiodom train-refine needs PyTorch: pip install 'kittiodom[deep]'") from None
    from kittiodom.estimators.deep.refine_train import refine_configs, train_refine

    config, train_config = refine_configs(values)
    if threads:
        torch.set_num_threads(threads)
    summary = train_refine(args.shards, args.out, config, train_config, val_shards=args.val_shards,
                           resume=args.resume, show_progress=not args.no_progress,
                           command=getattr(args, "_argv", None))
    v, u = summary["validation"], summary["untrained"]
    print(f"best epoch {summary['best_epoch']}/{train_config.epochs}: validation rotation error "
          f"{v['val_rotation_deg']:.4f} deg, translation {v['val_translation_m']:.4f} m "
          f"(uniform weights: {u['val_rotation_deg']:.4f} deg, {u['val_translation_m']:.4f} m)")
    print(json.dumps({"run": str(args.out), "complete": summary["complete"]}))
    return 0
