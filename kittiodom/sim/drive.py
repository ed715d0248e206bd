"""A built-in procedural drive: straight runs, left and right turns, a stop, speed changes.

The vehicle follows a list of segments with a simple speed controller (accelerations below
1.5 m/s², braking below 2.5 m/s², anticipating slower segments), over gentle hills. Poses are
velodyne poses ``Q_i`` (velodyne-i → velodyne-0), sampled at the scan rate, with ``Q_0 = I``.
"""

from __future__ import annotations

import numpy as np

from kittiodom.transforms import from_rt

ACCEL = 1.5
BRAKE = 2.5
HILL_AMPLITUDE = 2.5
HILL_WAVELENGTH = 450.0

# (kind, value, radius or 0, speed m/s): straight → length m; turn → signed angle deg (left > 0);
# stop → seconds standing still.
BASE_PLAN: list[tuple[str, float, float, float]] = [
    ("straight", 90.0, 0.0, 9.0),
    ("turn", 90.0, 14.0, 5.0),
    ("straight", 110.0, 0.0, 12.0),
    ("stop", 3.0, 0.0, 0.0),
    ("straight", 70.0, 0.0, 8.0),
    ("turn", -90.0, 12.0, 5.0),
    ("straight", 160.0, 0.0, 14.0),
    ("turn", 25.0, 70.0, 10.0),
    ("turn", -25.0, 70.0, 10.0),
    ("straight", 60.0, 0.0, 7.0),
    ("turn", -60.0, 20.0, 6.0),
    ("straight", 120.0, 0.0, 11.0),
]


def _random_segment(rng: np.random.Generator) -> list[tuple[str, float, float, float]]:
    kind = rng.choice(["straight", "turn", "turn", "stop"], p=[0.5, 0.2, 0.2, 0.1])
    if kind == "straight":
        return [("straight", float(rng.uniform(40, 180)), 0.0, float(rng.uniform(6, 14)))]
    if kind == "turn":
        angle = float(rng.choice([-90, -60, -30, 30, 60, 90]))
        radius = float(rng.uniform(12, 30)) if abs(angle) >= 60 else float(rng.uniform(30, 80))
        return [("turn", angle, radius, min(4.0 + radius / 6.0, 10.0)), ("straight", 30.0, 0.0, 8.0)]
    return [("stop", float(rng.uniform(1.5, 4.0)), 0.0, 0.0), ("straight", 40.0, 0.0, 8.0)]


def procedural_drive(frames: int, seed: int = 0, rate_hz: float = 10.0) -> np.ndarray:
    """Velodyne poses (frames, 4, 4) of the procedural drive; ``Q_0 = I``.

    The first ~70 s follow :data:`BASE_PLAN` (both turn directions, a stop, 0–14 m/s); longer
    drives continue with segments drawn from ``seed``.
    """
    rng = np.random.default_rng([seed, 7])
    plan = list(BASE_PLAN)
    dt = 0.01
    sub = max(1, round(1.0 / (rate_hz * dt)))
    dt = 1.0 / (rate_hz * sub)
    x = y = yaw = s = v = 0.0
    out: list[tuple[float, float, float, float]] = [(x, y, yaw, s)]
    seg, progress, stood = 0, 0.0, 0.0
    step = 0
    while len(out) < frames:
        while seg >= len(plan) - 1:
            plan.extend(_random_segment(rng))
        kind, value, radius, speed = plan[seg]
        if kind == "stop":
            target, remaining = 0.0, 0.0
        else:
            length = value if kind == "straight" else np.radians(abs(value)) * radius
            remaining = length - progress
            target = speed
        nxt = plan[seg + 1]
        v_next = 0.0 if nxt[0] == "stop" else nxt[3]
        target = min(target, np.sqrt(max(v_next, 0.0) ** 2 + 2 * BRAKE * max(remaining, 0.0)))
        v = min(v + ACCEL * dt, target) if v < target else max(v - BRAKE * dt, target)
        ds = v * dt
        if kind == "turn":
            yaw += np.sign(value) * ds / radius
        x += ds * np.cos(yaw)
        y += ds * np.sin(yaw)
        s += ds
        progress += ds
        if kind == "stop":
            if v <= 1e-9:
                stood += dt
            if stood >= value:
                seg, progress, stood = seg + 1, 0.0, 0.0
        elif progress >= length:
            seg, progress = seg + 1, 0.0
        step += 1
        if step % sub == 0:
            out.append((x, y, yaw, s))
    arr = np.array(out[:frames])
    return poses_from_path(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3])


def hill_height(s: np.ndarray) -> np.ndarray:
    """Sensor height change (m) along the path length ``s``: slow hills, grade below 4%."""
    return HILL_AMPLITUDE * (1.0 - np.cos(2 * np.pi * s / HILL_WAVELENGTH))


def poses_from_path(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Poses from planar positions, headings (rad) and path lengths, pitched along the hills."""
    z = hill_height(s)
    grade = HILL_AMPLITUDE * (2 * np.pi / HILL_WAVELENGTH) * np.sin(2 * np.pi * s / HILL_WAVELENGTH)
    pitch = np.arctan(grade)
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    # R = Rz(yaw) · Ry(−pitch): nose up on an up-hill grade.
    R = np.zeros((len(x), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 0, 2] = cy * cp, -sy, -cy * sp
    R[:, 1, 0], R[:, 1, 1], R[:, 1, 2] = sy * cp, cy, -sy * sp
    R[:, 2, 0], R[:, 2, 1], R[:, 2, 2] = sp, 0.0, cp
    Q = from_rt(R, np.stack([x, y, z], axis=1))
    return np.linalg.inv(Q[0]) @ Q
