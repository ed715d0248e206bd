"""Benchmark: kittiodom's ``kiss-icp`` estimator against the bare ``kiss_icp`` pipeline, and frames/s of every estimator.

1. Wrapper overhead. The same scans (held in memory) go through ``KissICP.register_frame`` directly
   (kiss-icp's default config, its KITTI scan correction, as its own KITTI pipeline does) and through
   ``kittiodom.estimators.kiss.KissICPEstimator.step``, side by side frame by frame (order alternating), so
   that the machine's load hits both alike. The figure to look at is the median per-frame time
   ratio kittiodom/bare (target: overhead ≤ 10 %). The two must give the same poses.
2. Every installed scan estimator (defaults) through ``kittiodom.estimators.runner.run_sequence``: frames/s
   of the estimator alone (``step_s``) and with scan loading.

By default a sequence is simulated along KITTI 00 into a temporary folder; ``--dataset ROOT
--sequence NN`` uses scans on disk (e.g. the real KITTI odometry set).

    python bench/bench_estimators.py [--frames 100] [--repeat 3] [--dataset ROOT --sequence NN]

Wall-clock timings; on a shared machine they are noisy (the alternation keeps the comparison fair).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from kittiodom.dataset import KittiOdometry
from kittiodom.estimators.base import Frame, TrajectorySource
from kittiodom.estimators.kiss import KissICPEstimator, correct_kitti_scan
from kittiodom.estimators.registry import available, create
from kittiodom.estimators.runner import run_sequence

ROOT = Path(__file__).resolve().parent.parent


def lockstep(scans: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, float]:
    """Per-frame seconds of the bare kiss-icp pipeline and of kittiodom's estimator, run side by side.

    Both consume the same frame one after the other (order alternating per frame), so a load spike of
    the machine hits both; returns the two (n,) time arrays and the largest pose difference.
    """
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    pipeline = KissICP(config=load_config(None))  # kiss-icp's defaults, as its own KITTI pipeline
    est = KissICPEstimator()
    est.reset()
    Q = np.eye(4)
    bare, wrapped = np.zeros(len(scans)), np.zeros(len(scans))

    def run_bare(scan: np.ndarray) -> float:
        t0 = time.perf_counter()
        pipeline.register_frame(correct_kitti_scan(scan[:, :3].astype(np.float64)), np.array([]))
        return time.perf_counter() - t0

    def run_wrapped(i: int, scan: np.ndarray) -> float:
        nonlocal Q
        t0 = time.perf_counter()
        result = est.step(Frame(i, scan, 0.1 * i))
        seconds = time.perf_counter() - t0
        if result is not None:
            Q = Q @ np.linalg.inv(result.transformation)
        return seconds

    for i, scan in enumerate(scans):
        if i % 2:
            bare[i] = run_bare(scan)
            wrapped[i] = run_wrapped(i, scan)
        else:
            wrapped[i] = run_wrapped(i, scan)
            bare[i] = run_bare(scan)
    return bare, wrapped, float(np.abs(pipeline.last_pose - Q).max())


def simulate_sequence(root: Path, frames: int) -> None:
    from kittiodom.sim import SimConfig, simulate

    simulate(root, SimConfig(sequence_id="00", frames=(0, frames), trajectory=ROOT / "tests/data/kitti/poses/00.txt",
                             seed=0), workers=2, progress=False)


def bench_parser(doc: str, frames: int, repeat_help: str) -> argparse.ArgumentParser:
    """The options every estimator bench shares: ``--frames``, ``--repeat``, ``--dataset``, ``--sequence``."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--frames", type=int, default=frames, help=f"frames to use (default {frames})")
    parser.add_argument("--repeat", type=int, default=3, help=f"{repeat_help} (default 3)")
    parser.add_argument("--dataset", help="KITTI root with scans (default: simulate into a temporary folder)")
    parser.add_argument("--sequence", default="00")
    return parser


def bench_scans(dataset: str | None, sequence: str, frames: int, tmp: Path) -> tuple:
    """``(sequence, scans)``: the first ``frames`` scans of ``dataset`` (default: a drive simulated into ``tmp``)."""
    root = Path(dataset) if dataset else tmp
    if not dataset:
        t0 = time.perf_counter()
        simulate_sequence(root, frames)
        print(f"simulated {frames} frames along KITTI 00 in {time.perf_counter() - t0:.1f} s")
    seq = KittiOdometry(root)[sequence]
    return seq, [seq.scan(int(f)) for f in seq.scan_frames[:frames]]


def main() -> int:
    parser = bench_parser(__doc__, 100, "alternating runs of each kiss variant")
    parser.add_argument("--skip", nargs="*", default=[], help="estimators not to time")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench_estimators_") as tmp:
        seq, scans = bench_scans(args.dataset, args.sequence, args.frames, Path(tmp))
        frames = seq.scan_frames[: args.frames]
        print(f"sequence {seq.id}: {len(scans)} scans, {np.mean([len(s) for s in scans]):.0f} points each\n")

        print("1. kiss-icp: bare kiss_icp.KissICP vs kittiodom's estimator, side by side on the same in-memory scans")
        best_bare = best_wrapped = np.inf
        ratios = []
        for _ in range(args.repeat):
            bare, wrapped, diff = lockstep(scans)
            best_bare, best_wrapped = min(best_bare, bare.sum()), min(best_wrapped, wrapped.sum())
            ratios.append(wrapped / bare)
        ratio = float(np.median(np.concatenate(ratios)))
        print(f"   bare kiss_icp.KissICP     {len(scans) / best_bare:8.1f} frames/s   (best of {args.repeat} runs)")
        print(f"   kittiodom kiss-icp        {len(scans) / best_wrapped:8.1f} frames/s")
        print(f"   time per frame kittiodom/bare, median over {sum(len(r) for r in ratios)} frames: {ratio:.3f}"
              f"   overhead {100 * (ratio - 1):+.1f} % (target <= +10 %)")
        print(f"   same poses: max |Q_bare - Q_kittiodom| = {diff:.2e}\n")

        print("2. every scan estimator through the runner (defaults; scans read from disk)")
        print(f"   {'estimator':<20} {'frames/s':>10} {'with load':>10}  note")
        for name in available():
            if name in args.skip:
                continue
            try:
                est = create(name)
            except Exception as exc:  # e.g. deep needs a trained model
                print(f"   {name:<20} {'-':>10} {'-':>10}  skipped: {str(exc).splitlines()[0][:80]}")
                continue
            if isinstance(est, TrajectorySource):
                print(f"   {name:<20} {'-':>10} {'-':>10}  reads no scans")
                continue
            result = run_sequence(est, seq, frames, show_progress=False)
            step, load = result.step_seconds.sum(), result.load_seconds.sum()
            note = f"{len(result.failures)} failed frames" if result.failures else ""
            print(f"   {name:<20} {len(frames) / step:10.1f} {len(frames) / (step + load):10.1f}  {note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
