"""What a model trained on simulated scans does on real ones (sim-to-real), as figures.

    python bench/sim_to_real.py [--model deep:pretrained] [--unidentified DIR_OF_REAL_CONSECUTIVE_SCANS]

1. The two real KITTI 00 pairs of ``tests/data`` (94→95, 198→199), with ground truth: RTE / RRE
   of the model, the model with the sampling ensemble (``samples=8``), both with the road planes'
   roll and pitch (``level=ground``), all without the fine-level refinement (``refine=none``, the
   paper's network), then the model with its refinement (``deep refined``, the run's own
   ``refine/`` if it has one, else the same as ``deep``), the model refined by ICP, ICP alone and
   constant velocity.
2. Six real consecutive HDL-64E scans without ground truth (``scans_unidentified``, if present):
   the model's estimate (single and ensemble, with and without the levelling) of each consecutive
   pair against ICP's (which is accurate to about a centimetre on such pairs, see the README), as
   a difference.

Prints Markdown tables; there is no pass mark (the shipped model never saw a real scan).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from kittiodom.dataset import KittiOdometry  # noqa: E402
from kittiodom.estimators.registry import create  # noqa: E402
from kittiodom.kitti import read_scan  # noqa: E402
from kittiodom.labels import relative_errors  # noqa: E402

LEVELLED: dict[str, list[bool]] = {}
"""Per levelling estimator: whether each of its registrations took the road planes' tilt."""


def _register(est, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    result = est.register(est.preprocess(a), est.preprocess(b))
    if "levelled" in result.info:
        LEVELLED.setdefault(f"{est.name} samples={est.config.samples}", []).append(bool(result.info["levelled"]))
    return result.transformation


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="deep:pretrained", help="deep spec (default deep:pretrained)")
    parser.add_argument("--unidentified", type=Path,
                        default=ROOT.parent / "shared" / "data" / "scans_unidentified" / "patchworkpp_hdl64")
    args = parser.parse_args()
    arg = args.model.partition(":")[2]
    coarse = {"threads": "1", "refine": "none"}
    methods = {
        "deep": create(args.model, coarse),
        "deep samples=8": create(args.model, {**coarse, "samples": "8"}),
        "deep level=ground": create(args.model, {**coarse, "level": "ground"}),
        "deep samples=8 level=ground": create(args.model, {**coarse, "samples": "8", "level": "ground"}),
        "deep refined": create(args.model, {"threads": "1"}),
        "deep+icp": create(f"deep+icp:{arg}", {"threads": "1", "icp_input": "voxel"}),
        "icp": create("icp", {"init": "identity"}),
        "constant-velocity": create("constant-velocity"),
    }
    seq = KittiOdometry(ROOT / "tests" / "data" / "kitti")["00"]
    labels = seq.labels("velodyne")
    print(f"## Real KITTI 00 pairs (ground truth), model {args.model}\n")
    print("| pair | " + " | ".join(f"{m} RTE (cm) / RRE (°)" for m in methods) + " |")
    print("|---|" + "---|" * len(methods))
    for frame in (94, 198):
        a, b = seq.scan(frame), seq.scan(frame + 1)
        cells = []
        for est in methods.values():
            T = _register(est, a, b)
            t, r = relative_errors(labels[frame], T)
            cells.append(f"{float(t) * 100:.1f} / {float(r):.3f}")
        print(f"| {frame}→{frame + 1} | " + " | ".join(cells) + " |")
    scans = sorted(args.unidentified.glob("*.bin")) if args.unidentified.is_dir() else []
    if len(scans) >= 2:
        print(f"\n## Six real consecutive scans without ground truth ({args.unidentified.name}): against ICP\n")
        compared = ("deep", "deep samples=8", "deep level=ground", "deep samples=8 level=ground", "deep refined",
                    "deep+icp")
        print("| pair | ICP motion (m, °) | " + " | ".join(f"{m} − ICP (cm, °)" for m in compared) + " |")
        print("|---|---|" + "---|" * len(compared))
        for i in range(len(scans) - 1):
            a, b = read_scan(scans[i]), read_scan(scans[i + 1])
            ref = _register(methods["icp"], a, b)
            motion_t, motion_r = relative_errors(np.eye(4), ref)
            row = [f"{float(motion_t):.3f}, {float(motion_r):.3f}"]
            for name in compared:
                t, r = relative_errors(ref, _register(methods[name], a, b))
                row.append(f"{float(t) * 100:.1f}, {float(r):.3f}")
            print(f"| {scans[i].stem}→{scans[i + 1].stem} | " + " | ".join(row) + " |")
    else:
        print(f"\n(no unidentified scans at {args.unidentified})")
    for spec, flags in LEVELLED.items():
        print(f"\n{spec}: the road planes' tilt taken on {sum(flags)} of {len(flags)} pairs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
