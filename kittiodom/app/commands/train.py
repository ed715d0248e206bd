"""``kittiodom train``: train the paper's hierarchical deep odometry model on prepared shards.

Every training parameter is a field of :class:`kittiodom.estimators.deep.config.TrainConfig`;
the options below, ``--param KEY=VALUE`` and ``--params FILE`` all go through its one validation
(strings are converted and range-checked there, so argparse takes them as given). Precedence:
the preset's defaults, then ``--params``, then ``--param``, then the dedicated options.
"""

from __future__ import annotations

import argparse
import json

HELP = "train the hierarchical deep odometry model (PointNet++/FlowNet3D) on prepared shards (needs torch)"

OPTIONS: dict[str, str] = {
    "preset": "model size: paper, 4k2k, 6k, small or tiny (default paper)",
    "iterations": "hierarchical iterations (default 3)",
    "loss": "uncertainty weights: comp or indiv (default comp)",
    "labels": "label encoding: euler or tmat (default euler)",
    "epochs": "epochs per iteration (preset default)",
    "batch_size": "pairs per batch (preset default)",
    "lr": "Adam learning rate (default 1e-3)",
    "lr_step": "epochs between learning-rate decays (preset default)",
    "lr_gamma": "learning-rate decay factor (0.5)",
    "ohem_start": "batch fraction kept by OHEM at first (0.5)",
    "ohem_ramp": "share of epochs until all count (0.5)",
    "device": "cpu, cuda or cuda:N (default cpu)",
    "seed": "random seed (default 0)",
    "init_from": "fine-tune: start each iteration from the best weights of this finished run folder (or "
                 "pretrained[:NAME]) of the same preset and sampling; --param init_iterations=N for 1..N only",
}
"""TrainConfig fields with a dedicated option (``--batch-size`` for ``batch_size``); the others via --param."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards", required=True, metavar="SHARDS_DIR", help="training shards (kittiodom prepare)")
    parser.add_argument("--out", required=True, metavar="RUN_DIR", help="run folder (checkpoints, metrics, run.json)")
    for field, help_text in OPTIONS.items():
        parser.add_argument("--" + field.replace("_", "-"), dest=field, default=None, metavar="VALUE", help=help_text)
    parser.add_argument("--workers", dest="num_workers", default=None, metavar="N",
                        help="DataLoader worker processes (default 0)")
    parser.add_argument("--no-amp", action="store_true", help="disable mixed precision on CUDA")
    parser.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                        help="any training parameter (e.g. weight_decay=1e-4, grad_clip=0), repeatable")
    parser.add_argument("--params", metavar="FILE", help="training parameters from a JSON object or TOML table")
    parser.add_argument("--model-param", action="append", default=[], metavar="KEY=VALUE",
                        help="change a model setting of the preset (e.g. grouping=knn, keep_prob=0.8, flow_k=16; "
                             "docs/deep.md), repeatable; recorded in the run's model configuration")
    parser.add_argument("--val-shards", default=None, metavar="DIR", help="validation shards (RTE/RRE per epoch)")
    parser.add_argument("--resume", action="store_true", help="continue the run in RUN_DIR exactly where it stopped")
    parser.add_argument("--threads", default="1", metavar="N",
                        help="CPU threads for torch (default 1: two runs with the same settings give bit-identical "
                             "weights on CPU; 0: torch's choice, faster for large models on many cores, but "
                             "not bit-reproducible)")
    parser.add_argument("--sync-bn", action="store_true",
                        help="under torchrun: batch-norm statistics over the global batch of all processes")


def config_from_args(args: argparse.Namespace):
    """The validated :class:`TrainConfig` of the command line (:class:`InputError` naming a bad value)."""
    from kittiodom.config import read_params
    from kittiodom.estimators.deep.config import train_config
    from kittiodom.parsing import parse_key_values

    values = {**(read_params(args.params) if args.params else {}), **parse_key_values(args.param)}
    values.update({k: getattr(args, k) for k in (*OPTIONS, "num_workers") if getattr(args, k) is not None})
    if args.no_amp:
        values["amp"] = False
    preset = values.pop("preset", "paper")
    return train_config(preset, **values)


def model_config_from_args(args: argparse.Namespace, preset_name: str):
    """The preset's :class:`ModelConfig` with ``--model-param`` changes, validated
    (:class:`InputError` naming a bad key or value)."""
    from kittiodom.estimators.deep.config import ModelConfig, preset
    from kittiodom.parsing import parse_key_values

    base = preset(preset_name)
    changes = parse_key_values(args.model_param)
    if not changes:
        return base
    return ModelConfig.from_dict({**base.to_dict(), **changes}, "--model-param")


def run(args: argparse.Namespace) -> int:
    from kittiodom.validate import check_number

    threads = check_number("--threads", args.threads, 0, 1024, integer=True)
    config = config_from_args(args)
    model_config = model_config_from_args(args, config.preset)
    try:
        import torch
    except ImportError:
        from kittiodom.errors import KittiodomError

        raise KittiodomError("kittiodom train needs PyTorch: pip install 'kittiodom[deep]'") from None
    from kittiodom.estimators.deep.distributed import from_environment
    from kittiodom.estimators.deep.inference import resolve_device
    from kittiodom.estimators.deep.train import train

    replicas = from_environment(args.sync_bn)  # a torchrun job (docs/scale.md), or the single process
    if threads:
        torch.set_num_threads(threads)
    replicas.start(replicas.device(resolve_device(config.device)))
    try:
        summary = train(args.shards, args.out, config, val_shards=args.val_shards, resume=args.resume,
                        replicas=replicas, command=getattr(args, "_argv", None), model_config=model_config)
    finally:
        replicas.stop()
    if not replicas.main:
        return 0  # rank 0 reports
    for it in summary["iterations"]:
        figures = ""
        if "best_val_rte_mean" in it:
            figures = f"  val RTE {it['best_val_rte_mean']:.4f} m  RRE {it['best_val_rre_mean']:.4f} deg"
        print(f"iteration {it['iteration']}: best epoch {it['best_epoch']}/{config.epochs}{figures}")
    print(json.dumps({"run": str(args.out), "complete": summary["complete"]}))
    return 0
