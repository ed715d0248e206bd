"""Average the frame-to-frame motions of several estimated trajectories: an ensemble of models.

    python scripts/average_trajectories.py OUT_DIR EVAL_DIR EVAL_DIR [...] [--sequences 09 10]

Each EVAL_DIR is an ``evaluate`` folder of one estimator (KITTI camera-frame poses ``SEQ.txt``),
for instance one a model trained with another seed. For each sequence every input must hold the
same frames. Between each pair of stored consecutive poses the motions ``T_i = P_{i+1}⁻¹ P_i``
(the labels' convention, docs/conventions.md) are averaged — the chordal L2 mean rotation and the
mean translation (``kittiodom.transforms.mean_transform``) — and chained again from the first
input's first pose. ``OUT_DIR/SEQ.txt`` can then be scored like any result:
``kittiodom evaluate --estimator file:OUT_DIR --dataset KITTI_ROOT --sequences …``.

Written by hand: averaging motions of independent trajectories is an analysis, not an estimator
that reads scans (the sampling ensemble, ``deep --param samples=K``, is the in-model one).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from kittiodom.errors import InputError  # noqa: E402
from kittiodom.kitti import read_poses, write_poses  # noqa: E402
from kittiodom.labels import frame_to_frame, integrate  # noqa: E402
from kittiodom.trajectory import Trajectory  # noqa: E402
from kittiodom.transforms import mean_transform  # noqa: E402


def average(trajectories: list[Trajectory]) -> Trajectory:
    """The trajectory whose motion between each pair of consecutive stored frames is the mean of
    the inputs' motions (all inputs hold the same frames; camera frame in, camera frame out)."""
    first = trajectories[0]
    motions = np.stack([frame_to_frame(t.poses) for t in trajectories], axis=1)  # (N-1, K, 4, 4)
    mean = np.stack([mean_transform(m) for m in motions]) if len(motions) else np.zeros((0, 4, 4))
    return Trajectory(integrate(mean, first.poses[0]), first.frames)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="folder to write the averaged SEQ.txt into")
    ap.add_argument("inputs", type=Path, nargs="+", help="evaluate folders of one estimator each (hold SEQ.txt)")
    ap.add_argument("--sequences", nargs="+", help="default: the SEQ.txt every input holds")
    args = ap.parse_args(argv)
    try:
        if len(args.inputs) < 2:
            raise InputError("give two or more folders to average", args.inputs[0])
        held = [{p.stem for p in d.glob("[0-9][0-9].txt")} for d in args.inputs]
        sequences = args.sequences or sorted(set.intersection(*held))
        if not sequences:
            raise InputError("no SEQ.txt poses common to all inputs", args.inputs[0])
        results = {}
        for seq in sequences:
            trajectories = [read_poses(d / f"{seq}.txt") for d in args.inputs]
            for d, t in zip(args.inputs[1:], trajectories[1:], strict=True):
                if not np.array_equal(t.frames, trajectories[0].frames):
                    raise InputError(f"holds other frames than {args.inputs[0] / f'{seq}.txt'} "
                                     f"({len(t)} poses against {len(trajectories[0])})", d / f"{seq}.txt")
            results[seq] = average(trajectories)
    except InputError as exc:
        print(f"average_trajectories: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    for seq, trajectory in results.items():
        write_poses(args.out / f"{seq}.txt", trajectory)
    print(f"averaged {len(args.inputs)} trajectories of {', '.join(results)} into {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
