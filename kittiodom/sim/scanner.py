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
MARGIN_DEG = 0.5
"""Degrees of elevation added on either side of a moving object's bounds when choosing its rays."""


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
        self.tables = _tables(world.static.label, world.static.albedo, world.static.label == C.BUILDING)
        """Label, albedo and may-carry-windows per static triangle, and one more entry for a ray that misses."""
        directions = ray_directions(sensor.azimuth_steps)
        visible = ~ego_occlusion(sensor.azimuth_steps, sensor)
        self.directions = directions[visible].astype(np.float32)
        """Unit ray directions (N, 3) in the velodyne frame, ring-major."""
        self.components = np.ascontiguousarray(self.directions.T)
        """The same as three contiguous (N,) arrays."""
        self.directions4 = np.pad(self.directions, ((0, 0), (0, 1)))
        """The same as (N, 4) rows ``x y z 0``: 16-byte rows gather fast into a scan's points."""
        self.cell_ray = np.full(visible.size, len(self.directions), np.intp)
        self.cell_ray[visible] = np.arange(len(self.directions))
        self.cell_ray = self.cell_ray.reshape(64, sensor.azimuth_steps)
        """Ray index (into :attr:`directions`) of each beam and azimuth column; N where occluded."""
        self.elevations = beam_elevations()
        self.gain = np.repeat(beam_gains(), sensor.azimuth_steps)[visible].astype(np.float32)
        """Intensity gain of each ray's beam."""
        n = len(self.directions)
        self._rays = np.empty((n, 6), np.float32)
        """Ray buffer (origin, world direction) reused by every scan (fresh large arrays cost page faults)."""
        self._columns = np.empty((6, n), np.float32)
        """The same as six contiguous rows."""
        self._tmp = np.empty(n, np.float32)
        self._cos = np.empty(n, np.float32)

    def cast(self, pose: np.ndarray, t: float) -> dict[str, np.ndarray]:
        """Cast every ray from sensor pose ``pose`` (4x4, velodyne → world) at time ``t`` (s).

        Returns per ray (N,), in the order of :attr:`directions`: ``hit`` (a hit within
        ``max_range``), ``range`` (m, inf for a miss), ``prim`` (index into ``label_table``; its
        last entry for a miss), ``label_table`` (uint32), ``albedo`` and ``cos`` (absolute cosine
        of the incidence angle); only the entries of hits are meaningful.
        """
        R, origin = pose[:3, :3], pose[:3, 3]
        dx, dy, dz = self.components
        rays, columns, tmp = self._rays, self._columns, self._tmp
        Rl = R.tolist()  # Python floats keep the arithmetic in float32
        for i in range(3):  # R · d on contiguous components: no BLAS (its threads spin on busy machines)
            col = columns[3 + i]
            np.multiply(dx, Rl[i][0], out=col)
            col += np.multiply(dy, Rl[i][1], out=tmp)
            col += np.multiply(dz, Rl[i][2], out=tmp)
        columns[:3] = origin.astype(np.float32)[:, None]
        rays[:] = columns.T  # one interleaving copy, cheaper than writing strided columns
        hit = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        rng_ = hit["t_hit"].numpy()
        prim = hit["primitive_ids"].numpy()
        normals = hit["primitive_normals"].numpy()
        label_table, albedo_table, is_building = self.tables
        n_static = len(self.world.static)
        dyn, _ = self.world.vehicles_at(t, origin, self.sensor.max_range + 10)
        if len(dyn):
            sub = self._rays_towards(dyn, origin, R)
            hit2 = make_scene(dyn).cast_rays(o3d.core.Tensor.from_numpy(rays[sub]), nthreads=self.nthreads)
            t2 = hit2["t_hit"].numpy()
            closer = t2 < rng_[sub]
            if closer.any():
                idx = sub[closer]
                rng_[idx] = t2[closer]
                prim[idx] = hit2["primitive_ids"].numpy()[closer] + n_static
                normals[idx] = hit2["primitive_normals"].numpy()[closer]
                label_table, albedo_table, is_building = _tables(
                    np.concatenate([label_table[:-1], dyn.label]), np.concatenate([albedo_table[:-1], dyn.albedo]),
                    np.concatenate([is_building[:-1], np.zeros(len(dyn), bool)]))
        # cosines over all rays (nearly all hit), cheaper than gathering (N, 3) rows first
        cos = np.multiply(normals[:, 0], columns[3], out=self._cos)
        cos += np.multiply(normals[:, 1], columns[4], out=tmp)
        cos += np.multiply(normals[:, 2], columns[5], out=tmp)
        np.abs(cos, out=cos)
        p = np.minimum(prim, np.intp(len(label_table) - 1))  # a miss (INVALID_ID) → the extra entry
        albedo = albedo_table[p]
        facade = np.flatnonzero(is_building[p])
        if len(facade):
            hit_points = columns[3:, facade]  # (3, K): contiguous gathers, and contiguous x, y, z rows below
            hit_points *= rng_[facade]
            glass = window_mask((hit_points + origin[:, None]).T, np.take(normals, facade, axis=0),
                                self.base_z[p[facade]])
            albedo[facade[glass]] = GLASS_ALBEDO
        return {"hit": rng_ <= self.sensor.max_range, "range": rng_, "prim": p, "label_table": label_table,
                "albedo": albedo, "cos": cos}

    def _rays_towards(self, dyn: Mesh, origin: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Sorted indices of the rays that can meet the moving objects in ``dyn`` (world frame).

        Each object (its triangles share one label) lies in a cylinder, vertical in the sensor
        frame, about its vertices; only the azimuth columns and beams (with ``MARGIN_DEG``) that
        reach that cylinder are cast.
        """
        local = (dyn.vertices - origin) @ R
        obj = np.empty(len(local), np.intp)
        obj[dyn.triangles] = np.unique(dyn.label, return_inverse=True)[1][:, None]
        order = np.argsort(obj, kind="stable")
        local, obj = local[order], obj[order]
        start = np.flatnonzero(np.r_[True, obj[1:] != obj[:-1]])
        lo, hi = np.minimum.reduceat(local, start), np.maximum.reduceat(local, start)
        mid = (lo[:, :2] + hi[:, :2]) / 2
        radius = np.sqrt(np.maximum.reduceat(((local[:, :2] - mid[obj]) ** 2).sum(axis=1), start))
        dist = np.hypot(mid[:, 0], mid[:, 1])
        near, far = np.maximum(dist - radius, 0.3), dist + radius
        low = np.degrees(np.arctan2(lo[:, 2], np.where(lo[:, 2] < 0, near, far))) - MARGIN_DEG
        high = np.degrees(np.arctan2(hi[:, 2], np.where(hi[:, 2] > 0, near, far))) + MARGIN_DEG
        centre = np.arctan2(mid[:, 1], mid[:, 0])
        half = np.arcsin(np.minimum(radius / np.maximum(dist, 1e-6), 1.0))
        steps = self.sensor.azimuth_steps
        first = np.floor((centre - half) * (steps / (2 * np.pi))).astype(np.int64)
        last = np.ceil((centre + half) * (steps / (2 * np.pi))).astype(np.int64)
        every = dist - radius < 0.3  # around or over the sensor: every ray
        chosen = np.zeros(len(self.directions) + 1, bool)  # the last entry collects occluded cells
        for f, la, lw, hg, ev in zip(first, last, low, high, every, strict=True):
            if ev:
                chosen[:] = True
                break
            # beams with lw <= elevation <= hg (elevations fall from the top beam)
            b0, b1 = np.searchsorted(-self.elevations, -hg, "left"), np.searchsorted(-self.elevations, -lw, "right")
            chosen[self.cell_ray[b0:b1, np.arange(f, la + 1) % steps]] = True
        return np.flatnonzero(chosen[:-1])

    def scan(self, frame: int, pose: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """One scan: points (N, 4) float32 ``x y z reflectance`` in the velodyne frame, labels (N,) uint32.

        Noise, dropouts and reflectance speckle are drawn from ``(seed, frame)``, so a scan is the
        same whichever process makes it.
        """
        cfg = self.sensor
        rng = np.random.default_rng([self.seed, 11, int(frame)])
        c = self.cast(pose, t)
        # every ray goes through reflectance and dropout (cheaper than gathering the hits first)
        refl = reflectance(c["albedo"], c["cos"], rng, cfg.reflectance_noise_std, self.gain)
        keep = keep_mask(c["range"], refl, cfg, rng)
        idx = np.flatnonzero(keep & c["hit"])
        r = c["range"][idx]
        if cfg.range_noise_std > 0:
            r += np.float32(cfg.range_noise_std) * standard_normal(rng, len(r))
        points = np.take(self.directions4, idx, axis=0)
        for i in range(3):
            points[:, i] *= r
        points[:, 3] = refl[idx]
        return points, c["label_table"][c["prim"][idx]]


def _tables(label: np.ndarray, albedo: np.ndarray, is_building: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per-primitive tables with one more entry (label 0, albedo 0, no windows) for rays that miss."""
    return (np.append(label, np.zeros(1, label.dtype)), np.append(albedo, np.zeros(1, albedo.dtype)),
            np.append(is_building, False))
