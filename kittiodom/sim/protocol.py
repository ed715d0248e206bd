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

FIRST_PIECE_ID = 11
"""The first sequence id of the pieces of a protocol with ``world_frames`` (after 00-10)."""
PIECE_SEED = 1000
"""Piece ``k`` of trajectory ``NN`` is simulated with world seed ``PIECE_SEED + 100·NN + k``."""

TRAIN = ("00", "01", "02", "03", "04", "05", "06", "07", "08")
TEST = ("09", "10")


@dataclass(frozen=True)
class Piece:
    """One written sequence: ``id``, the real ``trajectory`` it follows, its ``frames`` of that
    trajectory (start, stop) and its world ``seed``."""

    id: str
    trajectory: str
    frames: tuple[int, int]
    seed: int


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
    world_frames: int | None = None
    """With a value, each training trajectory changes world every ``world_frames`` frames: every
    piece is simulated in a world of its own and written as a sequence of its own (ids from
    :data:`FIRST_PIECE_ID` up, see :meth:`pieces`), so that training sees more distinct worlds for
    the same frames. Test sequences are never cut."""

    def pieces(self) -> list[Piece]:
        """What the protocol writes: one :class:`Piece` per written sequence, in id order for the
        pieces of cut training trajectories, the other sequences under their own id."""
        out: list[Piece] = []
        next_id = FIRST_PIECE_ID
        for seq, (a, b) in self.frames.items():
            if self.world_frames is None or seq not in self.train:
                out.append(Piece(seq, seq, (a, b), int(seq)))
                continue
            starts = list(range(a, b, self.world_frames))
            if len(starts) > 1 and b - starts[-1] < self.world_frames // 5:
                starts.pop()  # a short tail joins the piece before it
            for k, start in enumerate(starts):
                stop = starts[k + 1] if k + 1 < len(starts) else b
                out.append(Piece(f"{next_id:02d}", seq, (start, stop), PIECE_SEED + 100 * int(seq) + k))
                next_id += 1
        if next_id > 100:
            raise InputError(f"{self.name} cuts its training trajectories into {next_id - FIRST_PIECE_ID} pieces; "
                             f"at most {100 - FIRST_PIECE_ID} fit the two-digit sequence ids")
        return out

    def train_ids(self) -> list[str]:
        """The written sequence ids of the training data (the pieces' with :attr:`world_frames`)."""
        return [p.id for p in self.pieces() if p.trajectory in self.train]

    def configs(self, poses_root: Path, sequences: list[str] | None = None) -> list[SimConfig]:
        """One :class:`SimConfig` per written sequence (all of the protocol's by default;
        ``sequences`` names trajectories, and selects every piece of a cut one)."""
        seqs = list(self.frames) if sequences is None else sequences
        for seq in seqs:
            if seq not in self.frames:
                raise InputError(f"sequence {seq} is not part of {self.name} (it has {', '.join(self.frames)})")
        sensor = dataclasses.replace(self.sensor, azimuth_steps=self.azimuth_steps)
        out = []
        for piece in self.pieces():
            if piece.trajectory not in seqs:
                continue
            seq = piece.trajectory
            poses = poses_root / "poses" / f"{seq}.txt"
            calib = poses_root / "sequences" / seq / "calib.txt"
            for path in (poses, calib):
                if not path.is_file():
                    raise InputError(f"{self.name} needs the KITTI ground truth and calibration of sequence {seq}; "
                                     "not found (give --poses-root KITTI_ROOT)", path)
            out.append(SimConfig(sequence_id=piece.id, frames=piece.frames, seed=piece.seed, trajectory=poses,
                                 calib=calib, sensor=sensor))
        return out

    def validation_config(self, poses_root: Path) -> SimConfig | None:
        """The :class:`SimConfig` of the validation piece (``None`` without one)."""
        if self.validation is None:
            return None
        seq, frames, seed = self.validation
        base = dataclasses.replace(self, frames={seq: frames}, world_frames=None).configs(poses_root, [seq])[0]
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
    "simkitti-v1-mw": Protocol(
        "simkitti-v1-mw", _pieces(800), azimuth_steps=1000, validation=("08", (3000, 3300), 108), world_frames=100,
        description="simkitti-v1's frames, but each training trajectory changes world every 100 frames "
                    "(67 training sequences 11-77, one world each); 09, 10 and the validation piece as in simkitti-v1"),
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
