"""The HDL-64E sensor model: beam layout, ray directions, and what becomes of each return.

Directions are unit vectors in the velodyne frame (x forward, y left, z up). Points come out
ring by ring from the top beam down, each ring counter-clockwise from straight ahead, as in
KITTI's scan files.
"""

from __future__ import annotations

import numpy as np

from kittiodom.sim.config import SensorConfig

UPPER_BLOCK_DEG = (2.0, -8.33)
LOWER_BLOCK_DEG = (-8.83, -24.8)
BEAMS_PER_BLOCK = 32


def beam_elevations() -> np.ndarray:
    """Elevation angles (degrees, top first) of the 64 beams: two blocks of 32 lasers.

    The upper block spans +2.0°..−8.33° (about 1/3° apart), the lower block −8.83°..−24.8°
    (about 1/2° apart), the nominal HDL-64E S2 layout.
    """
    upper = np.linspace(*UPPER_BLOCK_DEG, BEAMS_PER_BLOCK)
    lower = np.linspace(*LOWER_BLOCK_DEG, BEAMS_PER_BLOCK)
    return np.concatenate([upper, lower])


def ray_directions(azimuth_steps: int) -> np.ndarray:
    """Unit ray directions (64 * azimuth_steps, 3) float64, ring-major, top ring first."""
    el = np.radians(beam_elevations())[:, None]
    az = (2.0 * np.pi / azimuth_steps) * np.arange(azimuth_steps)[None, :]
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.broadcast_to(np.sin(el), az.shape)], axis=-1)
    return d.reshape(-1, 3)


def reflectance(
    albedo: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator, noise_std: float
) -> np.ndarray:
    """Reflectance in [0, 1] from surface albedo and the cosine of the incidence angle.

    A Lambertian-like fall-off softened towards grazing angles (real remission does not vanish
    there), plus speckle noise.
    """
    cos_i = np.clip(np.abs(cos_incidence), 0.0, 1.0)
    value = albedo * (0.45 + 0.55 * cos_i)
    if noise_std > 0:
        value = value + rng.normal(0.0, noise_std, size=value.shape)
    return np.clip(value, 0.0, 1.0)


def keep_mask(ranges: np.ndarray, refl: np.ndarray, config: SensorConfig, rng: np.random.Generator) -> np.ndarray:
    """Which returns survive: random dropouts, and weak far returns lost by a 1/r² signal law.

    A return of reflectance 0.1 at ``weak_return_range`` is kept half of the time; brighter
    surfaces reach further.
    """
    n = len(ranges)
    keep = (ranges >= config.min_range) & (ranges <= config.max_range)
    if config.dropout > 0:
        keep &= rng.random(n) >= config.dropout
    if config.weak_return_range > 0:
        half = config.weak_return_range * np.sqrt(np.maximum(refl, 1e-3) / 0.1)
        p_keep = 1.0 / (1.0 + (ranges / half) ** 4)
        keep &= rng.random(n) < p_keep
    return keep
