"""``kittiodom simkitti``: a simulated KITTI_ROOT along the real KITTI 00-10 trajectories."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

HELP = "simulate SimKITTI: sequences 00-10 along the real KITTI trajectories, one world each"


def _default_poses_root() -> Path:
    """The KITTI ground truth of a checkout (``tests/data/kitti``): the package's own checkout,
    else the working directory's."""
    import kittiodom

    for base in (Path(kittiodom.__file__).resolve().parents[1], Path.cwd()):
        if (base / "tests" / "data" / "kitti" / "poses").is_dir():
            return base / "tests" / "data" / "kitti"
    return Path("tests/data/kitti")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, help="KITTI_ROOT to write (poses/, sequences/NN/); not needed with --list")
    parser.add_argument("--protocol", default="simkitti-v1",
                        help="simkitti-v1 (default), simkitti-full or simkitti-toy; see docs/simulate.md")
    parser.add_argument("--sequences", nargs="+", help="only these sequences (ids or ranges, default all)")
    parser.add_argument("--poses-root", type=Path, default=None,
                        help="KITTI_ROOT holding poses/NN.txt and sequences/NN/calib.txt "
                             "(default: the checkout's tests/data/kitti)")
    parser.add_argument("--validation-out", type=Path, default=None,
                        help="KITTI_ROOT of the protocol's validation piece, written with the whole protocol or when "
                             "--sequences includes its sequence (default: OUT-validation beside OUT)")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                        help="worker processes (default: min(2, CPUs))")
    parser.add_argument("--list", action="store_true", help="print the protocol's frames and exit")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from kittiodom.dataset import parse_sequences
    from kittiodom.errors import InputError
    from kittiodom.sim.protocol import protocol

    proto = protocol(args.protocol)
    if args.list:
        print(f"{proto.name}: {proto.description}")
        for seq, (a, b) in proto.frames.items():
            role = "train" if seq in proto.train else "test"
            print(f"  {seq}  frames {a}:{b}  ({b - a} scans, {role}, world seed {int(seq)})")
        if proto.validation is not None:
            seq, (a, b), seed = proto.validation
            print(f"  OUT-validation/{seq}  frames {a}:{b} of {seq}'s trajectory, world seed {seed}")
        print(f"  {proto.frame_count()} scans, {proto.azimuth_steps} columns a revolution")
        return 0
    if args.out is None:
        raise InputError("--out KITTI_ROOT is required (or --list to print the protocol)")
    seqs = parse_sequences(args.sequences) if args.sequences else None
    poses_root = args.poses_root or _default_poses_root()
    from kittiodom.sim import simulate

    configs = proto.configs(poses_root, seqs)
    val = proto.validation_config(poses_root)
    val_root = None
    if val is not None and (seqs is None or val.sequence_id in seqs):
        val_root = args.validation_out or args.out.with_name(args.out.name + "-validation")
        out, other = Path(args.out).resolve(), Path(val_root).resolve()
        if out == other or out in other.parents or other in out.parents:
            raise InputError(f"--validation-out {val_root} and --out {args.out} overlap: the validation sequence "
                             f"{val.sequence_id} is another world than the test one; give two separate folders")
    for config in configs:
        seq_dir = simulate(args.out, config, workers=args.workers, progress=not args.no_progress)
        print(f"wrote {seq_dir} ({config.frames[1] - config.frames[0]} scans, seed {config.seed})")
    if val_root is not None:
        seq_dir = simulate(val_root, val, workers=args.workers, progress=not args.no_progress)
        print(f"wrote {seq_dir} (validation, {val.frames[1] - val.frames[0]} scans, seed {val.seed})")
    written = {c.sequence_id for c in configs}
    train = [i for i in proto.train if i in written]
    test = [i for i in proto.test if i in written]
    print(f"{proto.name}: {args.out} ready (train {_ranges(train) or 'none'}, test {' '.join(test) or 'none'})")
    return 0


def _ranges(ids: list[str]) -> str:
    """``00-08`` for consecutive ids, else the ids: the form ``prepare --sequences`` takes."""
    nums = [int(i) for i in ids]
    if len(nums) > 2 and nums == list(range(nums[0], nums[-1] + 1)):
        return f"{ids[0]}-{ids[-1]}"
    return ",".join(ids)
