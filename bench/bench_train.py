"""Training throughput with the index selection planned ahead (the default on CPU) and in the step.

    python bench/bench_train.py                    # small preset, 2k+1k clouds, 48 pairs, 2 epochs
    python bench/bench_train.py --preset paper --pairs 16 --threads 2
    python bench/bench_train.py --preset paper --pairs 16 --batch 4 --malloc default

Trains the same run twice per round, once with ``Trainer.plan_ahead`` (the next batch's
:meth:`OdometryNet.plan` in a background thread while this batch's step runs) and once without
(selection inside the step), on synthetic shards of the preset's sampling
(``tests/test_deep_shards_fixture.make_shards``), and prints the pairs per second of each and
their ratio (the epochs' own time, as ``metrics.csv`` records it, without the set-up). Each round
times a 2048³ float32 matmul right before each run (``anchor``), so rounds on a busy machine
compare; the weights of both runs are checked to be bit-identical. ``--malloc default`` trains
with glibc's own malloc behaviour instead of the memory the trainers keep for the next step
(``Trainer.keep_memory``); compare the two in separate runs.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLING = {"small": (2000, 1000), "paper": (8000, 4000), "tiny": (400, 200)}


def _anchor() -> float:
    import torch

    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    t = time.perf_counter()
    a @ b
    return time.perf_counter() - t


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="small", choices=sorted(SAMPLING))
    p.add_argument("--pairs", type=int, default=48, help="training pairs (frames − 1)")
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads of the training step")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--malloc", default="kept", choices=("kept", "default"),
                   help="kept: the trainers' setting; default: glibc's own (process-wide, so one per run)")
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(ROOT / "tests"))
    from test_deep_shards_fixture import make_shards

    from kittiodom.estimators.deep import checkpoint as ckpt
    from kittiodom.estimators.deep.config import train_config
    from kittiodom.estimators.deep.train import Trainer, train

    # not a MALLOC_ variable for "default": setting one also switches off glibc's dynamic mmap threshold
    Trainer.keep_memory = args.malloc == "kept"
    nonground, ground = SAMPLING[args.preset]
    rate: dict[bool, list[float]] = {True: [], False: []}
    with tempfile.TemporaryDirectory() as tmp:
        shards = make_shards(Path(tmp) / "shards", frames=args.pairs + 1, nonground=nonground, ground=ground)
        cfg = train_config(args.preset, epochs=args.epochs, iterations=1, batch_size=args.batch, augment=1.0)
        for r in range(args.rounds + 1):
            weights = {}
            for ahead in (False, True):
                Trainer.plan_ahead = ahead
                out = Path(tmp) / f"run-{r}-{ahead}"
                anchor = _anchor()
                train(shards, out, cfg, show_progress=False)
                state = ckpt.load(out / "iter_1" / "last.pt")
                seconds = sum(row["seconds"] for row in state["history"])  # the epochs, not the set-up
                weights[ahead] = state["model"]
                if r:  # round 0 warms up
                    rate[ahead].append(args.pairs * args.epochs / seconds * anchor)
            same = all(torch.equal(v, weights[True][k]) for k, v in weights[False].items())
            if not same:
                print("the two runs' weights differ", file=sys.stderr)
                return 1
    off, on = statistics.median(rate[False]), statistics.median(rate[True])
    print(f"preset {args.preset}, {args.pairs} pairs x {args.epochs} epochs, batch {args.batch}, "
          f"{args.threads} step thread(s), malloc {args.malloc}, median of {args.rounds} rounds; weights bit-identical")
    print(f"{'selection':<22} {'pairs per anchor-second':>24}")
    print(f"{'in the step':<22} {off:>24.3f}")
    print(f"{'planned ahead':<22} {on:>24.3f}")
    print(f"planned ahead / in the step: {on / off:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
