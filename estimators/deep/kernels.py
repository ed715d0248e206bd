"""Index selection of PointNet++ and FlowNet3D: farthest point sampling, ball query, kNN.

Conventions: coordinates ``xyz`` are (B, N, 3) float tensors in metres; per-point features are
channels-last (B, N, C). Two implementations of the same definitions:

- ``torch``: batched tensor operations, the same code on CPU and CUDA. Squared distances are
  ``|a|² + |b|² − 2a·b`` in float32 (one matrix product), so a point within ~3e-4 m² of a ball's
  border at 50 m from the origin, or a near-tie between neighbours, may be decided differently
  from exact arithmetic. FPS is a tensor loop (one step per sampled point).
- CPU methods (``backend="auto"`` for CPU tensors): ball query by a KD-tree dual search
  (``scipy.spatial.cKDTree.sparse_distance_matrix``) and kNN by ``cKDTree.query``, both decided
  by exact float64 distances; FPS by a NumPy loop over buckets of points (all clouds of a call at
  once, skipping buckets a step cannot change) or ``fpsample`` for small calls. They equal the
  brute-force definitions, ties included (``tests/test_deep_fast.py``).

Either way index selection runs with autocast disabled, so mixed precision never changes which
points are chosen.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch

_CHUNK_ELEMENTS = 1 << 24
"""Largest (B · S · N) distance block computed at once by the tensor ball query / kNN (64 MiB of float32)."""

INDEX_BACKENDS = ("auto", "torch", "kdtree")
"""Ball query / kNN: ``auto`` = ``kdtree`` for CPU tensors, ``torch`` otherwise."""


# --- distances and gathering ---------------------------------------------------------------------


def square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distances (B, S, N) between ``a`` (B, S, 3) and ``b`` (B, N, 3), float32.

    Uses ``|a|² + |b|² − 2 a·b`` (one matrix product), clamped at 0; its absolute error is about
    1e-7 · |x|², i.e. ~3e-4 m² for points 50 m from the origin.
    """
    with torch.autocast(device_type=a.device.type, enabled=False):
        a = a.float()
        b = b.float()
        d = (a * a).sum(-1, keepdim=True) + (b * b).sum(-1).unsqueeze(1)
        return torch.baddbmm(d, a, b.transpose(1, 2), alpha=-2.0).clamp_min_(0.0)


def index_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather ``points`` (B, N, C) at ``idx`` (B, ...) → (B, ..., C); differentiable in ``points``."""
    B = points.shape[0]
    batch = torch.arange(B, device=points.device).view((B,) + (1,) * (idx.dim() - 1))
    return points[batch, idx]


def flat_index(idx: torch.Tensor, n: int) -> torch.Tensor:
    """Indices (B, ...) into rows of a (B, n, C) table → one flat index vector into its (B·n, C) view."""
    B = idx.shape[0]
    offsets = torch.arange(0, B * n, n, device=idx.device).view((B,) + (1,) * (idx.dim() - 1))
    return (idx + offsets).reshape(-1)


def gather_rows(table: torch.Tensor, flat: torch.Tensor) -> torch.Tensor:
    """Rows ``flat`` of ``table`` (B, n, C) viewed as (B·n, C): (len(flat), C), one ``index_select``."""
    return table.reshape(-1, table.shape[-1]).index_select(0, flat)


# --- farthest point sampling -------------------------------------------------------------------


FPS_BACKENDS = ("auto", "torch", "fpsample", "bucket")
_BUCKET = 64
"""Points per bucket of the ``bucket`` FPS."""
_BUCKET_MIN_POINTS = 16384
"""``auto`` uses the ``bucket`` FPS on CPU when a call has at least this many points (B·N), else fpsample
(its time grows with B·N, the bucket loop's mostly with the number of steps)."""


def _morton(q: np.ndarray) -> np.ndarray:
    """Z-order codes of integer grid coordinates (..., 3) in [0, 1024)."""
    code = np.zeros(q.shape[:-1], np.int64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[..., axis] >> bit) & 1) << (3 * bit + axis)
    return code


def _fps_bucket(pts: np.ndarray, npoint: int, start: int) -> np.ndarray:
    """Vanilla FPS of float32 clouds (C, N, 3), all clouds in one loop, skipping buckets it cannot change.

    The points are cut into buckets of :data:`_BUCKET` consecutive points in Z order. A step's new
    sample can only lower the nearest distance of points nearer to it than their current one; a
    bucket whose bounding box is (with a 1e-5 relative margin, far above float32 rounding) farther
    than its largest current distance is skipped. Updated distances use the float32 arithmetic of
    the tensor loop (``(dx² + dy²) + dz²``) and every bucket keeps its largest distance with the
    lowest index attaining it, so the result is the vanilla one, first index on ties.
    """
    C, N, _ = pts.shape
    lo_all, hi_all = pts.min(1, keepdims=True), pts.max(1, keepdims=True)
    q = ((pts - lo_all) / np.maximum(hi_all - lo_all, 1e-12) * 1023).astype(np.int64).clip(0, 1023)
    order = np.argsort(_morton(q), axis=1, kind="stable")
    nb = -(-N // _BUCKET)
    pad = nb * _BUCKET - N
    order = np.concatenate([order, np.full((C, pad), N, np.int64)], 1).reshape(C, nb, _BUCKET)
    order.sort(axis=2)  # each bucket in index order (padding, index N, last)
    padded = order == N
    take = np.where(padded, 0, order).reshape(C, -1)
    # the buckets of all clouds along one axis: coordinates (C·nb, 3, bucket); boxes as (3, C, nb)
    coords = np.stack([np.take_along_axis(pts[..., a], take, 1).reshape(C * nb, _BUCKET) for a in range(3)], 1)
    inside = ~padded.reshape(C * nb, 1, _BUCKET)
    lo = np.where(inside, coords, np.inf).min(2).astype(np.float32).reshape(C, nb, 3).transpose(2, 0, 1).copy()
    hi = np.where(inside, coords, -np.inf).max(2).astype(np.float32).reshape(C, nb, 3).transpose(2, 0, 1).copy()
    near = np.where(padded, np.float32(-1.0), np.float32(np.inf)).astype(np.float32).reshape(C * nb, _BUCKET)
    order = order.reshape(C * nb, _BUCKET)
    bmax = np.full(C * nb, np.inf, np.float32)  # per bucket: largest distance, and the lowest index with it
    bfirst = order[:, 0].copy()
    bmax_c, bfirst_c = bmax.reshape(C, nb), bfirst.reshape(C, nb)
    cloud_of = np.arange(C * nb) // nb
    flat_pts, base = pts.reshape(-1, 3), np.arange(C) * N
    out = np.empty((C, npoint), np.int64)
    cur = np.full(C, start, np.int64)
    shrink = np.float32(1.0 - 1e-5)
    never = np.iinfo(np.int64).max
    gap, other = np.empty((3, C, nb), np.float32), np.empty((3, C, nb), np.float32)
    for i in range(npoint):
        out[:, i] = cur
        p = flat_pts[base + cur]  # (C, 3)
        pc = p.T[:, :, None]
        np.subtract(lo, pc, out=gap)
        np.subtract(pc, hi, out=other)
        np.maximum(gap, other, out=gap)
        np.maximum(gap, 0, out=gap)
        np.multiply(gap, gap, out=gap)
        bound = (gap[0] + gap[1]) + gap[2]  # squared distance from p to each box
        act = np.flatnonzero(bound.reshape(-1) * shrink <= bmax)
        diff = coords[act] - p[cloud_of[act], :, None]
        diff *= diff
        d = np.minimum(near[act], (diff[:, 0] + diff[:, 1]) + diff[:, 2])
        near[act] = d
        arg = d.argmax(1)
        bmax[act] = d[np.arange(len(act)), arg]
        bfirst[act] = order[act, arg]
        cur = np.where(bmax_c == bmax_c.max(1, keepdims=True), bfirst_c, never).min(1)
    return out


@torch.no_grad()
def farthest_point_sample(xyz: torch.Tensor, npoint: int, start: int = 0, backend: str = "auto") -> torch.Tensor:
    """Indices (B, npoint) of iterative farthest point sampling, starting at point ``start``.

    Each next point is the one whose squared distance (float32) to the already chosen set is
    largest (the first such point on ties). ``backend``: ``torch`` (the tensor loop, any device),
    ``fpsample`` (``fpsample.fps_sampling``, the same vanilla FPS in C++, one cloud at a time; it
    keeps the last point on ties, so it runs on the reversed cloud), ``bucket`` (the same in NumPy,
    all clouds at once, skipping the buckets of points a step cannot change, see
    :func:`_fps_bucket`) or ``auto`` (for CPU tensors bucket when the call has at least 16384
    points, else fpsample; torch otherwise). All give the same indices. Raises ``ValueError`` if
    ``npoint`` exceeds the points.
    """
    B, N, _ = xyz.shape
    if npoint > N:
        raise ValueError(f"cannot sample {npoint} points from a cloud of {N}")
    if backend not in FPS_BACKENDS:
        raise ValueError(f"unknown FPS backend {backend!r} (one of {', '.join(FPS_BACKENDS)})")
    if backend == "auto":
        if xyz.device.type != "cpu":
            backend = "torch"
        else:
            backend = "bucket" if B * N >= _BUCKET_MIN_POINTS and N > _BUCKET else "fpsample"
    if backend in ("fpsample", "bucket"):
        pts = np.ascontiguousarray(xyz.detach().float().cpu().numpy())
        if backend == "bucket":
            return torch.from_numpy(_fps_bucket(pts, npoint, start)).to(xyz.device)
        import fpsample

        # fpsample takes the *last* point on ties: run it on the reversed cloud for the first
        rev = np.ascontiguousarray(pts[:, ::-1])
        rows = [N - 1 - fpsample.fps_sampling(rev[b], npoint, start_idx=N - 1 - start).astype(np.int64) for b in range(B)]
        return torch.from_numpy(np.stack(rows)).to(xyz.device)
    with torch.autocast(device_type=xyz.device.type, enabled=False):
        xyz = xyz.float()
        out = torch.empty(B, npoint, dtype=torch.long, device=xyz.device)
        nearest = torch.full((B, N), float("inf"), device=xyz.device)
        farthest = torch.full((B,), start, dtype=torch.long, device=xyz.device)
        batch = torch.arange(B, device=xyz.device)
        for i in range(npoint):
            out[:, i] = farthest
            centre = xyz[batch, farthest].unsqueeze(1)
            torch.minimum(nearest, ((xyz - centre) ** 2).sum(-1), out=nearest)
            farthest = nearest.argmax(-1)
    return out


# --- ball query and kNN ---------------------------------------------------------------------------


def _index_backend(backend: str, t: torch.Tensor) -> str:
    if backend not in INDEX_BACKENDS:
        raise ValueError(f"unknown index backend {backend!r} (one of {', '.join(INDEX_BACKENDS)})")
    if backend == "auto":
        return "kdtree" if t.device.type == "cpu" else "torch"
    return backend


def _chunks(B: int, S: int, N: int) -> int:
    return max(1, _CHUNK_ELEMENTS // max(1, B * N))


def _as_float64(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float64)


def _flatten_lists(lists) -> tuple[np.ndarray, np.ndarray]:
    """``query_ball_point`` lists → (row of each entry, entry), both int64, rows in order."""
    lengths = np.fromiter(map(len, lists), dtype=np.int64, count=len(lists))
    flat = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64, count=int(lengths.sum()))
    return np.repeat(np.arange(len(lists)), lengths), flat


def _exact_d2(pts: np.ndarray, queries: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Squared distances in float64 between ``queries[rows]`` and ``pts[cols]`` (the reference arithmetic)."""
    diff = pts[cols] - queries[rows]
    return (diff * diff).sum(-1)


_PARALLEL_QUERIES = 20000
"""kNN queries per cloud from which the KD-tree search uses torch's intra-op thread count as workers."""

_SLACK = 1e-9
"""Relative widening of KD-tree search radii; candidates are then decided by exact float64 distances."""


def _tree(pts: np.ndarray):
    from scipy.spatial import cKDTree

    return cKDTree(pts, leafsize=16, balanced_tree=False, compact_nodes=False)


def _nearest_exact(tree, pts: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Index of the point of ``pts`` (the tree's) nearest to each query, by exact float64 distances,
    the lowest index on ties."""
    near, _ = tree.query(queries, k=1)
    lists = tree.query_ball_point(queries, near * (1 + _SLACK) + _SLACK, return_sorted=True)
    rows, cols = _flatten_lists(lists)
    d2 = _exact_d2(pts, queries, rows, cols)
    best = np.full(len(queries), np.inf)
    np.minimum.at(best, rows, d2)
    hit = d2 == best[rows]
    first = np.full(len(queries), len(pts), np.int64)
    np.minimum.at(first, rows[hit], cols[hit])
    return first


def _ball_pairs(pts: np.ndarray, cen: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, object]:
    """All (centre, point) index pairs with exact float64 squared distance ``< radius²``, sorted by
    centre then point index, and the points' KD-tree.

    The pairs come from a dual-tree search (``sparse_distance_matrix``, no Python objects) with a
    slightly wider radius; its own float64 distance decides each pair except those within a
    relative 1e-9 of the border, whose distances are recomputed with the reference arithmetic.
    """
    tree = _tree(pts)
    found = _tree(cen).sparse_distance_matrix(tree, radius * (1 + _SLACK) + _SLACK, output_type="ndarray")
    i, j, v = found["i"].astype(np.int64), found["j"].astype(np.int64), found["v"]
    inside = v < radius
    border = np.flatnonzero(np.abs(v - radius) <= _SLACK * radius + _SLACK)
    if len(border):
        inside[border] = _exact_d2(pts, cen, i[border], j[border]) < radius * radius
    key = i[inside] * len(pts) + j[inside]
    key.sort()
    return key // len(pts), key % len(pts), tree


def _ball_query_kdtree(xyz: torch.Tensor, centres: torch.Tensor, radius: float, nsample: int) -> torch.Tensor:
    pts, cen = _as_float64(xyz), _as_float64(centres)
    B, S = cen.shape[:2]
    out = np.empty((B, S, nsample), np.int64)
    for b in range(B):
        rows, cols, tree = _ball_pairs(pts[b], cen[b], float(radius))
        counts = np.bincount(rows, minlength=S)
        starts = np.cumsum(counts) - counts
        head = np.empty(S, np.int64)
        filled = counts > 0
        head[filled] = cols[starts[filled]]
        if not filled.all():  # never for set abstraction, whose centres are points of the cloud
            head[~filled] = _nearest_exact(tree, pts[b], cen[b][~filled])
        rank = np.arange(len(rows)) - starts[rows]
        first = rank < nsample
        res = np.repeat(head[:, None], nsample, axis=1)
        res[rows[first], rank[first]] = cols[first]
        out[b] = res
    return torch.from_numpy(out).to(xyz.device)


def _ball_query_torch(xyz: torch.Tensor, centres: torch.Tensor, radius: float, nsample: int) -> torch.Tensor:
    B, N, _ = xyz.shape
    S = centres.shape[1]
    k = min(nsample, N)
    out = torch.empty(B, S, nsample, dtype=torch.long, device=xyz.device)
    step = _chunks(B, S, N)
    order = torch.arange(N, device=xyz.device, dtype=torch.int32)
    for s0 in range(0, S, step):
        d2 = square_distance(centres[:, s0 : s0 + step], xyz)
        key = torch.where(d2 < radius * radius, order, torch.tensor(N, dtype=torch.int32, device=xyz.device))
        first = key.topk(k, dim=-1, largest=False, sorted=True).values.long()
        head = first[..., :1]
        empty = head == N
        if bool(empty.any()):  # never for set abstraction, whose centres are points of the cloud
            head = torch.where(empty, d2.argmin(-1, keepdim=True), head)
        first = torch.where(first == N, head, first)
        if k < nsample:
            first = torch.cat([first, head.expand(-1, -1, nsample - k)], dim=-1)
        out[:, s0 : s0 + step] = first
    return out


@torch.no_grad()
def ball_query(
    xyz: torch.Tensor, centres: torch.Tensor, radius: float, nsample: int, backend: str = "auto"
) -> torch.Tensor:
    """Group indices (B, S, nsample) of points of ``xyz`` (B, N, 3) around ``centres`` (B, S, 3).

    PointNet++ semantics: the first ``nsample`` points in index order with squared distance
    ``< radius²``; when fewer are found the list is padded with the first one found; a centre
    with no point inside the ball gets its nearest point (all ``nsample`` slots).
    ``backend``: ``kdtree`` (exact float64 distances, computed on the CPU), ``torch`` (float32
    tensor operations, any device) or ``auto`` (kdtree for CPU tensors, torch otherwise).
    """
    if _index_backend(backend, xyz) == "kdtree":
        return _ball_query_kdtree(xyz, centres, radius, nsample)
    return _ball_query_torch(xyz, centres, radius, nsample)


def _knn_kdtree(xyz: torch.Tensor, queries: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    pts_all, q_all = _as_float64(xyz), _as_float64(queries)
    B, S = q_all.shape[:2]
    # scipy starts its worker threads on every call: worth it only for many queries
    workers = max(1, torch.get_num_threads()) if S >= _PARALLEL_QUERIES else 1
    idx = np.empty((B, S, k), np.int64)
    d2 = np.empty((B, S, k), np.float64)
    rows = np.repeat(np.arange(S), k)
    for b in range(B):
        _, i = _tree(pts_all[b]).query(q_all[b], k=k, workers=workers)
        i = np.asarray(i, np.int64).reshape(S, k)
        d = _exact_d2(pts_all[b], q_all[b], rows, i.reshape(-1)).reshape(S, k)
        order = np.lexsort((i, d), axis=-1)  # nearest first, the lower index on exact ties
        idx[b] = np.take_along_axis(i, order, -1)
        d2[b] = np.take_along_axis(d, order, -1)
    return torch.from_numpy(d2).float().to(xyz.device), torch.from_numpy(idx).to(xyz.device)


@torch.no_grad()
def knn(xyz: torch.Tensor, queries: torch.Tensor, k: int, backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest points of ``xyz`` (B, N, 3) to each of ``queries`` (B, S, 3).

    Returns squared distances (float32) and indices, both (B, S, k), nearest first.
    ``backend`` as for :func:`ball_query`.
    """
    B, N, _ = xyz.shape
    if k > N:
        raise ValueError(f"cannot take {k} nearest neighbours among {N} points")
    if _index_backend(backend, xyz) == "kdtree":
        return _knn_kdtree(xyz, queries, k)
    S = queries.shape[1]
    step = _chunks(B, S, N)
    dists, idxs = [], []
    for s0 in range(0, S, step):
        d, i = square_distance(queries[:, s0 : s0 + step], xyz).topk(k, dim=-1, largest=False, sorted=True)
        dists.append(d)
        idxs.append(i)
    return torch.cat(dists, 1), torch.cat(idxs, 1)
