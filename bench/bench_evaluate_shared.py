"""``kittiodom evaluate`` with several rows of one deep network: one call against one call per row.

    python bench/bench_evaluate_shared.py                 # deep:pretrained, 4 rows, 40 frames, 1 worker
    python bench/bench_evaluate_shared.py --frames 80 --workers 2 --rounds 2

The rows are the shipped model's network alone (``refine=none``), refined, levelled by the road
planes (``level=ground``) and ``deep+icp`` on the voxelized scan: in one call they predict each
pair once and share it; one call per row predicts it once per row. The sequence is the real KITTI
scans of ``tests/data`` (frames 94, 95, 198, 199 of 00), repeated to ``--frames`` with the real
poses of 00. Each round times a 2048³ float32 matmul first (``anchor``, the fastest of three) and
prints both wall clocks in seconds and per anchor, and their ratio (each call's start-up, model
loading included, is in its time); the trajectories of both are checked to be equal (the ICP row
within 1e-9: Open3D's multithreaded voxel grid differs in the last bit between runs).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "kitti"
REAL = (94, 95, 198, 199)
ROWS = {
    "network": ["--param", "refine=none"],
    "refined": [],
    "levelled": ["--param", "level=ground", "--param", "refine=none"],
    "icp": ["--param", "refine=none", "--param", "icp_input=voxel"],
}


def _anchor() -> float:
    """The fastest of three 2048³ float32 matmuls after a warm-up one, seconds."""
    import torch

    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    a @ b
    times = []
    for _ in range(3):
        t = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t)
    return min(times)


def _root(out: Path, frames: int) -> Path:
    from kittiodom import kitti
    from kittiodom.trajectory import Trajectory

    velodyne = out / "sequences" / "00" / "velodyne"
    velodyne.mkdir(parents=True)
    (out / "poses").mkdir()
    shutil.copy(DATA / "sequences" / "00" / "calib.txt", out / "sequences" / "00" / "calib.txt")
    gt = kitti.read_poses(DATA / "poses" / "00.txt")
    kitti.write_poses(out / "poses" / "00.txt", Trajectory(gt.poses[:frames], list(range(frames))), with_index=True)
    for f in range(frames):
        shutil.copy(DATA / "sequences" / "00" / "velodyne" / f"{REAL[f % 4]:06d}.bin", velodyne / f"{f:06d}.bin")
    return out


def _args(label: str) -> list[str]:
    name = "deep+icp" if label == "icp" else "deep"
    return ["--estimator", f"{name}:pretrained", *ROWS[label], "--param", "threads=1", "--label", label]


def _evaluate(root: Path, out: Path, workers: int, labels: list[str]) -> float:
    from kittiodom.app.cli import main as cli

    args = [a for label in labels for a in _args(label)]
    t = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):  # its tables, warnings
        rc = cli(["evaluate", *args, "--dataset", str(root), "--sequences", "00", "--out", str(out),
                  "--workers", str(workers), "--no-plots", "--quiet"])
    if rc != 0:
        raise SystemExit(f"evaluate failed ({rc})")
    return time.perf_counter() - t


def _poses(out: Path, label: str, alone: bool):
    from kittiodom import kitti

    return kitti.read_poses(out / "00.txt" if alone else out / label / "00.txt").poses


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=1)
    args = parser.parse_args(argv)
    os.environ["KITTIODOM_NO_PROGRESS"] = "1"
    import numpy as np

    labels = list(ROWS)
    shared_rel, alone_rel = [], []
    with tempfile.TemporaryDirectory() as tmp:
        root = _root(Path(tmp) / "kitti", args.frames)
        for r in range(args.rounds):
            anchor = _anchor()
            shared_s = _evaluate(root, Path(tmp) / f"shared{r}", args.workers, labels)
            alone_s = sum(_evaluate(root, Path(tmp) / f"{label}{r}", args.workers, [label]) for label in labels)
            for label in labels:
                a, b = _poses(Path(tmp) / f"shared{r}", label, False), _poses(Path(tmp) / f"{label}{r}", label, True)
                if not np.allclose(a, b, rtol=0, atol=1e-9 if label == "icp" else 0):
                    raise SystemExit(f"round {r}: row {label} differs between the shared and the separate runs")
            shared_rel.append(shared_s / anchor)
            alone_rel.append(alone_s / anchor)
            print(f"round {r}: anchor {anchor * 1e3:.0f} ms; one call {shared_s:.1f} s ({shared_s / anchor:.0f}x anchor), "
                  f"one call per row {alone_s:.1f} s ({alone_s / anchor:.0f}x anchor): {alone_s / shared_s:.2f}x")
    ratio = statistics.median(alone_rel) / statistics.median(shared_rel)
    print(f"{len(labels)} rows of one network, {args.frames} frames, {args.workers} worker(s): "
          f"one call {ratio:.2f}x faster than one call per row (medians over {args.rounds} round(s), per anchor)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
