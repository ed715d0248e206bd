"""Ground segmentation quality of the sampling step (Patchwork++) on labelled scans.

Precision and recall of the ground class over the cropped points (|x|, |y| ≤ 50 m), against
SemanticKITTI labels: road 40, parking 44, sidewalk 48, other-ground 49, lane-marking 60 and
terrain 72 are ground. By default a short sequence is simulated (``kittiodom simulate``, which
writes these labels) into a temporary folder; ``--dataset ROOT --sequence NN`` uses labelled scans
already on disk (e.g. SemanticKITTI). Also compares Patchwork++ variants (RNR off, fewer plane-fit iterations) and time.

    python bench/bench_ground.py [--frames 20] [--dataset ROOT --sequence NN]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from kittiodom.dataset import KittiOdometry  # noqa: E402
from kittiodom.sampling import GroundConfig, split_ground  # noqa: E402

GROUND = (40, 44, 48, 49, 60, 72)


def evaluate(seq, frames: list[int], config: GroundConfig, crop_m: float = 50.0, **patchwork) -> dict:
    import pypatchworkpp

    from kittiodom import sampling

    tp = fp = fn = tn = 0
    seconds = 0.0
    for f in frames:
        pts = seq.scan(f)
        labels = seq.semantic_labels(f)
        x, y = pts[:, 0], pts[:, 1]
        keep = (np.abs(x) <= crop_m) & (np.abs(y) <= crop_m)
        pts, labels = pts[keep], labels[keep]
        truth = np.isin(labels, GROUND)
        t = time.perf_counter()
        if patchwork:
            params = pypatchworkpp.Parameters()
            params.verbose = False
            params.sensor_height = config.sensor_height
            for key, value in patchwork.items():
                setattr(params, key, value)
            with sampling._quiet_stdout():
                est = pypatchworkpp.patchworkpp(params)
            est.estimateGround(np.ascontiguousarray(pts, dtype=np.float32))
            ground_idx = est.getGroundIndices()
        else:
            ground_idx, _ = split_ground(pts, config)
        seconds += time.perf_counter() - t
        pred = np.zeros(len(pts), bool)
        pred[ground_idx] = True
        tp += int((pred & truth).sum())
        fp += int((pred & ~truth).sum())
        fn += int((~pred & truth).sum())
        tn += int((~pred & ~truth).sum())
    precision = tp / max(tp + fp, 1)
    recall = tp / max(tp + fn, 1)
    return {
        "precision": precision,
        "recall": recall,
        "f1": 2 * precision * recall / max(precision + recall, 1e-12),
        "ground_share": (tp + fn) / max(tp + fp + fn + tn, 1),
        "ms_per_frame": seconds / len(frames) * 1e3,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="frames to simulate / evaluate")
    parser.add_argument("--dataset", help="KITTI root with labels/ (default: simulate one)")
    parser.add_argument("--sequence", default="00")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.dataset
        if root is None:
            from kittiodom.sim import SimConfig, simulate

            root = Path(tmp) / "sim"
            simulate(root, SimConfig(sequence_id=args.sequence, frames=(0, args.frames), seed=0), progress=False)
            print(f"simulated {args.frames} frames (kittiodom simulate, seed 0)")
        seq = KittiOdometry(root)[args.sequence]
        frames = [int(f) for f in seq.scan_frames[: args.frames] if seq.label_file(int(f)).is_file()]
        if not frames:
            raise SystemExit(f"no labelled scans in {seq.dir}")
        config = GroundConfig()
        rows = [
            ("Patchwork++ (used by prepare)", evaluate(seq, frames, config)),
            ("Patchwork++ without RNR", evaluate(seq, frames, config, enable_RNR=False)),
            ("Patchwork++ num_iter 2 (default 3)", evaluate(seq, frames, config, num_iter=2)),
            ("Patchwork++ without RNR/RVPF/TGR", evaluate(seq, frames, config, enable_RNR=False,
                                                         enable_RVPF=False, enable_TGR=False)),
        ]
        print(f"ground segmentation on {len(frames)} labelled frames of {seq.dir} (crop ±50 m), "
              f"ground = SemanticKITTI {GROUND}")
        for name, r in rows:
            print(f"  {name:<34} precision {r['precision']:.4f}  recall {r['recall']:.4f}  F1 {r['f1']:.4f}  "
                  f"ground share {r['ground_share']:.3f}  {r['ms_per_frame']:.1f} ms/frame")


if __name__ == "__main__":
    main()
