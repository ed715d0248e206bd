"""Benchmark: the vectorized metrics (eval/) against the plain devkit port (tests/devkit_port.py).

Both score the ORB-SLAM2 estimate of KITTI sequence 00 (4541 poses) in the same run; the ratio
is the figure to look at (target ≥ 20×). Then ``kittiodom evaluate`` of that sequence is timed
as a whole process, start to exit (target: a couple of seconds), next to a bare interpreter.

    python bench/bench_metrics.py [--repeat 5] [--runs 3]

Timings are the best of the repeats (wall clock, seconds); on a shared machine they are noisy.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import devkit_port as dp  # noqa: E402
import numpy as np  # noqa: E402

from kittiodom.eval.drift import segment_errors  # noqa: E402
from kittiodom.eval.metrics import evaluate_sequence  # noqa: E402
from kittiodom.kitti import read_poses  # noqa: E402

GT = ROOT / "tests" / "data" / "kitti" / "poses" / "00.txt"
EST = ROOT / "tests" / "data" / "trajectories" / "kitti00_orb_slam2.txt"


def _once(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def race(ours, port, rounds: int) -> tuple[float, float]:
    """Best times of ``ours`` and ``port``, interleaved so that both see the same machine load."""
    t_ours, t_port = [], []
    for _ in range(rounds):
        t_ours += [_once(ours) for _ in range(4)]
        t_port.append(_once(port))
    return min(t_ours), min(t_port)


def bench_metrics(repeat: int) -> None:
    gt, est = read_poses(GT), read_poses(EST)
    gt_d, est_d = dp.load_poses(GT), dp.load_poses(EST)
    print(f"sequence 00: {len(gt)} poses, ORB-SLAM2 estimate; {repeat} interleaved rounds, best times")
    print(f"{'what':<34}{'eval/ s':>11}{'port s':>11}{'ratio':>9}")
    for align in ("none", "sim3"):
        ours = evaluate_sequence(gt, est, align).values
        port = dp.evaluate(gt_d, est_d, align)
        worst = max(abs(ours[k] - port[k]) / abs(port[k]) for k in ("t_rel_pct", "r_rel_deg_per_100m", "ate_m", "rte_m"))
        assert worst < 1e-9, f"results differ from the port ({worst:.2e} relative)"
        t_ours, t_port = race(lambda a=align: evaluate_sequence(gt, est, a), lambda a=align: dp.evaluate(gt_d, est_d, a), repeat)
        label = f"all metrics, align {align}"
        print(f"{label:<34}{t_ours:>11.4f}{t_port:>11.4f}{t_port / t_ours:>8.1f}×")
    # the devkit's own part: segment errors only (both on re-anchored poses)
    g, e, _ = dp.align(gt_d, est_d, "none")
    g_arr = np.stack([g[i] for i in range(len(g))])
    e_arr = np.stack([e[i] for i in range(len(e))])
    t_ours, t_port = race(lambda: segment_errors(g_arr, e_arr), lambda: dp.calc_sequence_errors(g, e), repeat)
    print(f"{'drift only (calcSequenceErrors)':<34}{t_ours:>11.4f}{t_port:>11.4f}{t_port / t_ours:>8.1f}×")


def bench_command(runs: int) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    with tempfile.TemporaryDirectory() as tmp:
        results = Path(tmp) / "orb_slam2"
        results.mkdir()
        shutil.copy(EST, results / "00.txt")
        base = [sys.executable, "-m", "kittiodom", "evaluate", "--estimator", f"file:{results}"]
        base += ["--dataset", str(GT.parent.parent), "--sequences", "00", "--quiet"]
        commands = {
            "python -c pass (interpreter only)": [sys.executable, "-c", "pass"],
            "python -c 'import numpy, pandas'": [sys.executable, "-c", "import numpy, pandas"],
            "kittiodom evaluate 00 --no-plots": [*base, "--out", f"{tmp}/a", "--no-plots"],
            "kittiodom evaluate 00 (with plots)": [*base, "--out", f"{tmp}/b"],
        }
        print(f"\nprocess start to exit, {runs} runs each (median, min), seconds")
        for label, cmd in commands.items():
            times = []
            for _ in range(runs):
                t0 = time.perf_counter()
                subprocess.run(cmd, check=True, env=env, cwd=tmp, stdout=subprocess.DEVNULL)
                times.append(time.perf_counter() - t0)
            print(f"{label:<40}{statistics.median(times):>8.2f}{min(times):>8.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="rounds of the in-process timings (4 + 1 runs each)")
    parser.add_argument("--runs", type=int, default=3, help="runs of each subprocess timing")
    args = parser.parse_args()
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, {os.cpu_count()} CPUs (shared: noisy)")
    bench_metrics(args.repeat)
    bench_command(args.runs)


if __name__ == "__main__":
    main()
