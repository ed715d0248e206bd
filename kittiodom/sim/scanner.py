"""Ray casting one scan through Open3D's ``RaycastingScene`` (Embree).

The static world is one scene built once; the moving objects (vehicles, pedestrians) at the scan's
time form a small second scene built per scan, cast only with the rays that can reach them, and
each ray keeps the nearer of the two hits.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from kittiodom.sim import classes as C
from kittiodom.sim.config import SensorConfig
from kittiodom.sim.mesh import Mesh
from kittiodom.sim.sensor import (
    beam_elevations,
    beam_gains,
    ego_occlusion,
    keep_mask,
    ray_directions,
    reflectance,
    standard_normal,
)
from kittiodom.sim.world import GLASS_ALBEDO, World, window_mask

INVALID = o3d.t.geometry.RaycastingScene.INVALID_ID
VEHICLE_RADIUS = 3.0
"""Metres; half the diagonal of the largest moving vehicle's footprint (4.8 x 1.9 m) is 2.6 m."""
VEHICLE_HEIGHT = 2.6
"""Metres above its foot point that a moving object may reach (cars up to 1.8 m, walkers 1.9 m)."""


def make_scene(mesh: Mesh) -> o3d.t.geometry.RaycastingScene:
    """A ray-casting scene holding ``mesh`` as one geometry (primitive ids index its triangles)."""
    scene = o3d.t.geometry.RaycastingScene()
    if len(mesh):
        scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(mesh.triangles, dtype=np.uint32)),
        )
    return scene


class Scanner:
    """Simulates HDL-64E scans in a :class:`World`; one per process (it holds the Embree scene)."""

    def __init__(self, world: World, sensor: SensorConfig, seed: int = 0, nthreads: int = 1):
        self.world = world
        self.sensor = sensor
        self.seed = seed
        self.nthreads = nthreads
        self.scene = make_scene(world.static)
        self.base_z = world.static.vertices[world.static.triangles, 2].min(axis=1) if len(world.static) else np.zeros(0)
        """Lowest vertex height of each static triangle (the foot of a façade)."""
        self.is_building = np.append(world.static.label == C.BUILDING, False)
        """Per static triangle (and one more for the moving objects): may carry windows."""
        directions = ray_directions(sensor.azimuth_steps)
        visible = ~ego_occlusion(sensor.azimuth_steps, sensor)
        self.directions = directions[visible].astype(np.float32)
        """Unit ray directions (N, 3) in the velodyne frame, ring-major."""
        self.components = np.ascontiguousarray(self.directions.T)
        """The same as three contiguous (N,) arrays."""
        self.flat = np.flatnonzero(visible)
        """Index of each ray in the full 64 x azimuth_steps grid (beam-major)."""
        self.elevations = beam_elevations()
        self.gain = np.repeat(beam_gains(), sensor.azimuth_steps)[visible].astype(np.float32)
        """Intensity gain of each ray's beam."""

    def cast(self, pose: np.ndarray, t: float) -> dict[str, np.ndarray]:
        """Cast every ray from sensor pose ``pose`` (4x4, velodyne → world) at time ``t`` (s).

        Returns, for the rays that hit within ``max_range``: ``ray`` (index into
        :attr:`directions`), ``range`` (m), ``label`` (uint32), ``albedo`` and ``cos`` (cosine of
        the incidence angle).
        """
        R, origin = pose[:3, :3], pose[:3, 3]
        dx, dy, dz = self.components
        world = np.empty((3, len(dx)), np.float32)
        Rl = R.tolist()  # Python floats keep the arithmetic in float32
        for i in range(3):  # R · d on contiguous components: no BLAS (its threads spin on busy machines)
            np.multiply(dx, Rl[i][0], out=world[i])
            world[i] += dy * Rl[i][1]
            world[i] += dz * Rl[i][2]
        rays = np.empty((len(dx), 6), np.float32)
        rays[:, :3] = origin.astype(np.float32)
        rays[:, 3:] = world.T
        hit = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        rng_ = hit["t_hit"].numpy()
        prim = hit["primitive_ids"].numpy()
        normals = hit["primitive_normals"].numpy()
        mesh = self.world.static
        label_table, albedo_table = mesh.label, mesh.albedo
        dyn, centres = self.world.vehicles_at(t, origin, self.sensor.max_range + 10)
        if len(dyn):
            sub = self._rays_towards(centres, origin, R)
            hit2 = make_scene(dyn).cast_rays(o3d.core.Tensor.from_numpy(rays[sub]), nthreads=self.nthreads)
            t2 = hit2["t_hit"].numpy()
            closer = t2 < rng_[sub]
            if closer.any():
                idx = sub[closer]
                rng_[idx] = t2[closer]
                prim[idx] = hit2["primitive_ids"].numpy()[closer] + len(mesh)
                normals[idx] = hit2["primitive_normals"].numpy()[closer]
                label_table = np.concatenate([label_table, dyn.label])
                albedo_table = np.concatenate([albedo_table, dyn.albedo])
        # cosines over all rays on strided views, cheaper than gathering (N, 3) rows first
        cos_all = normals[:, 0] * rays[:, 3]
        cos_all += normals[:, 1] * rays[:, 4]
        cos_all += normals[:, 2] * rays[:, 5]
        ray = np.flatnonzero(rng_ <= self.sensor.max_range)
        p = prim[ray]
        cos = np.abs(cos_all[ray])
        label, albedo = label_table[p], albedo_table[p]
        facade = np.flatnonzero(self.is_building[np.minimum(p, len(mesh))])
        if len(facade):
            fr = ray[facade]
            hit_points = origin + np.take(rays, fr, axis=0)[:, 3:] * rng_[fr, None]
            glass = window_mask(hit_points, np.take(normals, fr, axis=0), self.base_z[p[facade]])
            albedo[facade[glass]] = GLASS_ALBEDO
        return {"ray": ray, "range": rng_[ray], "label": label, "albedo": albedo, "cos": cos}

    def _rays_towards(self, centres: np.ndarray, origin: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Indices of the rays that can meet a moving object standing on the road at ``centres`` (K, 3).

        An object fits in a vertical cylinder of radius ``VEHICLE_RADIUS`` and height
        ``VEHICLE_HEIGHT`` about its foot point; only the beams and azimuth columns that reach
        that cylinder are cast.
        """
        local = (centres - origin) @ R
        dist = np.hypot(local[:, 0], local[:, 1])
        centre = np.arctan2(local[:, 1], local[:, 0])
        half = np.arcsin(np.minimum(VEHICLE_RADIUS / np.maximum(dist, 1e-6), 1.0))
        near = np.maximum(dist - VEHICLE_RADIUS, 0.3)
        low = np.degrees(np.arctan2(local[:, 2] - 0.3, near))
        high = np.degrees(np.arctan2(local[:, 2] + VEHICLE_HEIGHT, near))
        steps = self.sensor.azimuth_steps
        col = 2 * np.pi / steps
        grid = np.zeros((64, steps), bool)
        for c, h, lo, hi in zip(centre, half, low, high, strict=True):
            k = np.arange(np.floor((c - h) / col), np.ceil((c + h) / col) + 1).astype(np.int64) % steps
            beams = np.flatnonzero((self.elevations >= lo - 0.5) & (self.elevations <= hi + 0.5))
            grid[np.ix_(beams, k)] = True
        return np.flatnonzero(grid.ravel()[self.flat])

    def scan(self, frame: int, pose: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """One scan: points (N, 4) float32 ``x y z reflectance`` in the velodyne frame, labels (N,) uint32.

        Noise, dropouts and reflectance speckle are drawn from ``(seed, frame)``, so a scan is the
        same whichever process makes it.
        """
        cfg = self.sensor
        rng = np.random.default_rng([self.seed, 11, int(frame)])
        c = self.cast(pose, t)
        r = c["range"]
        refl = reflectance(c["albedo"], c["cos"], rng, cfg.reflectance_noise_std, self.gain[c["ray"]])
        keep = keep_mask(r, refl, cfg, rng)
        idx, r, refl = c["ray"][keep], r[keep], refl[keep]
        if cfg.range_noise_std > 0:
            r += np.float32(cfg.range_noise_std) * standard_normal(rng, len(r))
        points = np.empty((len(r), 4), np.float32)
        for i in range(3):
            np.multiply(self.components[i][idx], r, out=points[:, i])
        points[:, 3] = refl
        return points, c["label"][keep]
