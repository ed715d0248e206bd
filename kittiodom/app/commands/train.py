"""``kittiodom train``: train the paper's hierarchical deep odometry model on prepared shards."""

from __future__ import annotations

import argparse
import json

HELP = "train the hierarchical deep odometry model (PointNet++/FlowNet3D) on prepared shards (needs torch)"

PRESET_NAMES = ("paper", "8k4k", "4k2k", "6k", "small", "tiny")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards", required=True, metavar="SHARDS_DIR", help="training shards (kittiodom prepare)")
    parser.add_argument("--out", required=True, metavar="RUN_DIR", help="run folder (checkpoints, metrics, run.json)")
    parser.add_argument("--preset", default="paper", choices=PRESET_NAMES, help="model size (default paper)")
    parser.add_argument("--iterations", type=int, default=3, help="hierarchical iterations (default 3)")
    parser.add_argument("--loss", default="comp", choices=("comp", "indiv"), help="uncertainty weights (comp)")
    parser.add_argument("--labels", default="euler", choices=("euler", "tmat"), help="label encoding (euler)")
    parser.add_argument("--epochs", type=int, default=None, help="epochs per iteration (preset default)")
    parser.add_argument("--batch-size", type=int, default=None, help="pairs per batch (preset default)")
    parser.add_argument("--lr", type=float, default=None, help="Adam learning rate (default 1e-3)")
    parser.add_argument("--lr-step", type=int, default=None, help="epochs between learning-rate halvings")
    parser.add_argument("--lr-gamma", type=float, default=None, help="learning-rate decay factor (0.5)")
    parser.add_argument("--ohem-start", type=float, default=None, help="batch fraction kept by OHEM at first (0.5)")
    parser.add_argument("--ohem-ramp", type=float, default=None, help="share of epochs until all count (0.5)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    parser.add_argument("--no-amp", action="store_true", help="disable mixed precision on CUDA")
    parser.add_argument("--workers", type=int, default=0, help="DataLoader worker processes (default 0)")
    parser.add_argument("--val-shards", default=None, metavar="DIR", help="validation shards (RTE/RRE per epoch)")
    parser.add_argument("--resume", action="store_true", help="continue the run in RUN_DIR exactly where it stopped")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--threads", type=int, default=None, help="CPU threads for torch (default: torch's choice)")


def run(args: argparse.Namespace) -> int:
    try:
        import torch
    except ImportError:
        from kittiodom.errors import KittiodomError

        raise KittiodomError("kittiodom train needs PyTorch: pip install 'kittiodom[deep]'") from None
    from kittiodom.estimators.deep.train import default_config, train

    if args.threads:
        torch.set_num_threads(args.threads)

    config = default_config(
        args.preset,
        iterations=args.iterations,
        loss=args.loss,
        labels=args.labels,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        lr_step=args.lr_step,
        lr_gamma=args.lr_gamma,
        ohem_start=args.ohem_start,
        ohem_ramp=args.ohem_ramp,
        seed=args.seed,
        amp=not args.no_amp,
        num_workers=args.workers,
        device=args.device,
    )
    summary = train(args.shards, args.out, config, val_shards=args.val_shards, resume=args.resume)
    for it in summary["iterations"]:
        figures = ""
        if "best_val_rte_mean" in it:
            figures = f"  val RTE {it['best_val_rte_mean']:.4f} m  RRE {it['best_val_rre_mean']:.4f} deg"
        print(f"iteration {it['iteration']}: best epoch {it['best_epoch']}/{config.epochs}{figures}")
    print(json.dumps({"run": str(args.out), "complete": summary["complete"]}))
    return 0
