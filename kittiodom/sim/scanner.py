"""Ray casting one scan through Open3D's ``RaycastingScene`` (Embree).

The static world is one scene built once; the moving vehicles at the scan's time form a small
second scene built per scan, and each ray keeps the nearer of the two hits.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from kittiodom.sim.config import SensorConfig
from kittiodom.sim.mesh import Mesh
from kittiodom.sim.sensor import keep_mask, ray_directions, reflectance
from kittiodom.sim.world import World

INVALID = o3d.t.geometry.RaycastingScene.INVALID_ID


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
        self.directions = ray_directions(sensor.azimuth_steps)

    def cast(self, pose: np.ndarray, t: float) -> dict[str, np.ndarray]:
        """Cast every ray from sensor pose ``pose`` (4x4, velodyne → world) at time ``t`` (s).

        Returns per ray: ``range`` (m, inf for no hit), ``label`` (uint32), ``albedo``, ``cos``
        (cosine of the incidence angle).
        """
        R, origin = pose[:3, :3], pose[:3, 3]
        dirs = self.directions @ R.T
        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = dirs
        rays_t = o3d.core.Tensor(rays)
        hit = self.scene.cast_rays(rays_t, nthreads=self.nthreads)
        rng_ = hit["t_hit"].numpy()
        prim = hit["primitive_ids"].numpy()
        normals = hit["primitive_normals"].numpy()
        mesh = self.world.static
        ok = prim != INVALID
        pid = np.where(ok, prim, 0)
        label = np.where(ok, mesh.label[pid], 0).astype(np.uint32)
        albedo = np.where(ok, mesh.albedo[pid], 0).astype(np.float32)
        dyn = self.world.vehicles_at(t, origin, self.sensor.max_range + 10)
        if len(dyn):
            hit2 = make_scene(dyn).cast_rays(rays_t, nthreads=self.nthreads)
            t2 = hit2["t_hit"].numpy()
            closer = t2 < rng_
            if closer.any():
                p2 = hit2["primitive_ids"].numpy()[closer]
                rng_ = np.where(closer, t2, rng_)
                label[closer] = dyn.label[p2]
                albedo[closer] = dyn.albedo[p2]
                normals[closer] = hit2["primitive_normals"].numpy()[closer]
        cos = np.abs(np.einsum("ij,ij->i", normals, dirs))
        return {"range": rng_, "label": label, "albedo": albedo, "cos": cos}

    def scan(self, frame: int, pose: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """One scan: points (N, 4) float32 ``x y z reflectance`` in the velodyne frame, labels (N,) uint32.

        Noise, dropouts and reflectance speckle are drawn from ``(seed, frame)``, so a scan is the
        same whichever process makes it.
        """
        cfg = self.sensor
        rng = np.random.default_rng([self.seed, 11, int(frame)])
        c = self.cast(pose, t)
        finite = np.isfinite(c["range"])
        r = c["range"][finite]
        refl = reflectance(c["albedo"][finite], c["cos"][finite], rng, cfg.reflectance_noise_std)
        keep = keep_mask(r, refl, cfg, rng)
        r, refl = r[keep], refl[keep]
        if cfg.range_noise_std > 0:
            r = r + rng.normal(0.0, cfg.range_noise_std, size=r.shape)
        dirs = self.directions[finite][keep]
        points = np.empty((len(r), 4), np.float32)
        points[:, :3] = dirs * r[:, None]
        points[:, 3] = refl
        return points, c["label"][finite][keep]
