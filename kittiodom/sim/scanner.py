"""Ray casting one scan through Open3D's ``RaycastingScene`` (Embree).

The static world is one scene built once; the moving vehicles at the scan's time form a small
second scene built per scan, and each ray keeps the nearer of the two hits.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from kittiodom.sim import classes as C
from kittiodom.sim.config import SensorConfig
from kittiodom.sim.mesh import Mesh
from kittiodom.sim.sensor import beam_gains, ego_occlusion, keep_mask, ray_directions, reflectance
from kittiodom.sim.world import GLASS_ALBEDO, World, window_mask

INVALID = o3d.t.geometry.RaycastingScene.INVALID_ID
VEHICLE_RADIUS = 3.0
"""Metres; half the diagonal of the largest vehicle footprint (4.8 x 1.9 m) is 2.6 m."""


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
        directions = ray_directions(sensor.azimuth_steps)
        visible = ~ego_occlusion(sensor.azimuth_steps, sensor)
        self.directions = directions[visible].astype(np.float32)
        self.columns = np.tile(np.arange(sensor.azimuth_steps), 64)[visible]
        """Azimuth column of each ray."""
        self.gain = np.repeat(beam_gains(), sensor.azimuth_steps)[visible].astype(np.float32)
        """Intensity gain of each ray's beam."""

    def cast(self, pose: np.ndarray, t: float) -> dict[str, np.ndarray]:
        """Cast every ray from sensor pose ``pose`` (4x4, velodyne → world) at time ``t`` (s).

        Returns, for the rays that hit within ``max_range``: ``ray`` (index into
        :attr:`directions`), ``range`` (m), ``label`` (uint32), ``albedo`` and ``cos`` (cosine of
        the incidence angle).
        """
        R, origin = pose[:3, :3], pose[:3, 3]
        d = self.directions
        rays = np.empty((len(d), 6), np.float32)
        rays[:, :3] = origin
        Rl = R.tolist()  # Python floats keep the float32 arithmetic in float32
        for i in range(3):  # R · d without BLAS, whose threads contend with the other workers
            np.multiply(d[:, 0], Rl[i][0], out=rays[:, 3 + i])
            rays[:, 3 + i] += d[:, 1] * Rl[i][1]
            rays[:, 3 + i] += d[:, 2] * Rl[i][2]
        hit = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.nthreads)
        rng_ = hit["t_hit"].numpy()
        prim = hit["primitive_ids"].numpy()
        normals = hit["primitive_normals"].numpy()
        mesh = self.world.static
        label_table, albedo_table = mesh.label, mesh.albedo
        dyn, centres = self.world.vehicles_at(t, origin, self.sensor.max_range + 10)
        if len(dyn):
            sub = self._rays_towards(centres, origin, R)
            hit2 = make_scene(dyn).cast_rays(o3d.core.Tensor(rays[sub]), nthreads=self.nthreads)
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
        facade = np.flatnonzero((label == C.BUILDING) & (p < len(mesh)))
        if len(facade):
            fr = ray[facade]
            hit_points = origin + np.take(rays, fr, axis=0)[:, 3:] * rng_[fr, None]
            glass = window_mask(hit_points, np.take(normals, fr, axis=0), self.base_z[p[facade]])
            albedo[facade[glass]] = GLASS_ALBEDO
        return {"ray": ray, "range": rng_[ray], "label": label, "albedo": albedo, "cos": cos}

    def _rays_towards(self, centres: np.ndarray, origin: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Indices of the rays whose azimuth column can meet a vehicle at ``centres`` (K, 3).

        A vehicle fits in a vertical cylinder of radius ``VEHICLE_RADIUS`` about its centre.
        """
        local = (centres - origin) @ R
        dist = np.hypot(local[:, 0], local[:, 1])
        centre = np.arctan2(local[:, 1], local[:, 0])
        half = np.arcsin(np.minimum(VEHICLE_RADIUS / dist, 1.0))
        steps = self.sensor.azimuth_steps
        col = 2 * np.pi / steps
        cols = np.zeros(steps, bool)
        for c, h in zip(centre, half, strict=True):
            k = np.arange(np.floor((c - h) / col), np.ceil((c + h) / col) + 1).astype(np.int64) % steps
            cols[k] = True
        return np.flatnonzero(cols[self.columns])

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
            r = r + np.float32(cfg.range_noise_std) * rng.standard_normal(len(r), dtype=np.float32)
        points = np.empty((len(r), 4), np.float32)
        np.multiply(np.take(self.directions, idx, axis=0), r[:, None], out=points[:, :3])
        points[:, 3] = refl
        return points, c["label"][keep]
