"""Per-frame down-sampling of the paper (Section 3): crop, ground split, farthest point sampling.

A scan (velodyne frame, metres) is cropped to ``|x| ≤ crop`` and ``|y| ≤ crop`` (the paper's
camera x/z), split into ground and non-ground points with Patchwork++ (``pypatchworkpp``), and
each part is reduced by farthest point sampling (``fpsample.bucket_fps_kdline_sampling``, an exact
bucket-accelerated FPS, "QuickFPS"). The ``6k`` configuration samples the cropped cloud globally,
without the split.

When a part holds fewer points than asked, all of its points are taken (in FPS order) and the
list is repeated cyclically up to the asked size; ``SampledFrame.*_unique`` say how many distinct
points there are. A part with no point at all is filled from the other part (unique count 0).
Sampling is deterministic for a given ``seed`` (it picks the FPS start points).

Estimators can call :func:`sample_frame` on the fly; seeded with :func:`frame_seed`, as
``kittiodom prepare`` seeds it, they get exactly the points stored in the shards for that frame.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from kittiodom.config import configuration
from kittiodom.errors import InputError

PRESETS: dict[str, tuple[int, int, bool]] = {
    "8k4k": (8000, 4000, True),
    "4k2k": (4000, 2000, True),
    "6k": (6000, 0, False),
}
"""The paper's configurations: name → (non-ground count, ground count, split)."""

_COUNT = r"(\d+)(k?)"


def _count(number: str, kilo: str) -> int:
    return int(number) * (1000 if kilo else 1)


@configuration
class GroundConfig:
    """Patchwork++ settings that differ from its defaults (KITTI HDL-64E defaults otherwise)."""

    sensor_height: float = 1.723
    """Height of the LiDAR above the ground, metres (KITTI: 1.73 m)."""
    max_range: float = 80.0
    min_range: float = 2.7


@configuration
class SamplingConfig:
    """How a frame is down-sampled. Defaults are the paper's main ``8k4k`` configuration.

    With ``split`` False, ``nonground`` points are sampled from the whole cropped cloud (the
    ``6k`` ablation) and ``ground`` must be 0.
    """

    name: str = "8k4k"
    nonground: int = 8000
    ground: int = 4000
    split: bool = True
    crop: float = 50.0
    """Half-width of the square crop in metres: keep ``|x| ≤ crop`` and ``|y| ≤ crop``."""
    fps_height: int = 6
    """Height ``h`` of fpsample's bucket KD-tree (2**h buckets); lowered for small parts."""
    ground_params: GroundConfig = field(default_factory=GroundConfig)

    def __post_init__(self) -> None:
        if self.nonground < 1 or self.ground < 0 or (self.split and self.ground < 1):
            raise InputError(f"sampling {self.name!r}: counts must be positive")
        if not self.split and self.ground:
            raise InputError(f"sampling {self.name!r}: a configuration without split has no ground part")
        if self.crop <= 0 or self.fps_height < 1:
            raise InputError(f"sampling {self.name!r}: crop and fps_height must be positive")
        from kittiodom.validate import MAX_SAMPLED_POINTS, check_number

        if self.total > MAX_SAMPLED_POINTS:
            raise InputError(f"sampling {self.name!r}: at most {MAX_SAMPLED_POINTS} points a frame, "
                             f"not {self.total} (a KITTI scan holds about 120 000)")
        check_number("--crop", self.crop, 0.01, 1000.0)

    @classmethod
    def parse(cls, spec: str, **overrides) -> SamplingConfig:
        """A configuration from its name.

        ``8k4k``, ``4k2k``, ``6k`` (the paper's); ``N+M`` or ``NkMk`` for N non-ground + M ground
        points (e.g. ``2000+1000``, ``2k+1k``, ``2k1k``); ``N`` or ``Nk`` for N points sampled
        globally without the split (e.g. ``3000``, ``3k``).
        """
        text = str(spec).strip().lower()
        if text in PRESETS:
            ng, g, split = PRESETS[text]
        elif m := re.fullmatch(_COUNT, text):
            ng, g, split = _count(m.group(1), m.group(2)), 0, False
        elif (m := re.fullmatch(_COUNT + r"\+?" + _COUNT, text)) and ("+" in text or (m.group(2) and m.group(4))):
            ng, g, split = _count(m.group(1), m.group(2)), _count(m.group(3), m.group(4)), True
        else:
            raise InputError(f"unknown sampling {spec!r} (expected 8k4k, 4k2k, 6k, N+M or N)")
        return cls(name=text, nonground=ng, ground=g, split=split, **overrides)

    @property
    def total(self) -> int:
        return self.nonground + self.ground

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> SamplingConfig:
        """Inverse of :meth:`to_dict`; extra keys (e.g. those of a shards manifest) are ignored."""
        names = {f.name for f in dataclasses.fields(cls)}
        data = {k: v for k, v in data.items() if k in names}
        ground = {f.name for f in dataclasses.fields(GroundConfig)}
        data["ground_params"] = GroundConfig(**{k: v for k, v in (data.get("ground_params") or {}).items() if k in ground})
        return cls(**data)


@dataclass
class SampledFrame:
    """Sampled points of one frame (velodyne frame, metres, float32).

    ``nonground`` is (n, 3), ``ground`` (m, 3) — (0, 3) without the split. ``*_unique`` count the
    distinct points in each (less than the size when the part was too small and repeated).
    ``n_raw``/``n_cropped``/``n_ground`` describe the input: points read, kept by the crop, and
    classified as ground.
    """

    nonground: np.ndarray
    ground: np.ndarray
    nonground_unique: int
    ground_unique: int
    n_raw: int
    n_cropped: int
    n_ground: int
    ground_points: np.ndarray | None = None
    """All the cropped scan's ground points (K, 3), when :func:`sample_frames` was asked for them."""

    @property
    def repeated(self) -> bool:
        """True when a part had fewer points than asked and points were repeated."""
        return self.nonground_unique < len(self.nonground) or self.ground_unique < len(self.ground)

    @property
    def counts(self) -> np.ndarray:
        """``[n_raw, n_cropped, n_ground, nonground_unique, ground_unique]`` as int32."""
        return np.array(
            [self.n_raw, self.n_cropped, self.n_ground, self.nonground_unique, self.ground_unique], dtype=np.int32
        )


def crop(points: np.ndarray, half_width: float = 50.0) -> np.ndarray:
    """Points with ``|x| ≤ half_width`` and ``|y| ≤ half_width`` (velodyne frame, metres)."""
    return np.compress(_crop_mask(points, half_width), points, axis=0)


def _crop_mask(points: np.ndarray, half_width: float) -> np.ndarray:
    w = np.asarray(half_width, dtype=points.dtype) if points.dtype.kind == "f" else half_width
    keep = np.abs(points[:, 0]) <= w
    keep &= np.abs(points[:, 1]) <= w
    return keep


def _patchwork(config: GroundConfig, rnr: bool = True):
    """A fresh Patchwork++ estimator.

    Patchwork++ adapts its elevation and flatness thresholds from the frames it has seen; a new
    instance per frame (about 0.1 ms) makes each frame's split depend on that frame only, so the
    result does not depend on processing order, workers or resumption.
    """
    import pypatchworkpp

    params = pypatchworkpp.Parameters()
    params.verbose = False
    params.sensor_height = config.sensor_height
    params.max_range = config.max_range
    params.min_range = config.min_range
    params.enable_RNR = rnr
    with _quiet_stdout():
        return pypatchworkpp.patchworkpp(params)


@contextlib.contextmanager
def _quiet_stdout():
    """Silence file descriptor 1 (Patchwork++'s constructor prints a line to it on every call)."""
    try:
        if sys.stdout is not None:
            sys.stdout.flush()
        saved = os.dup(1)
    except (AttributeError, OSError, ValueError):
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def split_ground(points: np.ndarray, config: GroundConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(ground, nonground)`` of (N, 4) ``x y z reflectance`` points, by Patchwork++.

    Every point is in exactly one of the two (Patchwork++ classifies all of its input).
    """
    points = np.ascontiguousarray(points, dtype=np.float32)
    if len(points) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    estimator = _patchwork(config or GroundConfig())
    estimator.estimateGround(points)
    return estimator.getGroundIndices(), estimator.getNongroundIndices()


_RNR_MARGIN = 1e-4
"""Relative margin around Patchwork++'s RNR angle threshold inside which :func:`_reflection_noise` defers to it."""


def _reflection_noise(points: np.ndarray, keep: np.ndarray, config: GroundConfig) -> np.ndarray | None:
    """Mask of the (N, 4) float32 points that Patchwork++'s reflected noise removal (RNR) takes out, or None.

    RNR (on by default) makes a point non-ground noise when it lies more than 0.8 m below the
    ground (``z < -sensor_height - 0.8``), under the ``RNR_ver_angle_thr`` vertical angle (degrees)
    and with a reflectance under ``RNR_intensity_thr``; it leaves the point out of the plane fits and
    puts it first among the non-ground points, in input order. The same test is done here on the few
    low points only, instead of Patchwork++'s ``atan2`` of every point; the height and reflectance
    comparisons are Patchwork++'s exactly (float32 values against double thresholds). The mask is
    restricted to ``keep`` (the crop). None when a point's angle lies within a rounding margin of
    the threshold: the caller then lets Patchwork++ decide, so the split is always Patchwork++'s.
    """
    import pypatchworkpp

    defaults = pypatchworkpp.Parameters()
    z_thr = -float(config.sensor_height) - 0.8
    z = points[:, 2]
    low = np.flatnonzero((z < np.float32(z_thr + 0.01)) & keep)
    mask = np.zeros(len(points), dtype=bool)
    if not len(low):
        return mask
    x, y = points[low, 0], points[low, 1]
    r = np.sqrt(x * x + y * y).astype(np.float64)
    zl = z[low].astype(np.float64)
    angle = np.arctan2(zl, r) * 180.0 / np.pi
    candidate = (zl < z_thr) & (points[low, 3].astype(np.float64) < defaults.RNR_intensity_thr)
    thr = defaults.RNR_ver_angle_thr
    if np.any(candidate & (np.abs(angle - thr) <= _RNR_MARGIN * max(1.0, abs(thr)))):
        return None
    mask[low[candidate & (angle < thr)]] = True
    return mask


def _split_points(
    points: np.ndarray, config: GroundConfig, noise: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(ground, nonground)`` xyz (K, 3) float32 C-ordered, in the order of :func:`split_ground`'s indices.

    Patchwork++ hands back its own copies of the input coordinates (float32, bit-identical);
    taking them is cheaper than indexing the input. With ``noise`` (the xyz of the RNR noise
    points, already removed from ``points``) Patchwork++ runs without its RNR step and the noise
    points are put first among the non-ground points, as RNR does.
    """
    points = np.ascontiguousarray(points, dtype=np.float32)
    estimator = _patchwork(config, rnr=noise is None)
    estimator.estimateGround(points)
    ground = np.ascontiguousarray(estimator.getGround(), dtype=np.float32).reshape(-1, 3)
    nonground = np.asarray(estimator.getNonground(), dtype=np.float32).reshape(-1, 3)
    if noise is None or not len(noise):
        return ground, np.ascontiguousarray(nonground)
    both = np.empty((len(noise) + len(nonground), 3), np.float32)
    both[: len(noise)] = noise
    both[len(noise):] = nonground
    return ground, both


def ground_mask(points: np.ndarray, config: GroundConfig | None = None) -> np.ndarray:
    """Boolean mask of the ground points of (N, 4) ``x y z reflectance`` points, by Patchwork++."""
    mask = np.zeros(len(points), dtype=bool)
    mask[split_ground(points, config)[0]] = True
    return mask


def fps_indices(points: np.ndarray, n: int, start: int, height: int = 6) -> np.ndarray:
    """Indices of ``n`` farthest-point samples of (N, 3) points, starting at index ``start``.

    Exact FPS (``fpsample.bucket_fps_kdline_sampling``). With ``N < n`` every point is taken
    in FPS order and the order is repeated cyclically up to ``n`` indices.
    """
    import fpsample

    count = len(points)
    if count == 0:
        raise ValueError("cannot sample an empty point set")
    k = min(n, count)
    if k == count and count <= 2:
        order = np.arange(count, dtype=np.int64)
    else:
        h = max(1, min(height, int(np.log2(count)) - 1 if count >= 4 else 1))
        order = fpsample.bucket_fps_kdline_sampling(points, k, h, start_idx=int(start) % count).astype(np.int64)
    if k < n:
        order = np.resize(order, n)
    return order


def frame_seed(seed: int, frame: int) -> list[int]:
    """The sampling seed of frame ``frame``: ``[seed, frame]``, used by ``prepare`` and the estimators.

    The sequence id is deliberately not part of it (an estimator only sees frame indices), so the
    same frame index of two sequences starts FPS from the same random draw, which is harmless.
    """
    return [int(seed), int(frame)]


def _sample_part(points: np.ndarray, n: int, rng: np.random.Generator, height: int) -> tuple[np.ndarray, int]:
    start = int(rng.integers(0, max(len(points), 1)))
    idx = fps_indices(points, n, start, height)
    return points[idx], min(n, len(points))


def sample_frame(
    points: np.ndarray, config: SamplingConfig | None = None, seed: int | list[int] | np.random.SeedSequence = 0
) -> SampledFrame:
    """Crop, split and FPS-sample one scan: (N, 4) float32 ``x y z r`` (velodyne) → :class:`SampledFrame`.

    ``seed`` (an int, a list of ints such as :func:`frame_seed`'s ``[seed, frame]``, or a
    SeedSequence) fixes the FPS start points, so the result is reproducible.
    """
    return sample_frames(points, config, [seed])[0]


def sample_frames(
    points: np.ndarray, config: SamplingConfig | None = None,
    seeds: Sequence[int | list[int] | np.random.SeedSequence] = (0,), keep_ground: bool = False,
) -> list[SampledFrame]:
    """:func:`sample_frame` of one scan for each of ``seeds``, cropping and splitting it once.

    Element ``k`` equals ``sample_frame(points, config, seeds[k])``: only the FPS start points
    differ between the samples. ``seeds`` is a list of seeds, so one :func:`frame_seed` seed is
    ``[frame_seed(seed, frame)]``, not ``frame_seed(seed, frame)`` (two samplings).
    With ``keep_ground`` each frame's ``ground_points`` holds every ground point of the cropped
    scan (split by Patchwork++ for this purpose when ``config`` has no split).
    """
    config = config or SamplingConfig()
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, 4), got {points.shape}")
    rngs = [np.random.default_rng(seed) for seed in seeds]
    keep = _crop_mask(points, config.crop)
    n_cropped = int(np.count_nonzero(keep))
    if n_cropped == 0:
        raise InputError(f"no point inside the ±{config.crop:g} m crop")
    noise = None
    if config.split and points.dtype == np.float32 and points.shape[1] >= 4:
        noise = _reflection_noise(points, keep, config.ground_params)
    if noise is not None and noise.any():
        noise_xyz = np.ascontiguousarray(points[noise, :3])
        cropped = np.compress(keep & ~noise, points, axis=0)
    else:
        noise_xyz = None if noise is None else np.zeros((0, 3), np.float32)
        cropped = np.compress(keep, points, axis=0)
    if points.shape[1] < 4:
        cropped = np.concatenate([cropped[:, :3], np.zeros((len(cropped), 1), cropped.dtype)], axis=1)
    if not config.split:
        xyz = np.ascontiguousarray(cropped[:, :3], dtype=np.float32)
        frames = []
        for rng in rngs:
            ng, ng_unique = _sample_part(xyz, config.nonground, rng, config.fps_height)
            frames.append(SampledFrame(ng, np.zeros((0, 3), np.float32), ng_unique, 0, len(points), n_cropped, 0))
        if keep_ground:
            ground = _split_points(cropped, config.ground_params)[0] if len(cropped) else np.zeros((0, 3), np.float32)
            for f in frames:
                f.ground_points = ground
        return frames
    if len(cropped):
        ground, nonground = _split_points(cropped, config.ground_params, noise_xyz)
    else:
        ground, nonground = np.zeros((0, 3), np.float32), noise_xyz
    frames = []
    for rng in rngs:
        parts = []
        for part, n, other in ((nonground, config.nonground, ground), (ground, config.ground, nonground)):
            if len(part):
                parts.append(_sample_part(part, n, rng, config.fps_height))
            else:
                filled, _ = _sample_part(other, n, rng, config.fps_height)
                parts.append((filled, 0))
        (ng, ng_unique), (g, g_unique) = parts
        frames.append(SampledFrame(ng, g, ng_unique, g_unique, len(points), n_cropped, len(ground),
                                   ground if keep_ground else None))
    return frames
