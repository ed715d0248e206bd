"""A procedural street world built along a trajectory, deterministic from a seed.

Everything is laid out in road coordinates ``(s, d, h)``: ``s`` the path length along the
trajectory, ``d`` the lateral offset (left > 0), ``h`` the height above the road surface, which
lies ``mount_height`` below the sensor. The road, lane markings, kerbs, pavements and terrain form
one ribbon mesh; buildings (with gaps, setbacks and a second row), hedges, fences, poles with
signs, trees and parked cars stand beside it; side streets break it. Objects that would reach into the road of another
part of the trajectory (inside of turns, revisited streets) are dropped.

The ego vehicle drives in the right lane: the road reaches ``road_right`` metres to its right
(a parking strip) and ``road_left`` to its left (the opposing lane and another parking strip).
Moving vehicles are the opposing traffic, at ``lane_offset`` left of the ego path, with one
speed for the lane; pedestrians walk the pavements both ways. Their poses are functions of time
(:meth:`World.vehicle_poses`, :meth:`World.pedestrian_poses`, :meth:`World.vehicles_at`).
Coordinates are the velodyne frame of the first written frame (x forward, y left, z up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation, Slerp

from kittiodom.sim import classes as C
from kittiodom.sim.config import SensorConfig, WorldConfig
from kittiodom.sim.mesh import Mesh, place, unit_box, unit_cylinder, unit_sphere

PATH_STEP = 0.5
"""Spacing (m) of the road path's stations."""
GROUND_STEP = 1.0
"""Length (m) of the ground ribbon's quads along the road."""
MARK_HALF = 0.07
"""Half width (m) of lane markings."""
LANE_LINE = 1.6
"""Offset (m) of the dashed centre line, left of the ego lane's centre."""
SIDE_STREET_LENGTH = 40.0
GLASS_ALBEDO = 0.03
"""Car windows and building windows return almost nothing (KITTI's many zero reflectances)."""
WINDOW_PITCH = (3.0, 3.2)
"""Horizontal and vertical spacing (m) of façade windows; each window fills about half of its cell."""
PARK_MIN = 3.9
"""Smallest lateral offset (m) of a parked car's centre from the ego path."""
CROWN_CLEARANCE = 3.0
"""Lowest height (m) of a tree crown, above the roofs of cars."""


def window_mask(points: np.ndarray, normals: np.ndarray, base_z: np.ndarray) -> np.ndarray:
    """Which hits (K,) on vertical façade faces fall on a window.

    ``points`` (K, 3) world hit points, ``normals`` (K, 3) face normals, ``base_z`` (K,) the lowest
    vertex height of the face. Windows form a grid: along the façade every ``WINDOW_PITCH[0]``
    metres, one a storey of ``WINDOW_PITCH[1]`` metres from 1 m above the foot of the wall.
    """
    nx, ny, nz = normals[:, 0], normals[:, 1], normals[:, 2]  # unit normals
    vertical = np.abs(nz) < 0.3
    horizontal = np.maximum(np.hypot(nx, ny), 1e-6)
    u = (ny * points[:, 0] - nx * points[:, 1]) / (horizontal * WINDOW_PITCH[0])
    v = (points[:, 2] - base_z - 1.5) / WINDOW_PITCH[1]
    fu, fv = u - np.floor(u), v - np.floor(v)
    return vertical & (v > 0) & (fu > 0.25) & (fu < 0.75) & (fv > 0.3) & (fv < 0.8)


@dataclass
class RoadPath:
    """Stations every ``PATH_STEP`` m: ``s`` (M,), road-surface ``origin`` (M, 3), road frame ``R`` (M, 3, 3)."""

    s: np.ndarray
    origin: np.ndarray
    R: np.ndarray

    def __post_init__(self) -> None:
        self.tree = cKDTree(self.origin[:, :2])

    def frame(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Road origin (K, 3) and frame (K, 3, 3) at path lengths ``s``, interpolated."""
        s = np.clip(np.asarray(s, float), self.s[0], self.s[-1])
        u = (s - self.s[0]) / PATH_STEP
        i = np.minimum(u.astype(np.int64), len(self.s) - 2)
        w = (u - i)[:, None]
        origin = self.origin[i] * (1 - w) + self.origin[i + 1] * w
        x = self.R[i, :, 0] * (1 - w) + self.R[i + 1, :, 0] * w
        z = self.R[i, :, 2] * (1 - w) + self.R[i + 1, :, 2] * w
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        y = np.cross(z, x)
        y /= np.linalg.norm(y, axis=1, keepdims=True)
        z = np.cross(x, y)
        return origin, np.stack([x, y, z], axis=2)

    def to_world(self, s: np.ndarray, d: np.ndarray, h: np.ndarray) -> np.ndarray:
        """World points (K, 3) of road coordinates."""
        o, R = self.frame(s)
        return o + R[:, :, 1] * np.asarray(d)[:, None] + R[:, :, 2] * np.asarray(h)[:, None]

    def curvature(self, s: np.ndarray, window: float = 15.0) -> np.ndarray:
        """Mean absolute heading change (rad/m) over ``s ± window`` metres."""
        _, Ra = self.frame(np.asarray(s) - window)
        _, Rb = self.frame(np.asarray(s) + window)
        cos = np.clip(np.einsum("ki,ki->k", Ra[:, :, 0], Rb[:, :, 0]), -1.0, 1.0)
        return np.arccos(cos) / (2 * window)

    def clearance(self, xy: np.ndarray) -> np.ndarray:
        """Horizontal distance (m) from points (..., 2) to the nearest station."""
        dist, _ = self.tree.query(np.asarray(xy).reshape(-1, 2))
        return dist.reshape(np.shape(xy)[:-1])


def build_path(Q: np.ndarray, mount_height: float, extension: float) -> RoadPath:
    """Stations along the sensor poses ``Q`` (N, 4, 4), extended straight at both ends."""
    p = Q[:, :3, 3]
    ground = p - mount_height * Q[:, :3, 2]
    seg = np.linalg.norm(np.diff(ground, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], np.diff(cum) > 1e-3])
    key_s, key_o, key_R = cum[keep], ground[keep], Q[keep, :3, :3]
    length = key_s[-1]
    s = np.arange(-extension, length + extension + PATH_STEP, PATH_STEP)
    origin = np.empty((len(s), 3))
    rot = np.empty((len(s), 3, 3))
    inside = (s >= 0) & (s <= length)
    if len(key_s) >= 2:
        for k in range(3):
            origin[inside, k] = np.interp(s[inside], key_s, key_o[:, k])
        rot[inside] = Slerp(key_s, Rotation.from_matrix(key_R))(s[inside]).as_matrix()
    else:
        origin[inside] = key_o[0]
        rot[inside] = key_R[0]
    for mask, o0, R0, s0 in ((s < 0, key_o[0], key_R[0], 0.0), (s > length, key_o[-1], key_R[-1], length)):
        x = R0[:, 0].copy()
        origin[mask] = o0 + (s[mask] - s0)[:, None] * x
        rot[mask] = R0
    return RoadPath(s, origin, rot)


@dataclass
class Vehicles:
    """Moving objects (vehicles or pedestrians): start path length ``s0`` (K,) at t = 0, signed
    speed along s (m/s), lateral offset ``d`` and height ``h`` above the road (m), size ``dims``
    (K, 3) L W H, ``albedo`` and ``instance`` ids."""

    s0: np.ndarray
    speed: np.ndarray
    d: np.ndarray
    dims: np.ndarray
    albedo: np.ndarray
    instance: np.ndarray
    h: np.ndarray

    @classmethod
    def empty(cls) -> Vehicles:
        z = np.zeros(0)
        return cls(z, z, z, np.zeros((0, 3)), z, np.zeros(0, np.int64), z)

    def poses(self, path: RoadPath, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Those on the road at time ``t`` (s): indices (K,), world rotations (K, 3, 3), positions (K, 3)."""
        s = self.s0 + self.speed * t
        idx = np.flatnonzero((s > path.s[0] + 5) & (s < path.s[-1] - 5))
        o, R = path.frame(s[idx])
        pos = o + R[:, :, 1] * self.d[idx, None] + R[:, :, 2] * self.h[idx, None]
        back = self.speed[idx] < 0
        R = R.copy()
        R[back, :, 0] *= -1
        R[back, :, 1] *= -1
        return idx, R, pos


@dataclass
class World:
    """Static mesh, road path, moving vehicles and pedestrians of one simulated sequence."""

    static: Mesh
    path: RoadPath
    vehicles: Vehicles
    pedestrians: Vehicles

    def vehicle_poses(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vehicles present at time ``t`` (s): indices (K,), world rotations (K, 3, 3), positions (K, 3)."""
        return self.vehicles.poses(self.path, t)

    def pedestrian_poses(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pedestrians present at time ``t`` (s), as :meth:`vehicle_poses`."""
        return self.pedestrians.poses(self.path, t)

    def vehicles_at(self, t: float, center: np.ndarray | None = None, radius: float = np.inf) -> tuple[Mesh, np.ndarray]:
        """Mesh and positions (K, 3) of everything that moves (vehicles, pedestrians) at time ``t`` (s).

        With ``center``, only those within ``radius`` of it and not closer than 4 m (an object
        of another pass of the trajectory must not sit on the sensor).
        """
        meshes, centres = [], []
        for kind, movers in (("vehicle", self.vehicles), ("pedestrian", self.pedestrians)):
            idx, R, pos = movers.poses(self.path, t)
            if center is not None:
                dist = np.linalg.norm(pos[:, :2] - np.asarray(center)[:2], axis=1)
                near = (dist < radius) & (dist > 4.0)
                idx, R, pos = idx[near], R[near], pos[near]
            for i, Ri, pi in zip(idx, R, pos, strict=True):
                local = self._local_mesh(kind, int(i))
                meshes.append(Mesh(local.vertices @ Ri.T + pi, local.triangles, local.label, local.albedo))
            centres.append(pos)
        return Mesh.concat(meshes), np.concatenate(centres)

    def _local_mesh(self, kind: str, i: int) -> Mesh:
        """Mesh of mover ``i`` in its own frame (made once, then only moved)."""
        cache = self.__dict__.setdefault("_local_meshes", {})
        if (kind, i) not in cache:
            movers, make, cls = ((self.vehicles, car_meshes, C.MOVING_CAR) if kind == "vehicle"
                                 else (self.pedestrians, person_meshes, C.MOVING_PERSON))
            label = np.array([cls | (int(movers.instance[i]) << 16)], np.uint32)
            cache[(kind, i)] = make(movers.dims[i : i + 1], np.eye(3)[None], np.zeros((1, 3)), label,
                                    movers.albedo[i : i + 1])
        return cache[(kind, i)]


def person_meshes(dims: np.ndarray, R: np.ndarray, pos: np.ndarray, label: np.ndarray, albedo: np.ndarray) -> Mesh:
    """Simple walkers (legs, torso, head) of size ``dims`` (K, 3) depth, width, height at poses R, pos."""
    k = len(pos)
    if k == 0:
        return Mesh.empty()
    D, W, H = dims[:, 0], dims[:, 1], dims[:, 2]
    z = np.zeros(k)
    return Mesh.concat([
        place(unit_box(), np.c_[0.8 * D, 0.75 * W, 0.5 * H], R, pos, label, albedo * 0.7, np.c_[z, z, z]),
        place(unit_box(), np.c_[D, W, 0.35 * H], R, pos, label, albedo, np.c_[z, z, 0.5 * H]),
        place(unit_box(), np.c_[0.55 * D, 0.4 * W, 0.15 * H], R, pos, label, albedo * 0.8, np.c_[z, z, 0.85 * H]),
    ])


def car_meshes(dims: np.ndarray, R: np.ndarray, pos: np.ndarray, label: np.ndarray, albedo: np.ndarray) -> Mesh:
    """Simple car shapes (body, cabin, four wheels) with size ``dims`` (K, 3) L W H at poses R, pos."""
    k = len(pos)
    if k == 0:
        return Mesh.empty()
    L, W, H = dims[:, 0], dims[:, 1], dims[:, 2]
    body_h = 0.5 * H
    parts = [
        place(unit_box(), np.c_[L, W, body_h], R, pos, label, albedo, np.c_[np.zeros(k), np.zeros(k), 0.28 * H]),
        place(unit_box(), np.c_[0.52 * L, 0.9 * W, 0.3 * H], R, pos, label, GLASS_ALBEDO,
              np.c_[-0.06 * L, np.zeros(k), 0.78 * H]),
    ]
    wv, wf = unit_cylinder(8)
    wheel = (np.c_[wv[:, 0], wv[:, 2] - 0.5, wv[:, 1]], wf)
    for fx in (-0.34, 0.34):
        for fy in (-1, 1):
            off = np.c_[fx * L, fy * (W / 2 - 0.1), np.full(k, 0.31)]
            parts.append(place(wheel, np.tile([0.31, 0.2, 0.31], (k, 1)), R, pos, label, 0.04, off))
    return Mesh.concat(parts)


@dataclass
class _Segment:
    s0: float
    s1: float
    zone: str


class _Builder:
    def __init__(self, path: RoadPath, cfg: WorldConfig, rng: np.random.Generator, s_range: tuple[float, float]):
        self.path, self.cfg, self.rng = path, cfg, rng
        self.s_lo, self.s_hi = s_range
        lo, hi = cfg.segment_length
        knots = [path.s[0]]
        while knots[-1] < path.s[-1]:
            knots.append(knots[-1] + rng.uniform(lo, hi))
        self.knots = np.array(knots)
        n = len(knots)
        self.w_knots = np.stack([rng.uniform(*cfg.road_left, size=n), rng.uniform(*cfg.road_right, size=n)])
        self.ws_knots = rng.uniform(*cfg.sidewalk_width, size=(2, n))
        zones = rng.choice(["urban", "residential", "open"], p=[0.3, 0.55, 0.15], size=(2, n - 1))
        self.segments = [[_Segment(knots[i], knots[i + 1], zones[side, i]) for i in range(n - 1)] for side in (0, 1)]
        self.instance = 1
        self.objects: dict[str, list] = {k: [] for k in ("box", "tree", "pole", "car", "bush")}
        self.junctions = self._place_junctions()

    def _place_junctions(self) -> np.ndarray:
        """Side streets (K, 3): path length, side (0 left, 1 right), half width; on straight road only."""
        rng, rows = self.rng, []
        s = self.s_lo + rng.uniform(20, 100)
        while s < self.s_hi:
            if float(self.path.curvature(np.array([s]), 25.0)[0]) < 1.0 / 100.0:
                u = rng.random()
                sides = (0, 1) if u < 0.35 else (0,) if u < 0.65 else (1,)
                half = rng.uniform(3.5, 6.0)
                rows += [(s, side, half) for side in sides]
            s += rng.uniform(*self.cfg.junction_spacing)
        return np.array(rows, dtype=float).reshape(-1, 3)

    def in_junction(self, s: np.ndarray, half_len: np.ndarray | float, side: np.ndarray | int,
                    extra: float = 0.0) -> np.ndarray:
        """Whether the stretch ``s ± half_len`` on ``side`` reaches into a side street's mouth."""
        s = np.atleast_1d(np.asarray(s, float))
        out = np.zeros(len(s), bool)
        side = np.broadcast_to(side, s.shape)
        for sj, jside, half in self.junctions:
            reach = half + float(self.ws(sj, int(jside))) + extra
            out |= (side == jside) & (np.abs(s - sj) < reach + half_len)
        return out

    def w(self, s: np.ndarray, side: int) -> np.ndarray:
        """Road edge distance (m) from the ego path on ``side`` (0 left, 1 right)."""
        return np.interp(s, self.knots, self.w_knots[side])

    def ws(self, s: np.ndarray, side: int) -> np.ndarray:
        return np.interp(s, self.knots, self.ws_knots[side])

    # --- ground ribbon -------------------------------------------------------------------
    def ground(self) -> Mesh:
        cfg, path = self.cfg, self.path
        s = np.arange(path.s[0], path.s[-1], GROUND_STEP)
        m = len(s)
        o, R = path.frame(s)
        meshes = []
        road_alb = np.interp(s, self.knots, self.rng.uniform(0.3, 0.38, len(self.knots)))
        dash = (np.floor(s / 3.0) % 2 == 0)[:-1]
        terrain_steps = np.array([0.0, 3.0, 7.0, 13.0, 21.0, 31.0, cfg.terrain_width])
        for side, sign in ((0, 1.0), (1, -1.0)):
            ws = self.ws(s, side)
            w = self.w(s, side)
            road_cols = [np.zeros(m), np.full(m, LANE_LINE - MARK_HALF), np.full(m, LANE_LINE + MARK_HALF),
                         w - 0.35, w - 0.2, w, w]
            D = road_cols + [w + ws] + [w + ws + t for t in terrain_steps[1:]]
            D = np.stack(D, axis=1)
            H = np.zeros_like(D)
            H[:, 6:] = cfg.kerb_height
            # a road crown falling to the kerbs, and terrain sloping up or down from the pavement
            H[:, :7] -= 0.02 * D[:, :7]
            H[:, 6:] -= 0.02 * w[:, None]
            H[:, 7] += 0.02 * ws  # pavements drain towards the road
            slope = np.interp(s, self.knots, self.rng.uniform(-0.06, 0.1, len(self.knots)))
            step = np.interp(s, self.knots, self.rng.uniform(-0.1, 0.4, len(self.knots)))  # gardens, verges
            H[:, 8:] += (0.02 * ws + step)[:, None] + slope[:, None] * (D[:, 8:] - D[:, 7:8])
            H[:, 8:] += self.rng.normal(0.0, 0.08, size=(m, D.shape[1] - 8))
            nb = D.shape[1] - 1
            lab = np.full((m - 1, nb), C.TERRAIN, np.uint32)
            lab[:, :5] = C.ROAD
            if side == 0:
                lab[dash, 1] = C.LANE_MARKING
            lab[:, 3] = C.LANE_MARKING
            lab[:, 5:7] = C.SIDEWALK
            alb = np.full((m - 1, nb), 0.0, np.float32)
            alb[:] = road_alb[:-1, None]
            alb[lab == C.LANE_MARKING] = 0.75
            alb[:, 5] = 0.42
            alb[:, 6] = 0.38
            terrain_alb = np.interp(s[:-1], self.knots, self.rng.uniform(0.4, 0.55, len(self.knots)))
            alb[:, 7:] = terrain_alb[:, None]
            mouth = self.in_junction(0.5 * (s[:-1] + s[1:]), 0.0, side)
            lab[mouth, 3] = C.ROAD
            alb[mouth, 3] = road_alb[:-1][mouth]
            V = o[:, None, :] + sign * D[..., None] * R[:, None, :, 1] + H[..., None] * R[:, None, :, 2]
            clear = path.clearance(V[..., :2])
            valid = clear >= D - (0.75 + 0.08 * D)
            idx = np.arange(m * D.shape[1]).reshape(m, D.shape[1])
            a, b, c, e = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
            ok = valid[:-1, :-1] & valid[1:, :-1] & valid[1:, 1:] & valid[:-1, 1:]
            ok &= self._in_range(s[:-1])[:, None]
            ok[mouth, 5:] = False
            tris = np.concatenate([np.stack([a[ok], b[ok], c[ok]], 1), np.stack([a[ok], c[ok], e[ok]], 1)])
            meshes.append(Mesh(V.reshape(-1, 3), tris, np.tile(lab[ok], 2), np.tile(alb[ok], 2)))
        for sj, side, half in self.junctions:
            if self._in_range(np.array([sj]))[0]:
                meshes.append(self._side_street(float(sj), int(side), float(half)))
        return Mesh.concat(meshes)

    def _side_street(self, sj: float, side: int, half: float) -> Mesh:
        """A road leaving the main road at ``sj`` on ``side``: carriageway, kerbs, pavements, 40 m long."""
        cfg, path = self.cfg, self.path
        sign = 1.0 if side == 0 else -1.0
        o, R = path.frame(np.array([sj]))
        o, x, y, z = o[0], R[0, :, 0], R[0, :, 1], R[0, :, 2]
        w, ws = float(self.w(sj, side)), float(self.ws(sj, side))
        h_road = -0.02 * w
        h_side = h_road + cfg.kerb_height
        a = np.array([-(half + ws + 1.0), -half, -half, half, half, half + ws + 1.0])
        h = np.array([h_side, h_side, h_road, h_road, h_side, h_side])
        d = w + np.arange(0.0, SIDE_STREET_LENGTH + 0.1, 2.5)
        V = o + a[None, :, None] * x + sign * d[:, None, None] * y + h[None, :, None] * z
        clear = path.clearance(V[..., :2])
        valid = clear >= d[:, None] - (0.75 + 0.08 * d[:, None])
        nr, nc = V.shape[:2]
        idx = np.arange(nr * nc).reshape(nr, nc)
        q0, q1, q2, q3 = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
        ok = valid[:-1, :-1] & valid[1:, :-1] & valid[1:, 1:] & valid[:-1, 1:]
        lab = np.tile(np.array([C.SIDEWALK, C.SIDEWALK, C.ROAD, C.SIDEWALK, C.SIDEWALK], np.uint32), (nr - 1, 1))
        alb = np.tile(np.array([0.38, 0.42, 0.34, 0.42, 0.38], np.float32), (nr - 1, 1))
        tris = np.concatenate([np.stack([q0[ok], q1[ok], q2[ok]], 1), np.stack([q0[ok], q2[ok], q3[ok]], 1)])
        return Mesh(V.reshape(-1, 3), tris, np.tile(lab[ok], 2), np.tile(alb[ok], 2))

    def _in_range(self, s: np.ndarray) -> np.ndarray:
        return (s >= self.s_lo) & (s <= self.s_hi)

    # --- objects -------------------------------------------------------------------------
    def add_box(self, s, d, h0, length, depth, height, yaw, label, albedo, clearance, in_junction=False):
        """A box centred at road coordinates (s, d), ``length`` along the road (before ``yaw``)."""
        self.objects["box"].append((s, d, h0, length, depth, height, yaw, label, albedo, clearance, in_junction))

    def populate(self) -> None:
        for side, sign in ((0, 1.0), (1, -1.0)):
            for seg in self.segments[side]:
                if seg.s1 < self.s_lo or seg.s0 > self.s_hi:
                    continue
                self._buildings(seg, side, sign)
                self._street_furniture(seg, side, sign)
        for sj, side, half in self.junctions:
            self._side_street_buildings(float(sj), int(side), float(half))

    def _side_street_buildings(self, sj: float, side: int, half: float) -> None:
        """Buildings flanking a side street, their long sides along it."""
        rng = self.rng
        sign = 1.0 if side == 0 else -1.0
        edge = float(self.w(sj, side) + self.ws(sj, side))
        for flank in (-1.0, 1.0):
            start = edge + rng.uniform(0.5, 4.0)
            while start < edge + SIDE_STREET_LENGTH - 8:
                if rng.random() < 0.75:
                    ln, depth = rng.uniform(8, 25), rng.uniform(8, 14)
                    back = half + float(self.ws(sj, side)) + rng.uniform(0.5, 4.0)
                    self.add_box(sj + flank * (back + depth / 2), sign * (start + ln / 2), -0.5, ln, depth,
                                 rng.uniform(5, 16), np.pi / 2, C.BUILDING, rng.uniform(0.28, 0.55), edge,
                                 in_junction=True)
                    start += ln
                start += rng.uniform(2, 10)

    def _buildings(self, seg: _Segment, side: int, sign: float) -> None:
        cfg, rng = self.cfg, self.rng
        if seg.zone != "urban":  # the property line: fences and hedges behind the pavement
            s = seg.s0
            while s < seg.s1:
                ln = rng.uniform(4, 25)
                edge = float(self.w(s, side) + self.ws(s, side))
                u = rng.random()
                if u < 0.35:
                    self.add_box(s + ln / 2, sign * (edge + 0.35), -0.2, ln, 0.08, rng.uniform(1.0, 1.9), 0.0,
                                 C.FENCE, rng.uniform(0.3, 0.55), edge + 0.2)
                elif u < 0.35 + 0.5 * cfg.hedge_probability:
                    dep = rng.uniform(0.6, 1.2)
                    self.add_box(s + ln / 2, sign * (edge + 0.3 + dep / 2), -0.2, ln, dep, rng.uniform(1.0, 2.2), 0.0,
                                 C.VEGETATION, rng.uniform(0.45, 0.65), edge + 0.2)
                s += ln + rng.uniform(0.5, 6.0)
        if seg.zone != "open":
            s = seg.s0
            urban = seg.zone == "urban"
            while s < seg.s1:
                if rng.random() < cfg.building_gap_probability:
                    s += rng.uniform(*cfg.building_gap)
                    continue
                ln = rng.uniform(*cfg.building_length)
                edge = float(self.w(s, side) + self.ws(s, side))
                back = rng.uniform(0.2, 2.0) if urban else rng.uniform(*cfg.building_setback)
                depth = rng.uniform(*cfg.building_depth)
                height = rng.uniform(8.0, cfg.building_height[1]) if urban else rng.uniform(cfg.building_height[0], 10)
                alb = rng.uniform(0.28, 0.55)
                self.add_box(s + ln / 2, sign * (edge + back + depth / 2), -0.5, ln, depth, height + 0.5, 0.0,
                             C.BUILDING, alb, edge + back)
                if rng.random() < 0.35:  # a lower annex or shopfront stepping out of the façade
                    an = rng.uniform(0.3, 0.8) * ln
                    self.add_box(s + ln / 2 + rng.uniform(-0.2, 0.2) * ln, sign * (edge + back - 0.6 + 1.0), -0.5,
                                 an, 2.0, rng.uniform(2.5, 4.0), 0.0, C.BUILDING, alb * 0.8, edge + back - 0.6)
                s += ln
        if rng.random() < cfg.background_building_probability:
            s = seg.s0
            while s < seg.s1:
                ln = rng.uniform(15, 40)
                edge = float(self.w(s, side) + self.ws(s, side)) + rng.uniform(15, 35)
                depth = rng.uniform(10, 20)
                self.add_box(s + ln / 2, sign * (edge + depth / 2), -0.5, ln, depth, rng.uniform(8, 25), 0.0,
                             C.BUILDING, rng.uniform(0.28, 0.55), edge)
                s += ln + rng.uniform(5, 30)

    def _street_furniture(self, seg: _Segment, side: int, sign: float) -> None:
        cfg, rng = self.cfg, self.rng
        s = seg.s0 + rng.uniform(0, cfg.pole_spacing[0])
        while s < seg.s1:
            self.objects["pole"].append((s, sign * (self.w(s, side) + 0.45), rng.uniform(4, 9), rng.random() < 0.35))
            s += rng.uniform(*cfg.pole_spacing)
        tree_p = {"urban": 0.5, "residential": 0.9, "open": 0.9}[seg.zone]
        s = seg.s0 + rng.uniform(0, cfg.tree_spacing[0])
        while s < seg.s1:
            if rng.random() < tree_p:
                ws = self.ws(s, side)
                off = ws - 0.9 if seg.zone != "open" else ws + rng.uniform(1, 12)
                self.objects["tree"].append((s, sign * (self.w(s, side) + off), float(self.w(s, side) + off)))
            s += rng.uniform(*cfg.tree_spacing)
        fill = rng.uniform(0.7, 1.0) * cfg.parked_car_probability if seg.zone != "open" else 0.1
        s = seg.s0 + rng.uniform(0, 5)
        while s < seg.s1:
            van = rng.random() < 0.15
            length = rng.uniform(4.9, 6.0) if van else rng.uniform(3.8, 4.9)
            width = rng.uniform(1.9, 2.05) if van else rng.uniform(1.65, 1.9)
            height = rng.uniform(1.9, 2.4) if van else rng.uniform(1.4, 1.7)
            # parked along the kerb, half on the pavement where the road is narrow; not at junctions
            d_min = PARK_MIN if side == 1 else cfg.lane_offset + 2.05
            room = float(self.path.curvature(np.array([s]))[0]) < 1.0 / 60.0
            if room and rng.random() < fill:
                d = max(float(self.w(s, side)) - 1.05, d_min)
                self.objects["car"].append((s, sign * d, length, width, height, rng.normal(0, 0.03), self.instance))
                self.instance += 1
            s += length + rng.uniform(*cfg.parked_car_spacing)
        if seg.zone != "urban":
            s = seg.s0 + rng.uniform(0, 6)
            while s < seg.s1:
                if rng.random() < cfg.hedge_probability:
                    ln = rng.uniform(3, 15)
                    edge = float(self.w(s, side) + self.ws(s, side))
                    off = rng.uniform(1.5, 4.0) if seg.zone == "residential" else rng.uniform(1.0, 8.0)
                    self.objects["bush"].append((s, sign * (edge + off), ln, rng.uniform(1.0, 3.0), edge))
                s += rng.uniform(5, 14)

    # --- placing -------------------------------------------------------------------------
    def _frames(self, s, d, h0, yaw):
        o, R = self.path.frame(s)
        pos = o + R[:, :, 1] * d[:, None] + R[:, :, 2] * h0[:, None]
        c, sn = np.cos(yaw), np.sin(yaw)
        Rz = np.zeros((len(s), 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -sn, sn, c, 1
        return R @ Rz, pos

    def _clear(self, R, pos, half_len, half_dep, need):
        """Keep objects whose footprint stays ``need`` metres from every station."""
        fx = np.array([-1, -1, 1, 1, 0, -0.5, 0.5, 0, 0])
        fy = np.array([-1, 1, -1, 1, 0, 0, 0, -1, 1])
        local = np.stack([fx[None] * half_len[:, None], fy[None] * half_dep[:, None]], axis=-1)
        xy = pos[:, None, :2] + np.einsum("kij,kpj->kpi", R[:, :2, :2], local)
        return self.path.clearance(xy).min(axis=1) >= np.asarray(need) - 0.35

    def _clear_of_junctions(self, s: np.ndarray, d: np.ndarray, half_len: np.ndarray | float) -> np.ndarray:
        return ~self.in_junction(s, half_len, np.where(np.asarray(d) >= 0, 0, 1), extra=0.5)

    def meshes(self) -> Mesh:
        rng = self.rng
        out = [self.ground()]
        if self.objects["box"]:
            b = np.array(self.objects["box"], dtype=float)
            s, d, h0, ln, dep, hgt, yaw, lab, alb, need, jok = b.T
            R, pos = self._frames(s, d, h0, yaw)
            ok = self._clear(R, pos, ln / 2, dep / 2, need) & self._in_range(s)
            ok &= (jok > 0) | self._clear_of_junctions(s, d, ln / 2)
            out.append(place(unit_box(), np.c_[ln, dep, hgt][ok], R[ok], pos[ok], lab[ok].astype(np.uint32), alb[ok]))
        if self.objects["pole"]:
            p = np.array(self.objects["pole"], dtype=float)
            s, d, hgt, sign = p.T
            R, pos = self._frames(s, d, np.zeros(len(s)), np.zeros(len(s)))
            r = rng.uniform(0.07, 0.12, len(s))
            ok = self._clear(R, pos, r, r, np.abs(d) - 0.1) & self._in_range(s) & self._clear_of_junctions(s, d, r)
            out.append(place(unit_cylinder(8), np.c_[r, r, hgt][ok], R[ok], pos[ok], C.POLE, 0.42))
            sg = ok & (sign > 0)
            off = np.c_[np.zeros(len(s)), np.zeros(len(s)), rng.uniform(2.0, 2.8, len(s))]
            out.append(place(unit_box(), np.tile([0.06, 0.65, 0.65], (int(sg.sum()), 1)), R[sg], pos[sg],
                             C.TRAFFIC_SIGN, 0.9, off[sg]))
        if self.objects["tree"]:
            t = np.array(self.objects["tree"], dtype=float)
            s, d, need = t.T
            k = len(s)
            R, pos = self._frames(s, d, np.zeros(k), rng.uniform(0, 2 * np.pi, k))
            trunk_r, trunk_h = rng.uniform(0.12, 0.25, k), rng.uniform(1.8, 3.2, k)
            rxy, rz = rng.uniform(1.8, 3.8, k), rng.uniform(1.5, 3.2, k)
            ok = self._clear(R, pos, trunk_r, trunk_r, need - 0.2) & self._in_range(s)
            ok &= self._clear_of_junctions(s, d, rxy)
            out.append(place(unit_cylinder(8), np.c_[trunk_r, trunk_r, trunk_h + 0.5][ok], R[ok], pos[ok],
                             C.TRUNK, 0.38))
            sv, sf = unit_sphere(2)
            crowns = []
            for i in np.flatnonzero(ok):
                bumpy = sv * rng.uniform(0.82, 1.15, (len(sv), 1))
                crowns.append(place((bumpy, sf), np.array([[rxy[i], rxy[i], rz[i]]]), R[i : i + 1], pos[i : i + 1],
                                    C.VEGETATION, rng.uniform(0.45, 0.65),
                                    np.array([[0, 0, max(trunk_h[i] + 0.6 * rz[i], CROWN_CLEARANCE + rz[i])]])))
            out.append(Mesh.concat(crowns))
        if self.objects["bush"]:
            sv, sf = unit_sphere(1)
            parts = []
            for s, d, ln, hg, edge in self.objects["bush"]:
                R, pos = self._frames(np.array([s]), np.array([d]), np.array([-0.3]), np.zeros(1))
                if not (self._clear(R, pos, np.array([ln / 2]), np.array([0.8]), [edge])[0] and self._in_range(s)
                        and self._clear_of_junctions(np.array([s]), np.array([d]), ln / 2)[0]):
                    continue
                bumpy = sv * rng.uniform(0.8, 1.2, (len(sv), 1))
                parts.append(place((bumpy, sf), np.array([[ln / 2, 0.9, hg]]), R, pos, C.VEGETATION,
                                   rng.uniform(0.45, 0.65)))
            out.append(Mesh.concat(parts))
        if self.objects["car"]:
            c = np.array(self.objects["car"], dtype=float)
            s, d, ln, wd, hg, yaw, inst = c.T
            R, pos = self._frames(s, d, np.zeros(len(s)), yaw)
            ok = self._clear(R, pos, ln / 2, wd / 2, np.abs(d) - wd / 2 - 0.1) & self._in_range(s)
            ok &= self._clear_of_junctions(s, d, ln / 2)
            label = C.CAR | (inst[ok].astype(np.uint32) << 16)
            alb = rng.choice([0.12, 0.2, 0.35, 0.55, 0.75], size=int(ok.sum()))
            out.append(car_meshes(np.c_[ln, wd, hg][ok], R[ok], pos[ok], label, alb))
        return Mesh.concat(out)

    def vehicles(self, duration: float) -> Vehicles:
        cfg, rng = self.cfg, self.rng
        length = self.s_hi - self.s_lo
        rows = []
        for direction, d in ((-1.0, cfg.lane_offset),):
            speed = rng.uniform(*cfg.moving_speed)
            span = length + speed * duration
            n = rng.poisson(cfg.moving_vehicles_per_100m * span / 100.0)
            if n == 0:
                continue
            gaps = rng.exponential(span / n, n) + 12.0
            pos = np.cumsum(gaps) - gaps[0] + rng.uniform(0, 12)
            pos = pos[pos < span]
            s0 = self.s_lo - speed * duration + pos if direction > 0 else self.s_lo + pos
            for x in s0:
                rows.append((x, direction * speed, d, rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.9),
                             rng.uniform(1.4, 1.8), rng.choice([0.12, 0.2, 0.35, 0.55, 0.75]), self.instance))
                self.instance += 1
        if not rows:
            return Vehicles.empty()
        r = np.array(rows)
        return Vehicles(r[:, 0], r[:, 1], r[:, 2], r[:, 3:6], r[:, 6], r[:, 7].astype(np.int64), np.zeros(len(r)))

    def pedestrians(self, duration: float) -> Vehicles:
        """Walkers on the pavements, in both directions at 0.8–1.6 m/s."""
        cfg, rng = self.cfg, self.rng
        length = self.s_hi - self.s_lo
        n = rng.poisson(cfg.pedestrians_per_100m * (length + 2.0 * duration) / 100.0)
        if n == 0:
            return Vehicles.empty()
        side = rng.integers(0, 2, n)
        speed = rng.uniform(*cfg.walking_speed, n) * rng.choice([-1.0, 1.0], n)
        s0 = rng.uniform(self.s_lo - 2.0 * duration, self.s_hi + 2.0 * duration, n)
        w = np.array([float(self.w(s, sd)) for s, sd in zip(s0, side, strict=True)])
        ws = np.array([float(self.ws(s, sd)) for s, sd in zip(s0, side, strict=True)])
        d = np.where(side == 0, 1.0, -1.0) * (w + np.maximum(ws * rng.uniform(0.35, 0.7, n), 1.0))
        h = cfg.kerb_height - 0.02 * w + 0.01 * ws
        dims = np.c_[rng.uniform(0.3, 0.4, n), rng.uniform(0.45, 0.6, n), rng.uniform(1.55, 1.9, n)]
        instance = np.arange(self.instance, self.instance + n)
        self.instance += n
        return Vehicles(s0, speed, d, dims, rng.uniform(0.2, 0.5, n), instance, h)


def build_world(Q: np.ndarray, duration: float, seed: int, cfg: WorldConfig, sensor: SensorConfig) -> World:
    """The world around sensor poses ``Q`` (N, 4, 4), for a drive of ``duration`` seconds.

    Geometry is made only within ``sensor.max_range`` of the trajectory's path, so long
    trajectories cost in proportion to their length.
    """
    path = build_path(Q, sensor.mount_height, cfg.extension)
    length = float(path.s[-1] - cfg.extension)
    rng = np.random.default_rng([seed, 3])
    margin = min(sensor.max_range + 10.0, cfg.extension)
    builder = _Builder(path, cfg, rng, (-margin, length + margin))
    builder.populate()
    static = builder.meshes()
    vehicles = builder.vehicles(duration)
    pedestrians = builder.pedestrians(duration)
    return World(static, path, vehicles, pedestrians)
