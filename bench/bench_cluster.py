"""``kittiodom prepare`` on Dask against the process pool, on the same frames (docs/scale.md).

Measures in one run, on a temporary KITTI root whose frames are copies of the four real scans of
tests/data (as bench/bench_prepare.py):

1. the anchor: ``prepare --workers 2`` end to end;
2. ``prepare --scheduler local:2`` end to end (the ``LocalCluster`` started and stopped by the
   command, as a user runs it), and on an already running 2-worker cluster (``--scheduler
   ADDRESS``, the steady state of a cluster); the throughput ratio of each to the anchor
   (target: ≥ 0.9);
3. the scheduling overhead per task: no-op tasks submitted to and gathered from the running
   cluster, seconds per task, and its share of one ``prepare`` task (``FRAMES_PER_TASK`` frames).

    python bench/bench_cluster.py [--sampling 8k4k] [--frames 64] [--repeat 2]

The runs alternate (pool, local:N, address) ``--repeat`` times; the minimum wall time of each is
reported (the machine's cores are shared).
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_prepare import make_root  # noqa: E402


def run(root: Path, out: Path, sampling: str, workers: int = 1, scheduler: str | None = None) -> float:
    from kittiodom.prepare import PrepareRequest, prepare

    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    prepare(PrepareRequest(dataset=str(root), out=str(out), sequences=["00"], sampling=sampling, augment=True,
                           workers=workers, scheduler=scheduler, progress=False))
    return time.perf_counter() - t


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sampling", default="8k4k")
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    os.environ["KITTIODOM_NO_PROGRESS"] = "1"
    import distributed

    from kittiodom.executor import task_overhead
    from kittiodom.prepare.frames import FRAMES_PER_TASK

    n = args.workers
    with tempfile.TemporaryDirectory() as tmp, distributed.LocalCluster(
        n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=logging.ERROR,
    ) as cluster, distributed.Client(cluster) as client:
        tmp = Path(tmp)
        make_root(tmp / "kitti", args.frames)
        best = {"pool": float("inf"), "local": float("inf"), "address": float("inf")}
        for _ in range(args.repeat):
            best["pool"] = min(best["pool"], run(tmp / "kitti", tmp / "pool", args.sampling, workers=n))
            best["local"] = min(best["local"], run(tmp / "kitti", tmp / "local", args.sampling,
                                                   scheduler=f"local:{n}"))
            best["address"] = min(best["address"], run(tmp / "kitti", tmp / "address", args.sampling,
                                                       scheduler=cluster.scheduler_address))
        same = all((tmp / "pool" / "frames" / p.name).read_bytes() == p.read_bytes()
                   for p in (tmp / "address" / "frames").iterdir())
        overhead = min(task_overhead(client, 500) for _ in range(3))
    per_frame = best["pool"] * n / args.frames
    print(f"prepare {args.frames} frames ({args.sampling}), {n} workers, best of {args.repeat}:")
    print(f"  --workers {n} (anchor):       {best['pool']:.2f} s = {args.frames / best['pool']:.1f} frames/s")
    for key, label in (("local", f"--scheduler local:{n}"), ("address", "--scheduler ADDRESS")):
        print(f"  {label + ':':<28}{best[key]:.2f} s = {args.frames / best[key]:.1f} frames/s, "
              f"throughput {best['pool'] / best[key]:.2f} x the pool's (target >= 0.9)")
    print(f"  shards byte-identical to the pool's: {same}")
    print(f"  scheduling overhead: {overhead * 1e3:.2f} ms per task (no-op round trip); one prepare task is "
          f"{FRAMES_PER_TASK} frames = {FRAMES_PER_TASK * per_frame * 1e3:.0f} ms of work here, overhead "
          f"{overhead / (FRAMES_PER_TASK * per_frame) * 100:.2f} %")


if __name__ == "__main__":
    main()
