"""Benchmark: kittiodom's wrappers of genz-icp, small-gicp and kiss-slam against each library called directly.

For every installed system, the same scans (held in memory) go through the library's own calls
and through kittiodom's estimator ``step``, side by side frame by frame (order alternating), so
that the machine's load hits both alike:

- ``genz-icp``: ``genz_icp.genz_icp.GenZICP.register_frame`` with genz-icp's KITTI preset
  (``load_config("kitti")``) and its KITTI scan correction, as its own KITTI pipeline runs;
- ``small-gicp``: ``small_gicp.preprocess_points`` once per scan and ``small_gicp.align`` of
  consecutive scans started from the previous estimate (its ``kitti_odometry.py`` example), GICP
  and VGICP;
- ``kiss-slam``: ``kiss_slam.slam.KissSLAM.process_scan`` with kiss-slam's defaults (deskew off,
  kiss-icp's KITTI scan correction, as on KITTI).

The figure to look at is the median per-frame time ratio kittiodom/library (target: ≤ 1.01,
i.e. ≤ 1 % overhead); the largest pose difference shows they compute the same thing (genz-icp is
not deterministic from run to run, so its two poses differ by millimetres).

    python bench/bench_systems.py [--frames 60] [--repeat 3] [--dataset ROOT --sequence NN] [--only NAME ...]

By default a sequence is simulated along KITTI 00 into a temporary folder. Wall-clock timings:
noisy on a shared machine, the alternation keeps the comparison fair.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from kittiodom.dataset import KittiOdometry
from kittiodom.estimators.base import Frame
from kittiodom.estimators.registry import create

ROOT = Path(__file__).resolve().parent.parent
Step = Callable[[int, np.ndarray], np.ndarray]
"""One frame in, the LiDAR pose of that frame (4x4, first frame at the identity) out."""


def wrapped(name: str, params: dict | None = None) -> Step:
    """kittiodom's estimator ``name``: ``step`` per frame, poses integrated as the runner does."""
    est = create(name, params or {})
    est.reset()
    Q = np.eye(4)

    def step(i: int, scan: np.ndarray) -> np.ndarray:
        nonlocal Q
        result = est.step(Frame(i, scan, 0.1 * i))
        if result is not None:
            Q = Q @ np.linalg.inv(result.transformation)
        return Q

    return step


def bare_genz() -> Step:
    from genz_icp.config import load_config
    from genz_icp.genz_icp import GenZICP
    from genz_icp.pybind import genz_icp_pybind as g

    pipeline = GenZICP(load_config(Path("kitti")))  # genz-icp's pretuned KITTI preset

    def step(i: int, scan: np.ndarray) -> np.ndarray:
        xyz = np.asarray(g._correct_kitti_scan(g._Vector3dVector(scan[:, :3].astype(np.float64))))
        pipeline.register_frame(xyz, None)
        return pipeline.last_pose

    return step


def bare_small_gicp(registration_type: str) -> Step:
    import small_gicp

    state: dict = {"previous": None, "T": np.eye(4), "Q": np.eye(4)}

    def step(i: int, scan: np.ndarray) -> np.ndarray:
        cloud, tree = small_gicp.preprocess_points(scan[:, :3].astype(np.float64), 0.25)
        if state["previous"] is not None:
            if registration_type == "VGICP":
                voxels = small_gicp.GaussianVoxelMap(1.0)
                voxels.insert(cloud)
                result = small_gicp.align(voxels, state["previous"], state["T"])
            else:
                result = small_gicp.align(cloud, state["previous"], tree, state["T"])
            state["T"] = result.T_target_source  # maps the previous scan into this one
            state["Q"] = state["Q"] @ np.linalg.inv(state["T"])
        state["previous"] = cloud
        return state["Q"]

    return step


def bare_kiss_slam() -> Step:
    from kiss_icp.pybind import kiss_icp_pybind as k
    from kiss_slam.config import load_config
    from kiss_slam.slam import KissSLAM

    config = load_config(None)
    config.odometry.preprocessing.deskew = False  # KITTI: kiss-icp's loader gives no per-point times
    slam = KissSLAM(config)
    state = {"Q": np.eye(4)}

    def step(i: int, scan: np.ndarray) -> np.ndarray:
        xyz = np.asarray(k._correct_kitti_scan(k._Vector3dVector(scan[:, :3].astype(np.float64))))
        slam.process_scan(xyz, np.zeros(0))
        if i:
            state["Q"] = state["Q"] @ slam.odometry.last_delta
        return state["Q"]

    return step


SYSTEMS: dict[str, tuple[str, Callable[[], Step], Callable[[], Step]]] = {
    "genz-icp": ("genz_icp", bare_genz, lambda: wrapped("genz-icp")),
    "small-gicp": ("small_gicp", lambda: bare_small_gicp("GICP"), lambda: wrapped("small-gicp")),
    "small-gicp VGICP": ("small_gicp", lambda: bare_small_gicp("VGICP"),
                         lambda: wrapped("small-gicp", {"registration_type": "VGICP"})),
    "kiss-slam": ("kiss_slam", bare_kiss_slam, lambda: wrapped("kiss-slam")),
}
"""``{label: (module, library called directly, kittiodom's estimator)}``."""


def lockstep(scans: list[np.ndarray], bare: Step, ours: Step) -> tuple[np.ndarray, np.ndarray, float]:
    """Per-frame seconds of the library and of kittiodom's wrapper side by side, and the largest pose difference."""
    t_bare, t_ours = np.zeros(len(scans)), np.zeros(len(scans))
    diff = 0.0
    for i, scan in enumerate(scans):
        order = (0, 1) if i % 2 else (1, 0)
        poses = [None, None]
        for which in order:
            t0 = time.perf_counter()
            poses[which] = np.array((bare, ours)[which](i, scan))
            (t_bare, t_ours)[which][i] = time.perf_counter() - t0
        diff = max(diff, float(np.abs(poses[0] - poses[1]).max()))
    return t_bare, t_ours, diff


def simulate_sequence(root: Path, frames: int) -> None:
    from kittiodom.sim import SimConfig, simulate

    simulate(root, SimConfig(sequence_id="00", frames=(0, frames), trajectory=ROOT / "tests/data/kitti/poses/00.txt",
                             seed=0), workers=2, progress=False)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60, help="frames to use (default 60)")
    parser.add_argument("--repeat", type=int, default=3, help="side-by-side runs of each system (default 3)")
    parser.add_argument("--dataset", help="KITTI root with scans (default: simulate into a temporary folder)")
    parser.add_argument("--sequence", default="00")
    parser.add_argument("--only", nargs="*", default=None, help="systems to time (default: every installed one)")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench_systems_") as tmp:
        if args.dataset:
            root = Path(args.dataset)
        else:
            root = Path(tmp)
            t0 = time.perf_counter()
            simulate_sequence(root, args.frames)
            print(f"simulated {args.frames} frames along KITTI 00 in {time.perf_counter() - t0:.1f} s")
        seq = KittiOdometry(root)[args.sequence]
        scans = [seq.scan(int(f)) for f in seq.scan_frames[: args.frames]]
        print(f"sequence {seq.id}: {len(scans)} scans, {np.mean([len(s) for s in scans]):.0f} points each, "
              f"{args.repeat} side-by-side runs per system\n")
        print(f"{'system':<18} {'library f/s':>11} {'kittiodom f/s':>13} {'median ratio':>12} {'overhead':>9}"
              f" {'max |dQ|':>9}")
        for label, (module, bare, ours) in SYSTEMS.items():
            if args.only is not None and label.split()[0] not in args.only and label not in args.only:
                continue
            if importlib.util.find_spec(module) is None:
                print(f"{label:<18} not installed")
                continue
            ratios, best_bare, best_ours, diff = [], np.inf, np.inf, 0.0
            for _ in range(args.repeat):
                t_bare, t_ours, d = lockstep(scans, bare(), ours())
                ratios.append(t_ours / t_bare)
                best_bare, best_ours, diff = min(best_bare, t_bare.sum()), min(best_ours, t_ours.sum()), max(diff, d)
            ratio = float(np.median(np.concatenate(ratios)))
            print(f"{label:<18} {len(scans) / best_bare:11.1f} {len(scans) / best_ours:13.1f} {ratio:12.4f}"
                  f" {100 * (ratio - 1):+8.2f}% {diff:9.1e}")
        print("\ntarget: median ratio <= 1.01 (the wrapper adds at most 1 % to the library's own calls)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
