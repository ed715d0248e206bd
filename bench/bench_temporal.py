"""Time per frame of the temporal model's variants against the registration model, in one run.

    python bench/bench_temporal.py --temporal DIR [DIR ...] [--base pretrained]
        [--dataset KITTI_ROOT --sequence 09 --frames 0:100] [--threads 1]

Runs, on the same frames and in this one process, ``deep`` with iteration 1 (the anchor: the
temporal model's frozen base), ``deep`` with all iterations of the base run, and every
``deep-temporal:DIR``, each frame-to-frame over the sequence as ``kittiodom evaluate`` does
(scan reading excluded, sampling included). Prints ms/frame and the ratio to the anchor. Without
``--dataset`` a short drive is simulated into a temporary folder.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from kittiodom.dataset import KittiOdometry
from kittiodom.estimators.base import Frame
from kittiodom.estimators.registry import create
from kittiodom.parsing import parse_frame_range


def _time(estimator, scans: list[np.ndarray], first: int) -> float:
    estimator.reset()
    t0 = time.perf_counter()
    for k, points in enumerate(scans):
        estimator.step(Frame(first + k, points))
    return (time.perf_counter() - t0) / max(1, len(scans) - 1) * 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--temporal", nargs="+", required=True, metavar="DIR", help="kittiodom train-temporal outputs")
    parser.add_argument("--base", default="pretrained", help="the base run (deep:BASE), default pretrained")
    parser.add_argument("--dataset", type=Path, help="KITTI_ROOT (default: a short simulated drive)")
    parser.add_argument("--sequence", default="00")
    parser.add_argument("--frames", default="0:60")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        root = args.dataset
        first, stop = parse_frame_range(args.frames, "--frames")
        if root is None:
            from kittiodom.app.cli import main as cli

            root = Path(tmp) / "sim"
            cli(["simulate", "--out", str(root), "--sequence-id", args.sequence, "--frames", f"{first}:{stop}",
                 "--workers", "1", "--no-progress"])
        seq = KittiOdometry(root).sequence(args.sequence)
        scans = [seq.scan(f) for f in range(first, stop)]
        threads = {"threads": str(args.threads)}
        rows = [("deep, iteration 1 (anchor)", create(f"deep:{args.base}", {**threads, "iterations": "1"})),
                ("deep, all iterations", create(f"deep:{args.base}", threads))]
        rows += [(f"deep-temporal:{d}", create(f"deep-temporal:{d}", threads)) for d in args.temporal]
        _time(rows[0][1], scans[:3], first)  # warm-up (imports, thread pools)
        times = [(name, _time(est, scans, first)) for name, est in rows]
    anchor = times[0][1]
    print(f"{len(scans)} frames of sequence {args.sequence}, {args.threads} thread(s)\n")
    print("| estimator | ms/frame | × iteration 1 |\n|---|---:|---:|")
    for name, ms in times:
        print(f"| {name} | {ms:.1f} | {ms / anchor:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
