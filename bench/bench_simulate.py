"""Benchmark of ``kittiodom simulate``: scans per second, and the cost per scan against ray casting alone.

    PYTHONPATH=. python bench/bench_simulate.py [--frames 60] [--workers 2] [--repeat 3]

Measured in one run, on the default procedural drive and full HDL-64E resolution:

- ``cast``: Open3D ``RaycastingScene.cast_rays`` of one scan's rays into the static world (one
  thread), the anchor;
- ``scan``: a whole scan in one process (rays, static and moving-vehicle casting, noise,
  reflectance, labels, writing both files), and its overhead over ``cast``;

both as CPU time of this process (best of ``--repeat`` tries), which other processes on a shared
machine disturb far less than wall time;
- ``simulate``: the end-to-end command (world building, worker start-up, progress, manifest)
  with 1 and with ``--workers`` processes, in scans per second.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kittiodom import kitti  # noqa: E402
from kittiodom.sim import SimConfig, prepare_world, simulate  # noqa: E402
from kittiodom.sim.scanner import Scanner  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60, help="scans per measurement (default 60)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=3, help="tries per scan for the cast/scan ratio (default 3)")
    args = parser.parse_args()
    import open3d as o3d

    config = SimConfig(frames=(0, args.frames))
    t0 = time.perf_counter()
    Q, _, world = prepare_world(config)
    t_world = time.perf_counter() - t0
    scanner = Scanner(world, config.sensor, config.seed)
    scanner.scan(0, Q[0], 0.0)  # builds the BVH
    cast, full = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(len(Q)):
            dirs = scanner.directions @ Q[k, :3, :3].T
            rays = np.empty((len(dirs), 6), np.float32)
            rays[:, :3], rays[:, 3:] = Q[k, :3, 3], dirs
            rays_t = o3d.core.Tensor(rays)
            best_cast = best_full = np.inf
            # CPU time of this process, the fastest of a few tries: other processes' load stays out
            for _ in range(args.repeat):
                t = time.process_time()
                scanner.scene.cast_rays(rays_t, nthreads=1)
                best_cast = min(best_cast, time.process_time() - t)
                t = time.process_time()
                points, labels = scanner.scan(k, Q[k], k / config.sensor.rate_hz)
                kitti.write_label(Path(tmp) / f"{k:06d}.label", labels)
                kitti.write_scan(Path(tmp) / f"{k:06d}.bin", points)
                best_full = min(best_full, time.process_time() - t)
            cast.append(best_cast)
            full.append(best_full)
    c, f = float(np.median(cast)), float(np.median(full))
    print(f"world: {len(world.static)} triangles, {len(world.vehicles.s0)} moving vehicles, built in {t_world:.2f} s")
    print(f"cast (anchor):  {1000 * c:7.1f} ms/scan CPU (median over {len(Q)} scans of the best of {args.repeat})")
    print(f"scan (full):    {1000 * f:7.1f} ms/scan CPU = {f / c:.2f} x cast, overhead {100 * (f - c) / c:.0f}%")
    for workers in sorted({1, args.workers}):
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            simulate(Path(tmp) / "out", config, workers=workers, progress=False)
            wall = time.perf_counter() - t
        print(f"simulate, {workers} worker{'s' if workers > 1 else ' '}: {len(Q) / wall:6.1f} scans/s wall "
              f"({wall:.1f} s for {len(Q)} scans)")
    print("note: wall-clock figures on a shared machine are noisy")
    return 0


if __name__ == "__main__":
    sys.exit(main())
