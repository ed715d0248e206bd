"""Configuration of the LiDAR simulator: sensor, world and run settings, with defaults.

Units are metres, seconds and degrees unless a name says otherwise. Frames follow
``docs/conventions.md``: the sensor works in the velodyne frame (x forward, y left, z up).
"""

from __future__ import annotations

import dataclasses
from dataclasses import field
from pathlib import Path

from kittiodom.config import configuration


@configuration
class SensorConfig:
    """A Velodyne HDL-64E as mounted on the KITTI car.

    The 64 beams follow the sensor's two blocks (upper ~+2°..−8.33°, lower ~−8.83..−24.8°,
    see :mod:`kittiodom.sim.sensor`); ``azimuth_steps`` columns a revolution (fewer for fast tests).
    The scan is taken at the frame's pose (motion-compensated, as KITTI's odometry scans).
    """

    azimuth_steps: int = 2000
    rate_hz: float = 10.0
    max_range: float = 120.0
    min_range: float = 2.0
    mount_height: float = 1.73
    range_noise_std: float = 0.02
    """Gaussian range noise (m); 0 gives exact points on the surfaces hit."""
    dropout: float = 0.01
    """Probability that a return is lost at random."""
    weak_return_range: float = 55.0
    """Range (m) at which a return of reflectance 0.1 is lost half of the time (1/r² law)."""
    reflectance_noise_std: float = 0.04
    occlusion_rear_deg: float = -16.0
    """Beams below this elevation see the car's own roof within ±30° of straight back (-90: off)."""
    occlusion_rear_wide_deg: float = -21.0
    """Beams below this elevation see the roof within ±60° of straight back."""
    occlusion_front_deg: float = -20.5
    """Beams below this elevation see the bonnet within ±30° of straight ahead."""


@configuration
class WorldConfig:
    """The procedural street built along the trajectory (all lengths in metres).

    Ranges ``(lo, hi)`` are drawn uniformly per street segment or object from the seed.
    """

    road_left: tuple[float, float] = (4.4, 6.5)
    """Road edge left of the ego path: opposing lane, then parking where wide enough."""
    road_right: tuple[float, float] = (3.2, 4.4)
    """Road edge right of the ego path: a parking strip."""
    sidewalk_width: tuple[float, float] = (1.5, 3.0)
    kerb_height: float = 0.13
    terrain_width: float = 42.0
    segment_length: tuple[float, float] = (60.0, 160.0)
    building_length: tuple[float, float] = (8.0, 30.0)
    building_gap: tuple[float, float] = (1.0, 12.0)
    building_gap_probability: float = 0.3
    building_setback: tuple[float, float] = (0.5, 5.0)
    building_depth: tuple[float, float] = (8.0, 16.0)
    building_height: tuple[float, float] = (5.0, 18.0)
    background_building_probability: float = 0.35
    parked_car_spacing: tuple[float, float] = (0.6, 6.0)
    parked_car_probability: float = 0.7
    tree_spacing: tuple[float, float] = (6.0, 15.0)
    pole_spacing: tuple[float, float] = (15.0, 40.0)
    hedge_probability: float = 0.9
    junction_spacing: tuple[float, float] = (70.0, 200.0)
    """Path length between side streets (on straight stretches; one or both sides)."""
    moving_vehicles_per_100m: float = 1.2
    moving_speed: tuple[float, float] = (6.0, 13.0)
    pedestrians_per_100m: float = 1.5
    walking_speed: tuple[float, float] = (0.8, 1.6)
    lane_offset: float = 3.2
    extension: float = 150.0
    """Straight road added before the first and after the last pose."""


@configuration
class SimConfig:
    """One simulated sequence.

    ``frames = (start, stop)`` selects trajectory frames ``start .. stop-1``; they are written as
    frames ``0 .. stop-start-1`` with poses relative to the first. Without ``trajectory`` the
    built-in procedural drive is used; with it, ``trajectory`` is a KITTI pose file (camera-0)
    and ``calib`` a ``calib.txt`` holding ``Tr`` (default :data:`kittiodom.calibration.DEFAULT_TR`).
    """

    sequence_id: str = "00"
    frames: tuple[int, int] = (0, 300)
    seed: int = 0
    trajectory: Path | None = None
    calib: Path | None = None
    sensor: SensorConfig = field(default_factory=SensorConfig)
    world: WorldConfig = field(default_factory=WorldConfig)

    def to_dict(self) -> dict:
        """JSON-ready form (paths as strings) recorded in the output manifest."""
        d = dataclasses.asdict(self)
        d["trajectory"] = str(Path(self.trajectory).resolve()) if self.trajectory is not None else None
        d["calib"] = str(Path(self.calib).resolve()) if self.calib is not None else None
        d["frames"] = list(self.frames)
        d["sensor"] = {k: list(v) if isinstance(v, tuple) else v for k, v in d["sensor"].items()}
        d["world"] = {k: list(v) if isinstance(v, tuple) else v for k, v in d["world"].items()}
        return d
