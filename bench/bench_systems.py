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

Two figures, target ≤ 1 % each:

1. side by side: the median per-frame time ratio kittiodom/library, and the largest pose
   difference (genz-icp is not deterministic from run to run, so its two poses differ by
   millimetres, and so does its work per frame: its ratio is noisier);
2. the wrapper's own time: kittiodom's ``step`` with the library's entry points timed inside it
   (those the wrapper calls: the pipeline's registration, the scan correction, small_gicp's
   preprocessing and alignment); what is left is the wrapper's own work, as a share of the
   library's time. This one does not depend on the machine's load.

    python bench/bench_systems.py [--frames 60] [--repeat 3] [--dataset ROOT --sequence NN] [--only NAME ...]

By default a sequence is simulated along KITTI 00 into a temporary folder. Wall-clock timings:
noisy on a shared machine, the alternation keeps the comparison fair.
"""

from __future__ import annotations

import importlib.util
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from bench_estimators import bench_parser, bench_scans  # the same simulated drive as the kiss-icp bench (this folder)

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


ESTIMATORS: dict[str, tuple[str, dict]] = {
    "genz-icp": ("genz-icp", {}), "small-gicp": ("small-gicp", {}),
    "small-gicp VGICP": ("small-gicp", {"registration_type": "VGICP"}), "kiss-slam": ("kiss-slam", {}),
}
"""``{label: (estimator, parameters)}``: kittiodom's side of each comparison."""

SYSTEMS: dict[str, tuple[str, Callable[[], Step]]] = {
    "genz-icp": ("genz_icp", bare_genz),
    "small-gicp": ("small_gicp", lambda: bare_small_gicp("GICP")),
    "small-gicp VGICP": ("small_gicp", lambda: bare_small_gicp("VGICP")),
    "kiss-slam": ("kiss_slam", bare_kiss_slam),
}
"""``{label: (module, the library called directly)}``."""


def timing_patches(label: str) -> list[tuple[object, str]]:
    """``(owner, attribute)`` of the library entry points kittiodom's wrapper of ``label`` calls."""
    if label == "genz-icp":
        from genz_icp.genz_icp import GenZICP

        from kittiodom.estimators import genz

        # correct_kitti_scan is the expression of genz-icp's own KITTI loader (np.asarray included)
        return [(GenZICP, "register_frame"), (genz, "correct_kitti_scan")]
    if label.startswith("small-gicp"):
        import small_gicp

        return [(small_gicp, "preprocess_points"), (small_gicp, "align"), (small_gicp, "GaussianVoxelMap")]
    from kiss_slam.slam import KissSLAM

    from kittiodom.estimators import kissslam

    return [(KissSLAM, "process_scan"), (kissslam, "correct_kitti_scan")]  # as kiss-icp's KITTI loader


def own_time(label: str, scans: list[np.ndarray]) -> tuple[float, float]:
    """(seconds in the library's entry points, seconds in kittiodom's ``step`` altogether) over ``scans[1:]``.

    The scans are handed over already as (N, 3) float64, the libraries' input, so that the
    conversion every caller of the library needs (float32 → float64) is not counted as the wrapper's.
    """
    inside = [0.0]
    depth = [0]
    originals = []

    def timed(function):
        def call(*args, **kwargs):
            depth[0] += 1
            t0 = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                depth[0] -= 1
                if depth[0] == 0:  # count the outermost library call only
                    inside[0] += time.perf_counter() - t0

        return call

    for owner, attr in timing_patches(label):
        original = getattr(owner, attr)
        originals.append((owner, attr, original))
        if attr == "GaussianVoxelMap":  # a class whose construction and insert() are the library's work
            class TimedVoxelMap(original):
                __init__ = timed(original.__init__)
                insert = timed(original.insert)

            setattr(owner, attr, TimedVoxelMap)
        else:
            setattr(owner, attr, timed(original))
    try:
        name, params = ESTIMATORS[label]
        est = create(name, params)
        est.reset()
        total = 0.0
        points = [np.ascontiguousarray(scan[:, :3], dtype=np.float64) for scan in scans]
        est.step(Frame(0, points[0], 0.0))  # builds the library's pipeline: not per-frame work
        inside[0] = 0.0
        for i, xyz in enumerate(points[1:], start=1):
            frame = Frame(i, xyz, 0.1 * i)
            t0 = time.perf_counter()
            est.step(frame)
            total += time.perf_counter() - t0
    finally:
        for owner, attr, original in originals:
            setattr(owner, attr, original)
    return inside[0], total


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


def main() -> int:
    parser = bench_parser(__doc__, 60, "side-by-side runs of each system")
    parser.add_argument("--only", nargs="*", default=None, help="systems to time (default: every installed one)")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench_systems_") as tmp:
        seq, scans = bench_scans(args.dataset, args.sequence, args.frames, Path(tmp))
        print(f"sequence {seq.id}: {len(scans)} scans, {np.mean([len(s) for s in scans]):.0f} points each, "
              f"{args.repeat} side-by-side runs per system\n")
        print(f"{'system':<18} {'library f/s':>11} {'kittiodom f/s':>13} {'median ratio':>12} {'overhead':>9}"
              f" {'max |dQ|':>9} {'own time':>9}")
        for label, (module, bare) in SYSTEMS.items():
            if args.only is not None and label.split()[0] not in args.only and label not in args.only:
                continue
            if importlib.util.find_spec(module) is None:
                print(f"{label:<18} not installed")
                continue
            ratios, best_bare, best_ours, diff = [], np.inf, np.inf, 0.0
            for _ in range(args.repeat):
                t_bare, t_ours, d = lockstep(scans, bare(), wrapped(*ESTIMATORS[label]))
                ratios.append(t_ours / t_bare)
                best_bare, best_ours, diff = min(best_bare, t_bare.sum()), min(best_ours, t_ours.sum()), max(diff, d)
            ratio = float(np.median(np.concatenate(ratios)))
            inside, total = own_time(label, scans)
            print(f"{label:<18} {len(scans) / best_bare:11.1f} {len(scans) / best_ours:13.1f} {ratio:12.4f}"
                  f" {100 * (ratio - 1):+8.2f}% {diff:9.1e} {100 * (total - inside) / inside:8.2f}%")
        print("\ntarget <= 1 %: overhead (side by side, median per frame) and own time (the wrapper's work outside "
              "the library's calls, share of their time)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
