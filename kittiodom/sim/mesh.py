"""Triangle meshes with per-triangle class, instance and albedo, and unit shape templates.

Shapes are built in a local object frame (x forward, y left, z up, origin on the ground at the
object's centre) and placed with a rotation and translation, many at once with numpy.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    """Vertices (V, 3) float64 in metres, triangles (T, 3) int64, and per triangle:
    ``label`` (T,) uint32 SemanticKITTI value (class | instance << 16) and ``albedo`` (T,) float32."""

    vertices: np.ndarray
    triangles: np.ndarray
    label: np.ndarray
    albedo: np.ndarray

    @classmethod
    def empty(cls) -> Mesh:
        return cls(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.uint32), np.zeros(0, np.float32))

    @classmethod
    def concat(cls, meshes: list[Mesh]) -> Mesh:
        meshes = [m for m in meshes if len(m.triangles)]
        if not meshes:
            return cls.empty()
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        return cls(
            np.concatenate([m.vertices for m in meshes]),
            np.concatenate([m.triangles + o for m, o in zip(meshes, offsets, strict=True)]),
            np.concatenate([m.label for m in meshes]).astype(np.uint32),
            np.concatenate([m.albedo for m in meshes]).astype(np.float32),
        )

    def __len__(self) -> int:
        return len(self.triangles)


@functools.cache
def unit_box() -> tuple[np.ndarray, np.ndarray]:
    """Box [-0.5, 0.5]² × [0, 1] (outward-facing triangles)."""
    v = np.array([[x, y, z] for z in (0.0, 1.0) for y in (-0.5, 0.5) for x in (-0.5, 0.5)])
    f = np.array(
        [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
         [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]]
    )
    return v, f


@functools.cache
def unit_cylinder(segments: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder of radius 1 about z, from z = 0 to 1."""
    a = 2 * np.pi * np.arange(segments) / segments
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    v = np.concatenate([np.c_[ring, np.zeros(segments)], np.c_[ring, np.ones(segments)], [[0, 0, 0], [0, 0, 1]]])
    i = np.arange(segments)
    j = (i + 1) % segments
    side = np.concatenate([np.stack([i, j, i + segments], 1), np.stack([j, j + segments, i + segments], 1)])
    caps = np.concatenate([np.stack([np.full(segments, 2 * segments), j, i], 1),
                           np.stack([np.full(segments, 2 * segments + 1), i + segments, j + segments], 1)])
    return v, np.concatenate([side, caps])


@functools.cache
def unit_sphere(subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Icosphere of radius 1 centred at the origin."""
    t = (1 + 5**0.5) / 2
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
         [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11],
         [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    faces = f
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}
        new = []
        for a, b, c in faces:
            mids = []
            for u, w in ((a, b), (b, c), (c, a)):
                key = (min(u, w), max(u, w))
                if key not in cache:
                    m = verts[u] + verts[w]
                    verts.append(m / np.linalg.norm(m))
                    cache[key] = len(verts) - 1
                mids.append(cache[key])
            ab, bc, ca = mids
            new += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = new
    return np.array(verts), np.array(faces)


def place(
    template: tuple[np.ndarray, np.ndarray],
    scale: np.ndarray,
    rotation: np.ndarray,
    translation: np.ndarray,
    label: np.ndarray | int,
    albedo: np.ndarray | float,
    local_offset: np.ndarray | None = None,
) -> Mesh:
    """K copies of a template: ``R_k · (scale_k * v + local_offset_k) + t_k``.

    ``scale`` (K, 3), ``rotation`` (K, 3, 3), ``translation`` (K, 3); ``label`` and ``albedo``
    per instance (K,) or one value. ``local_offset`` (K, 3) shifts in the object frame.
    """
    v, f = template
    k = len(translation)
    if k == 0:
        return Mesh.empty()
    local = v[None] * np.asarray(scale)[:, None, :]
    if local_offset is not None:
        local = local + np.asarray(local_offset)[:, None, :]
    world = np.einsum("kij,kvj->kvi", rotation, local) + np.asarray(translation)[:, None, :]
    tris = (f[None] + (np.arange(k) * len(v))[:, None, None]).reshape(-1, 3)
    lab = np.repeat(np.broadcast_to(np.asarray(label, np.uint32), (k,)), len(f))
    alb = np.repeat(np.broadcast_to(np.asarray(albedo, np.float32), (k,)), len(f))
    return Mesh(world.reshape(-1, 3), tris, lab, alb)


def yaw_matrix(yaw: np.ndarray) -> np.ndarray:
    """Rotations (K, 3, 3) about z by ``yaw`` radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((len(yaw), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R
