"""Speed of ``kittiodom prepare`` on the real scans of tests/data (sequence 00, frames 94, 95, 198, 199).

Measures in one run:

1. the per-frame pipeline (read scan, crop, Patchwork++ split, FPS of both parts, gather) against
   the anchor, the FPS calls alone on the same parts; prints frames/s of each and their ratio
   (target: pipeline ≤ 1.5 × FPS alone);
2. the whole command end to end (``prepare`` with shards written) on a temporary KITTI root whose
   frames are copies of the four scans, with ``--workers 1`` and ``--workers 2``, and the
   extrapolation to all of KITTI 00–10 (23201 frames; target < 15 min with 2 workers);
3. with ``--storage``: HDF5 layouts (compression, chunking) — file size, write time, and random
   pair reads per second, against the uncompressed layout.

    python bench/bench_prepare.py [--sampling 8k4k] [--repeat 5] [--frames 48] [--storage]

Timings on a shared machine are noisy: the minimum over repeats is reported, by the wall clock and
by the process CPU clock (less sensitive to other processes; the libraries run single-threaded).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from kittiodom import kitti  # noqa: E402
from kittiodom.sampling import SamplingConfig, crop, fps_indices, sample_frame, split_ground  # noqa: E402
from kittiodom.trajectory import Trajectory  # noqa: E402

DATA = ROOT / "tests" / "data" / "kitti"
SCANS = [DATA / "sequences" / "00" / "velodyne" / f"{f:06d}.bin" for f in (94, 95, 198, 199)]
KITTI_FRAMES = 23201


def per_frame(config: SamplingConfig, repeat: int) -> dict[str, float]:
    """Per-frame seconds (mean over the scans of each scan's best over ``repeat`` interleaved runs).

    ``pipeline``: read + crop + Patchwork++ + FPS + gather (``sample_frame``); ``fps``: the FPS
    calls alone on the same parts (the anchor); ``ground``: Patchwork++ alone.
    """
    parts = []
    for path in SCANS:
        pts = crop(kitti.read_scan(path), config.crop)
        if config.split:
            g, ng = split_ground(pts, config.ground_params)
            parts.append((pts, [(np.ascontiguousarray(pts[ng, :3]), config.nonground),
                                (np.ascontiguousarray(pts[g, :3]), config.ground)]))
        else:
            parts.append((pts, [(np.ascontiguousarray(pts[:, :3]), config.nonground)]))
    keys = ("pipeline", "fps", "ground")
    best = {(key, clock): np.full(len(SCANS), np.inf) for key in keys for clock in ("wall", "cpu")}

    def timed(key: str, k: int, fn) -> None:
        w, c = time.perf_counter(), time.process_time()
        fn()
        best[key, "wall"][k] = min(best[key, "wall"][k], time.perf_counter() - w)
        best[key, "cpu"][k] = min(best[key, "cpu"][k], time.process_time() - c)

    for r in range(repeat):
        for k, path in enumerate(SCANS):
            timed("pipeline", k, lambda: sample_frame(kitti.read_scan(path), config, [r, k]))  # noqa: B023
            timed("fps", k, lambda: [fps_indices(xyz, n, (r * 7919) % len(xyz), config.fps_height)  # noqa: B023
                                     for xyz, n in parts[k][1]])  # noqa: B023
            if config.split:
                timed("ground", k, lambda: split_ground(parts[k][0], config.ground_params))  # noqa: B023
    return {f"{key}_{clock}": float(v.mean()) for (key, clock), v in best.items()}


def make_root(root: Path, frames: int) -> None:
    """A KITTI root with ``frames`` consecutive frames (copies of the four scans, real poses 0..frames-1)."""
    (root / "poses").mkdir(parents=True)
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    shutil.copy(DATA / "sequences" / "00" / "calib.txt", seq / "calib.txt")
    poses = kitti.read_poses(DATA / "poses" / "00.txt").poses[:frames]
    kitti.write_poses(root / "poses" / "00.txt", Trajectory(poses, np.arange(frames)))
    for f in range(frames):
        shutil.copy(SCANS[f % len(SCANS)], seq / "velodyne" / f"{f:06d}.bin")


def end_to_end(root: Path, out: Path, sampling: str, workers: int) -> float:
    from kittiodom.prepare import PrepareRequest, prepare

    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    prepare(PrepareRequest(dataset=str(root), out=str(out), sequences=["00"], sampling=sampling,
                           augment=True, workers=workers, progress=False))
    return time.perf_counter() - t


def storage_bench(config: SamplingConfig, tmp: Path, frames: int = 64, reads: int = 400) -> None:
    import h5py

    from kittiodom.shards import Storage, write_frame_shard

    sampled = [sample_frame(kitti.read_scan(SCANS[f % 4]), config, [f]) for f in range(frames)]
    ng = np.stack([s.nonground for s in sampled])
    g = np.stack([s.ground for s in sampled])
    counts = np.stack([s.counts for s in sampled])
    layouts = [
        ("none, chunk 1 frame", Storage()),
        ("none, contiguous-ish chunk 16", Storage(frames_per_chunk=16)),
        ("lzf", Storage(compression="lzf")),
        ("lzf + shuffle", Storage(compression="lzf", shuffle=True)),
        ("gzip 1 + shuffle", Storage(compression="gzip", level=1, shuffle=True)),
        ("gzip 4 + shuffle", Storage(compression="gzip", level=4, shuffle=True)),
    ]
    rng = np.random.default_rng(0)
    order = rng.integers(0, frames - 1, reads)
    rows = []
    for name, storage in layouts:
        path = tmp / f"layout-{len(rows)}.h5"
        t = time.perf_counter()
        write_frame_shard(path, "00", np.arange(frames), ng, g, counts, np.zeros(frames), np.zeros(frames), "k",
                          storage=storage)
        write_s = time.perf_counter() - t
        with h5py.File(path, "r") as f:
            dn, dg = f["nonground"], f["ground"]
            t = time.perf_counter()
            for i in order:
                for j in (i, i + 1):
                    dn[j]
                    dg[j]
            read_s = time.perf_counter() - t
        rows.append((name, path.stat().st_size / frames / 1024, frames / write_s, reads / read_s))
    base = rows[0]
    print(f"\nstorage, {frames} frames of {config.name}: KiB/frame, frames written/s, random pairs read/s")
    for name, kib, wps, rps in rows:
        print(f"  {name:<32} {kib:8.1f} KiB ({kib / base[1]:.2f}x)  write {wps:7.0f}/s  read {rps:7.0f}/s "
              f"({rps / base[3]:.2f}x)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sampling", default="8k4k")
    parser.add_argument("--repeat", type=int, default=10)
    parser.add_argument("--frames", type=int, default=48, help="frames of the end-to-end runs")
    parser.add_argument("--storage", action="store_true", help="also compare HDF5 layouts")
    parser.add_argument("--no-end-to-end", action="store_true")
    args = parser.parse_args()
    config = SamplingConfig.parse(args.sampling)

    t = per_frame(config, args.repeat)
    print(f"sampling {config.name}, {len(SCANS)} real scans, each scan's best of {args.repeat} interleaved runs")
    for clock in ("wall", "cpu"):
        pipe, fps = t[f"pipeline_{clock}"], t[f"fps_{clock}"]
        print(f" {clock} clock:")
        print(f"  FPS alone (anchor)   {1 / fps:7.1f} frames/s  ({fps * 1e3:.1f} ms/frame)")
        print(f"  per-frame pipeline   {1 / pipe:7.1f} frames/s  ({pipe * 1e3:.1f} ms/frame; Patchwork++ alone "
              f"{t[f'ground_{clock}'] * 1e3:.1f} ms)")
        print(f"  ratio pipeline / FPS {pipe / fps:.2f}  (target <= 1.5)")
        print(f"  extrapolation: {KITTI_FRAMES} frames x {pipe * 1e3:.1f} ms / 2 workers = "
              f"{KITTI_FRAMES * pipe / 2 / 60:.1f} min of sampling with --workers 2 on 2 free cores (target < 15 min)")

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if not args.no_end_to_end:
            make_root(tmp / "kitti", args.frames)
            for workers in (1, 2):
                wall = end_to_end(tmp / "kitti", tmp / f"out{workers}", config.name, workers)
                rate = args.frames / wall
                print(f"  prepare end to end, --workers {workers}: {args.frames} frames in {wall:.2f} s = "
                      f"{rate:.1f} frames/s -> KITTI 00-10 ({KITTI_FRAMES} frames) in "
                      f"{KITTI_FRAMES / rate / 60:.1f} min (target < 15 min with 2 workers; "
                      f"includes process start-up)")
        if args.storage:
            storage_bench(config, tmp)


if __name__ == "__main__":
    main()
