"""The HDL-64E sensor model: beam layout, ray directions, and what becomes of each return.

Directions are unit vectors in the velodyne frame (x forward, y left, z up). Points come out
ring by ring from the top beam down, each ring counter-clockwise from straight ahead, as in
KITTI's scan files.
"""

from __future__ import annotations

import functools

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


def beam_gains() -> np.ndarray:
    """Per-beam intensity gain (64,), mean 1: HDL-64E lasers differ in brightness, a few are dim.

    Fixed for the sensor (not drawn from the world seed), like a real unit's calibration.
    """
    rng = np.random.default_rng(64)
    gains = np.clip(rng.normal(1.0, 0.12, 64), 0.7, 1.3)
    gains[rng.choice(64, 4, replace=False)] = 0.45
    return gains / gains.mean()


def ray_directions(azimuth_steps: int) -> np.ndarray:
    """Unit ray directions (64 * azimuth_steps, 3) float64, ring-major, top ring first."""
    el = np.radians(beam_elevations())[:, None]
    az = (2.0 * np.pi / azimuth_steps) * np.arange(azimuth_steps)[None, :]
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.broadcast_to(np.sin(el), (el.size, az.size))], axis=-1)
    return d.reshape(-1, 3)


def ego_occlusion(azimuth_steps: int, config: SensorConfig) -> np.ndarray:
    """Rays (ring-major mask) blocked by the KITTI car itself, as the azimuth gaps of the lowest
    rings of real scans show: its roof behind the sensor (beams below ``occlusion_rear_deg``
    within ±30° of straight back, below ``occlusion_rear_wide_deg`` within ±60°) and the bonnet
    (below ``occlusion_front_deg`` within ±30° of straight ahead)."""
    el = beam_elevations()[:, None]
    az = np.degrees(2.0 * np.pi / azimuth_steps * np.arange(azimuth_steps))[None, :]
    az = np.abs((az + 180.0) % 360.0 - 180.0)
    rear = ((az > 150.0) & (el < config.occlusion_rear_deg)) | ((az > 120.0) & (el < config.occlusion_rear_wide_deg))
    front = (az < 30.0) & (el < config.occlusion_front_deg)
    return (rear | front).reshape(-1)


def reflectance(
    albedo: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator, noise_std: float,
    gain: np.ndarray | float = 1.0,
) -> np.ndarray:
    """Reflectance in [0, 1] from surface albedo, the cosine of the incidence angle and the beam gain.

    A Lambertian-like fall-off softened towards grazing angles (real remission does not vanish
    there), plus uniform speckle noise of standard deviation ``noise_std``.
    """
    value = np.abs(cos_incidence, dtype=np.float32)
    np.minimum(value, 1.0, out=value)
    value *= 0.37
    value += 0.56
    value *= albedo
    value *= gain
    if noise_std > 0:  # speckle: uniform with standard deviation noise_std (cheaper than Gaussian)
        speckle = rng.random(len(value), dtype=np.float32)
        speckle -= 0.5
        speckle *= np.float32(noise_std * 12**0.5)
        value += speckle
    np.clip(value, 0.0, 1.0, out=value)
    value *= 100.0
    np.floor(value, out=value)  # KITTI stores remission in steps of 0.01
    value /= 100.0
    return value


NORMAL_TABLE_SIZE = 1 << 21


@functools.cache
def _normal_table() -> np.ndarray:
    return np.random.default_rng(2012).standard_normal(NORMAL_TABLE_SIZE, dtype=np.float32)


def standard_normal(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` standard normal float32 values: a slice of a fixed table of 2²¹ draws at an offset drawn
    from ``rng`` (reproducible per scan, and ten times cheaper than drawing them afresh)."""
    table = _normal_table()
    if n > NORMAL_TABLE_SIZE:
        return rng.standard_normal(n, dtype=np.float32)
    start = int(rng.integers(0, NORMAL_TABLE_SIZE - n + 1))
    return table[start : start + n]


def keep_mask(ranges: np.ndarray, refl: np.ndarray, config: SensorConfig, rng: np.random.Generator) -> np.ndarray:
    """Which returns survive: random dropouts, and weak far returns lost by a 1/r² signal law.

    A return of reflectance 0.1 at ``weak_return_range`` is kept half of the time
    (``p = 1 / (1 + (r / r_half)⁴)``, ``r_half ∝ √reflectance``); brighter surfaces reach further.
    """
    keep = ranges >= config.min_range
    p = np.float32(1.0 - config.dropout)
    if config.weak_return_range > 0:  # in place on two buffers: p / (1 + ratio²), ratio = r² / (c · refl)
        scale = np.maximum(refl, 1e-3)
        scale *= np.float32(config.weak_return_range**2 / 0.1)
        ratio = ranges * ranges
        ratio /= scale
        ratio *= ratio
        ratio += 1.0
        p = np.divide(p, ratio, out=ratio)
    if config.dropout > 0 or config.weak_return_range > 0:
        keep &= rng.random(len(ranges), dtype=np.float32) < p
    return keep
