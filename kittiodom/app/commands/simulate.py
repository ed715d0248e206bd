"""``kittiodom simulate``: write a simulated KITTI odometry sequence (HDL-64E in a procedural street)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

HELP = "simulate a KITTI-format LiDAR sequence (scans, labels, poses, calib, times)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="output root (gets sequences/NN and poses/NN.txt)")
    parser.add_argument("--sequence-id", default="00", help="two-digit id of the written sequence (default 00)")
    parser.add_argument("--frames", default="0:300", metavar="START:STOP",
                        help="trajectory frames to simulate, written as frames 0.. (default 0:300)")
    parser.add_argument("--trajectory", type=Path, help="KITTI pose file (camera-0) to drive along; "
                        "default: the built-in procedural drive")
    parser.add_argument("--calib", type=Path, help="calib.txt holding Tr for --trajectory (default: KITTI 00-02 Tr)")
    parser.add_argument("--seed", type=int, default=0, help="world and noise seed (default 0)")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                        help="worker processes (default: min(2, CPUs))")
    from kittiodom.executor import SCHEDULER_HELP

    parser.add_argument("--scheduler", metavar="ADDRESS|local:N", help=SCHEDULER_HELP)
    parser.add_argument("--azimuth-steps", type=int, default=None, help="columns per revolution (default 2000)")
    parser.add_argument("--no-noise", action="store_true", help="exact ranges: no range noise, no dropouts")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.epilog = ("Reproducibility: the same options give bit-identical files, whatever --workers "
                     "(simulation.json differs only in its provenance: time and command line); an interrupted "
                     "run resumes and ends with the same files.")


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from kittiodom.errors import InputError
    from kittiodom.parsing import parse_frame_range
    from kittiodom.sim import SensorConfig, SimConfig, simulate

    if args.calib is not None and args.trajectory is None:
        raise InputError("--calib needs --trajectory (the procedural drive has no calibration file)", args.calib)
    frames = parse_frame_range(args.frames, "--frames")
    sensor = SensorConfig()
    if args.azimuth_steps is not None:
        if args.azimuth_steps < 16:
            raise InputError(f"--azimuth-steps must be at least 16, not {args.azimuth_steps}")
        sensor = dataclasses.replace(sensor, azimuth_steps=args.azimuth_steps)
    if args.no_noise:
        sensor = dataclasses.replace(sensor, range_noise_std=0.0, dropout=0.0, weak_return_range=0.0)
    config = SimConfig(sequence_id=args.sequence_id, frames=frames, seed=args.seed,
                       trajectory=args.trajectory, calib=args.calib, sensor=sensor)
    seq_dir = simulate(args.out, config, workers=args.workers, progress=not args.no_progress,
                       scheduler=args.scheduler)
    print(f"wrote {seq_dir} ({config.frames[1] - config.frames[0]} scans)")
    return 0
