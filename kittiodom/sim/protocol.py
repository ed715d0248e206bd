"""SimKITTI: the paper's protocol (train on 00–08, test on 09 and 10) on simulated scans.

Each sequence NN of a SimKITTI root is the simulator driven along the *real* KITTI ground-truth
trajectory NN with its real calibration, in a procedural world of its own (seed ``int(NN)``), so
motion statistics, rebalancing and the train/test split are those of KITTI while the test
worlds are never seen in training. A :class:`Protocol` names the frames of each sequence and
the sensor resolution; the definitions below are versioned so that a figure can cite one.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from kittiodom.errors import InputError
from kittiodom.sim.config import SensorConfig, SimConfig

KITTI_FRAMES = {"00": 4541, "01": 1101, "02": 4661, "03": 801, "04": 271, "05": 2761, "06": 1101,
                "07": 1101, "08": 4071, "09": 1591, "10": 1201}
"""Frames of the KITTI odometry sequences with ground truth."""

TRAIN = ("00", "01", "02", "03", "04", "05", "06", "07", "08")
TEST = ("09", "10")


@dataclass(frozen=True)
class Protocol:
    """A SimKITTI definition: which frames of which real trajectory, at which azimuth resolution."""

    name: str
    frames: dict[str, tuple[int, int]]
    """``{sequence: (start, stop)}`` of the real trajectory; written as frames ``0 … stop−start−1``."""
    azimuth_steps: int = 1000
    train: tuple[str, ...] = TRAIN
    test: tuple[str, ...] = TEST
    description: str = ""
    sensor: SensorConfig = field(default_factory=SensorConfig)
    validation: tuple[str, tuple[int, int], int] | None = None
    """``(sequence, (start, stop), seed)``: a held-out piece of a training trajectory in a world of
    its own, written as a separate KITTI root (``ROOT-validation``) for model selection."""
    def configs(self, poses_root: Path, sequences: list[str] | None = None) -> list[SimConfig]:
        """One :class:`SimConfig` per sequence (all of the protocol's by default, else ``sequences``),
        in the protocol's order; sequence NN follows the real trajectory NN in a world of seed ``int(NN)``."""
        seqs = list(self.frames) if sequences is None else sequences
        for seq in seqs:
            if seq not in self.frames:
                raise InputError(f"sequence {seq} is not part of {self.name} (it has {', '.join(self.frames)})")
        sensor = dataclasses.replace(self.sensor, azimuth_steps=self.azimuth_steps)
        out = []
        for seq, frames in self.frames.items():
            if seq not in seqs:
                continue
            poses = poses_root / "poses" / f"{seq}.txt"
            calib = poses_root / "sequences" / seq / "calib.txt"
            for path in (poses, calib):
                if not path.is_file():
                    raise InputError(f"{self.name} needs the KITTI ground truth and calibration of sequence {seq}; "
                                     "not found (give --poses-root KITTI_ROOT)", path)
            out.append(SimConfig(sequence_id=seq, frames=frames, seed=int(seq), trajectory=poses, calib=calib,
                                 sensor=sensor))
        return out

    def validation_config(self, poses_root: Path) -> SimConfig | None:
        """The :class:`SimConfig` of the validation piece (``None`` without one)."""
        if self.validation is None:
            return None
        seq, frames, seed = self.validation
        base = dataclasses.replace(self, frames={seq: frames}).configs(poses_root, [seq])[0]
        return dataclasses.replace(base, seed=seed)

    def frame_count(self) -> int:
        return sum(b - a for a, b in self.frames.values())


def _pieces(train_frames: int) -> dict[str, tuple[int, int]]:
    out = {s: (0, min(train_frames, KITTI_FRAMES[s])) for s in TRAIN}
    out.update({s: (0, KITTI_FRAMES[s]) for s in TEST})
    return out


PROTOCOLS: dict[str, Protocol] = {
    "simkitti-v1": Protocol(
        "simkitti-v1", _pieces(800), azimuth_steps=1000, validation=("08", (3000, 3300), 108),
        description="the first 800 frames of 00-08 (04 has 271), 09 and 10 whole; HDL-64E at 1000 columns; "
                    "validation: 08 frames 3000:3300 in a world of its own (seed 108)"),
    "simkitti-full": Protocol(
        "simkitti-full", _pieces(10**6), azimuth_steps=2000,
        description="every frame of 00-10 at the sensor's full 2000 columns (validate on a held-out sequence)"),
    "simkitti-toy": Protocol(
        "simkitti-toy", {**{s: (0, 12) for s in TRAIN}, "09": (0, 30), "10": (0, 30)}, azimuth_steps=250,
        validation=("08", (3000, 3012), 108),
        description="12 frames of each training sequence, 30 of 09 and 10, 250 columns: tests and CI"),
}


def protocol(name: str) -> Protocol:
    """The protocol called ``name``; an :class:`InputError` listing the known ones otherwise."""
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise InputError(f"unknown SimKITTI protocol {name!r}; choose one of {', '.join(PROTOCOLS)}") from None
