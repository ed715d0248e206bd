"""A KITTI-format LiDAR simulator: an HDL-64E in a procedural street world (Open3D ray casting).

>>> from kittiodom.sim import SimConfig, SensorConfig, simulate
>>> simulate("/tmp/sim", SimConfig(frames=(0, 20), sensor=SensorConfig(azimuth_steps=500)))

writes ``/tmp/sim/sequences/00/…`` and ``/tmp/sim/poses/00.txt`` in the KITTI odometry layout,
with SemanticKITTI labels (see :mod:`kittiodom.sim.classes`).
"""

from kittiodom.sim.classes import GROUND_CLASSES
from kittiodom.sim.config import SensorConfig, SimConfig, WorldConfig
from kittiodom.sim.drive import procedural_drive
from kittiodom.sim.writer import load_poses, prepare_world, simulate

__all__ = [
    "GROUND_CLASSES",
    "SensorConfig",
    "SimConfig",
    "WorldConfig",
    "load_poses",
    "prepare_world",
    "procedural_drive",
    "simulate",
]
