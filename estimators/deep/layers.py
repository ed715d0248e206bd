"""Point-cloud layers of PointNet++ and FlowNet3D as batched PyTorch operations.

Conventions: coordinates ``xyz`` are (B, N, 3) float tensors in metres; per-point features are
channels-last (B, N, C).

Index selection (FPS, ball query, kNN) has two implementations of the same definitions:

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

Set abstraction and flow embedding compute their first MLP layer without building the grouped
input: a ``Linear`` of a concatenation ``[offsets, features]`` is the sum of a ``Linear`` of each
part, so the feature part is computed once per *point* and gathered (once) for every group
member, and only the 3 (or 4) offset channels are computed per member. At inference the MLP runs
in blocks that stay in cache (:meth:`SharedMLP.pool_groups`), and :func:`fold_batchnorm` merges
batch norm into the weights. The result is the same up to float rounding; ``backend="torch"`` on
the modules keeps the previous implementation (tensor ball query / kNN, concatenated group
features) as the reference.
"""

from __future__ import annotations

import copy
import itertools
import math
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
from torch import nn

_CHUNK_ELEMENTS = 1 << 24
"""Largest (B · S · N) distance block computed at once by the tensor ball query / kNN (64 MiB of float32)."""

INDEX_BACKENDS = ("auto", "torch", "kdtree")
"""Ball query / kNN: ``auto`` = ``kdtree`` for CPU tensors, ``torch`` otherwise."""
MODULE_BACKENDS = ("auto", "torch")
"""Set abstraction / flow embedding: ``auto`` (fast grouping, CPU index selection for CPU tensors) or
``torch`` (the previous implementation: tensor ball query / kNN, concatenated group features)."""


# --- threads ------------------------------------------------------------------------------------

_THREADS_AT_IMPORT = torch.get_num_threads()
_threads_configured = False


def available_cpus() -> int:
    """CPUs this process may use: its affinity mask, limited by a cgroup (v2 or v1) CPU quota."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    quotas = [("/sys/fs/cgroup/cpu.max", None), ("/sys/fs/cgroup/cpu/cpu.cfs_quota_us", "/sys/fs/cgroup/cpu/cpu.cfs_period_us")]
    for quota_file, period_file in quotas:
        try:
            if period_file is None:
                quota, period = Path(quota_file).read_text().split()[:2]
            else:
                quota, period = Path(quota_file).read_text().strip(), Path(period_file).read_text().strip()
            if quota not in ("max", "-1") and int(period) > 0:
                n = min(n, max(1, math.ceil(int(quota) / int(period))))
            break
        except (OSError, ValueError):
            continue
    return max(1, n)


def configure_threads() -> int:
    """Set torch's CPU threads once per process: intra-op at most :func:`available_cpus`, inter-op 1.

    torch's default intra-op count is the machine's cores, which in a container limited by a CPU
    quota or an affinity mask oversubscribes the CPUs it may use; it is lowered to those. It is
    never raised, and left alone when the user chose it: ``OMP_NUM_THREADS`` or ``MKL_NUM_THREADS``
    is set, or ``torch.set_num_threads`` changed it after this module was imported. Returns the
    intra-op thread count in force.
    """
    global _threads_configured
    if not _threads_configured:
        _threads_configured = True
        chosen = any(os.environ.get(v) for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"))
        if not chosen and torch.get_num_threads() == _THREADS_AT_IMPORT:
            n = available_cpus()
            if torch.get_num_threads() > n:
                torch.set_num_threads(n)
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:  # already set, or inter-op work has started: keep what is there
            pass
    return torch.get_num_threads()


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


def _flat_index(idx: torch.Tensor, n: int) -> torch.Tensor:
    """Indices (B, ...) into rows of a (B, n, C) table → one flat index vector into its (B·n, C) view."""
    B = idx.shape[0]
    offsets = torch.arange(0, B * n, n, device=idx.device).view((B,) + (1,) * (idx.dim() - 1))
    return (idx + offsets).reshape(-1)


def _gather_rows(table: torch.Tensor, flat: torch.Tensor) -> torch.Tensor:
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


# --- shared MLP ---------------------------------------------------------------------------------

_workers: tuple[int, int, ThreadPoolExecutor] | None = None


def _block_workers(n: int) -> ThreadPoolExecutor:
    """``n`` threads (kept for the process, remade after a fork) in which torch runs single-threaded."""
    global _workers
    if _workers is None or _workers[:2] != (os.getpid(), n):
        if _workers is not None and _workers[0] == os.getpid():
            _workers[2].shutdown(wait=False)
        pool = ThreadPoolExecutor(n, thread_name_prefix="kittiodom-mlp", initializer=torch.set_num_threads, initargs=(1,))
        _workers = (os.getpid(), n, pool)
    return _workers[2]



class SharedMLP(nn.Module):
    """PointNet shared MLP on channels-last maps (..., C): per width a 1x1 convolution (a
    ``Linear`` on the last axis, the same operation without im2col), ``BatchNorm`` over every
    position and ``ReLU``. After :func:`fold_batchnorm` each ``BatchNorm`` is merged into the
    ``Linear`` before it (``folded``; inference only)."""

    def __init__(self, in_channels: int, widths: tuple[int, ...] | list[int]):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for w in widths:
            layers += [nn.Linear(c, w, bias=False), nn.BatchNorm1d(w), nn.ReLU(inplace=True)]
            c = w
        self.layers = nn.ModuleList(layers)
        self.folded = False

    POOL_ROWS = 4096
    """Rows (group members) per block of :meth:`pool_groups` at inference."""

    @property
    def first(self) -> nn.Linear:
        """The first ``Linear`` (its input is the grouped description of each member)."""
        return self.layers[0]

    def train(self, mode: bool = True) -> SharedMLP:
        if mode and self.folded:
            raise RuntimeError("this model's batch norm is folded into its weights (inference only); train the original")
        return super().train(mode)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        for layer in self.layers:
            x = layer(x)
        return x.view(*shape, x.shape[-1])

    def _batch_statistics(self) -> bool:
        return any(isinstance(m, nn.modules.batchnorm._BatchNorm) and (m.training or m.running_mean is None)
                   for m in self.layers)

    def pool(self, h: torch.Tensor, k: int) -> torch.Tensor:
        """Max over groups of ``k`` rows of the layers after the first ``Linear``.

        ``h`` (G·k, width) is the first ``Linear``'s output for G groups of ``k`` members; returns
        (G, C_out). The last ``ReLU`` is applied after the max (ReLU is monotonic, so the result
        is the same, on k times fewer values).
        """
        rest = list(self.layers[1:])
        last_relu = bool(rest) and isinstance(rest[-1], nn.ReLU)
        for layer in rest[:-1] if last_relu else rest:
            h = layer(h)
        h = h.view(-1, k, h.shape[-1])
        # amax needs no argmax indices, but its backward is several passes over h; max's is one scatter
        h = h.max(dim=1).values if torch.is_grad_enabled() and h.requires_grad else h.amax(dim=1)
        return torch.relu(h) if last_relu else h

    def pool_groups(self, first: Callable[[int, int], torch.Tensor], groups: int, k: int) -> torch.Tensor:
        """:meth:`pool` of ``first(g0, g1)`` (the first ``Linear``'s output for groups g0..g1−1), (groups, C_out).

        Without batch statistics (eval mode, or folded) the groups go through in blocks of about
        ``POOL_ROWS`` rows: every intermediate stays small (in cache, and its memory is reused
        instead of freshly mapped). Batch norm in training mode needs all rows at once. At
        inference on CPU the blocks are shared out to ``torch.get_num_threads()`` worker threads
        running torch single-threaded (:func:`_block_workers`): no thread waits for the others
        after every operation, which on a busy machine costs a scheduling delay each time.
        """
        step = groups if self._batch_statistics() else max(1, self.POOL_ROWS // k)
        if step >= groups:
            return self.pool(first(0, groups), k)
        blocks = [(g0, min(groups, g0 + step)) for g0 in range(0, groups, step)]
        threads = torch.get_num_threads()
        if threads > 1 and not torch.is_grad_enabled() and self.first.weight.device.type == "cpu":

            inference = torch.is_inference_mode_enabled()

            def block(bounds: tuple[int, int]) -> torch.Tensor:
                with torch.inference_mode(inference), torch.no_grad():  # grad modes are per thread
                    return self.pool(first(*bounds), k)

            return torch.cat(list(_block_workers(threads).map(block, blocks)))
        return torch.cat([self.pool(first(g0, g1), k) for g0, g1 in blocks])


def shared_mlp(in_channels: int, widths: tuple[int, ...] | list[int]) -> SharedMLP:
    """A :class:`SharedMLP` of the given widths."""
    return SharedMLP(in_channels, widths)


def _linear_part(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """``x @ weight.T (+ bias)`` on the last axis (a column slice of a ``Linear``'s weight)."""
    return nn.functional.linear(x, weight, bias)


def _check_module_backend(backend: str) -> str:
    if backend not in MODULE_BACKENDS:
        raise ValueError(f"unknown layer backend {backend!r} (one of {', '.join(MODULE_BACKENDS)})")
    return backend


# --- set abstraction and flow embedding --------------------------------------------------------------


class SetAbstraction(nn.Module):
    """PointNet++ set abstraction: FPS centres, ball-query groups, shared MLP, max pool.

    Input: ``xyz`` (B, N, 3) and optional ``features`` (B, N, C). Output: the ``npoint`` centres
    (B, npoint, 3) and their features (B, npoint, mlp[-1]). Each group member is described by
    its offset from the centre in metres, followed by its input features.
    """

    def __init__(
        self, npoint: int, radius: float, nsample: int, in_channels: int, mlp: tuple[int, ...], backend: str = "auto"
    ):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.in_channels = in_channels
        self.mlp = shared_mlp(in_channels + 3, mlp)
        self.out_channels = mlp[-1]
        self.backend = _check_module_backend(backend)

    def select(self, xyz: torch.Tensor, fps_ordered: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Index selection only: the centres (B, npoint, 3) and their ball-query groups (B, npoint, nsample).

        ``fps_ordered``: ``xyz`` is itself a farthest-point-sampling sequence from its first point
        (another set abstraction's centres), so its FPS is the prefix ``0..npoint−1`` and is not
        computed: at every step the point the larger sampling chose is in the subset, and every
        other candidate comes after it in the subset's order, ties included.
        """
        if fps_ordered and self.npoint <= xyz.shape[1]:
            centres = xyz[:, : self.npoint]
        else:
            centres = index_points(xyz, farthest_point_sample(xyz, self.npoint))
        return centres, ball_query(xyz, centres, self.radius, self.nsample)

    def forward(
        self,
        xyz: torch.Tensor,
        features: torch.Tensor | None = None,
        fps_ordered: bool = False,
        selection: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``fps_ordered`` as for :meth:`select`; ``selection``: its result, if already computed."""
        if self.backend == "torch":
            return self._forward_reference(xyz, features)
        B, N, _ = xyz.shape
        centres, group = selection if selection is not None else self.select(xyz, fps_ordered)
        S, K = self.npoint, self.nsample
        flat = _flat_index(group, N)
        offsets = (_gather_rows(xyz, flat).view(B, S, K, 3) - centres.unsqueeze(2)).view(-1, 3)
        lin = self.mlp.first
        w_xyz = lin.weight[:, :3]
        per_point = None
        if features is not None:  # the features' part of the first Linear, once per point: (B·N, width)
            per_point = _linear_part(features, lin.weight[:, 3:], lin.bias).reshape(B * N, -1)

        def first(g0: int, g1: int) -> torch.Tensor:
            rows = slice(g0 * K, g1 * K)
            if per_point is None:
                return _linear_part(offsets[rows], w_xyz, lin.bias)
            h = per_point.index_select(0, flat[rows])
            return h.addmm_(offsets[rows].to(h.dtype), w_xyz.t().to(h.dtype))

        return centres, self.mlp.pool_groups(first, B * S, K).view(B, S, -1)

    def _forward_reference(self, xyz: torch.Tensor, features: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        centres = index_points(xyz, farthest_point_sample(xyz, self.npoint))
        group = ball_query(xyz, centres, self.radius, self.nsample, backend="torch")
        grouped = index_points(xyz, group) - centres.unsqueeze(2)
        if features is not None:
            grouped = torch.cat([grouped.to(features.dtype), index_points(features, group)], dim=-1)
        return centres, self.mlp(grouped).max(dim=2).values


def _cosine_normalize(f: torch.Tensor, eps: float) -> torch.Tensor:
    """``f / max(‖f‖, eps)`` on the last axis (``torch.nn.functional.cosine_similarity``'s normalization)."""
    return f / torch.linalg.vector_norm(f, dim=-1, keepdim=True).clamp_min(eps)


class FlowEmbedding(nn.Module):
    """FlowNet3D flow embedding with kNN grouping and a cosine feature distance.

    For every point ``i`` of frame 1 take its ``k`` nearest points ``j`` of frame 2 (by
    position). Each pair is described by ``[x2_j − x1_i, 1 − cos(f1_i, f2_j)]`` (``corr="cosine"``,
    FlowNet3D's ``cosine_dist``) or additionally by both feature vectors
    ``[x2_j − x1_i, 1 − cos(f1_i, f2_j), f1_i, f2_j]`` (``corr="cosine_concat"``, the default),
    passed through a shared MLP and max-pooled over the ``k`` neighbours: (B, S1, mlp[-1]).

    With ``position`` the source point's own coordinates ``x1_i`` (metres) are appended to every
    pair. Set-abstraction features hold only offsets relative to their centres, so without them no
    later layer knows *where* a displacement happens, and a rotation (displacement ∝ position)
    cannot be told apart from its mirror image.
    """

    CORRELATIONS = ("cosine", "cosine_concat")
    EPS = 1e-6

    def __init__(
        self,
        k: int,
        in_channels: int,
        mlp: tuple[int, ...],
        corr: str = "cosine_concat",
        position: bool = True,
        backend: str = "auto",
    ):
        super().__init__()
        if corr not in self.CORRELATIONS:
            raise ValueError(f"flow embedding correlation must be one of {self.CORRELATIONS}, not {corr!r}")
        self.k, self.corr, self.position = k, corr, position
        self.in_channels = in_channels
        c_in = 3 + 1 + (2 * in_channels if corr == "cosine_concat" else 0) + (3 if position else 0)
        self.mlp = shared_mlp(c_in, mlp)
        self.out_channels = mlp[-1]
        self.backend = _check_module_backend(backend)

    def forward(self, xyz1: torch.Tensor, f1: torch.Tensor, xyz2: torch.Tensor, f2: torch.Tensor) -> torch.Tensor:
        if self.backend == "torch":
            return self._forward_reference(xyz1, f1, xyz2, f2)
        B, S, _ = xyz1.shape
        N2, K, C = xyz2.shape[1], self.k, self.in_channels
        _, idx = knn(xyz2, xyz1, K)
        flat = _flat_index(idx, N2)
        offsets = _gather_rows(xyz2, flat).view(B, S, K, 3) - xyz1.unsqueeze(2)
        # cosine of every (i, j) pair by one batched product of unit vectors (float32, as cosine_similarity
        # under autocast), then the k neighbours' entries
        with torch.autocast(device_type=f1.device.type, enabled=False):
            unit1, unit2 = _cosine_normalize(f1.float(), self.EPS), _cosine_normalize(f2.float(), self.EPS)
            distance = 1.0 - torch.bmm(unit1, unit2.transpose(1, 2)).gather(2, idx)
            pair = torch.cat([offsets.float(), distance.unsqueeze(-1)], dim=-1).view(-1, 4)
        lin = self.mlp.first
        w = lin.weight
        per_source = per_target = None  # first-Linear terms of f1_i, x1_i and the bias (B·S, width); of f2_j (B·N2, width)
        bias = lin.bias
        if self.corr == "cosine_concat":
            per_source = _linear_part(f1, w[:, 4 : 4 + C], bias)
            per_target = _linear_part(f2, w[:, 4 + C : 4 + 2 * C]).reshape(B * N2, -1)
            bias = None
        if self.position:
            at_source = _linear_part(xyz1.to(w.dtype), w[:, -3:], bias)
            per_source = at_source if per_source is None else per_source + at_source
            bias = None
        if per_source is not None:
            per_source = per_source.reshape(B * S, -1)

        def first(g0: int, g1: int) -> torch.Tensor:
            rows = slice(g0 * K, g1 * K)
            if per_target is None:
                h = _linear_part(pair[rows].to(w.dtype), w[:, :4], bias)
            else:
                h = per_target.index_select(0, flat[rows])
                h.addmm_(pair[rows].to(h.dtype), w[:, :4].t().to(h.dtype))
            if per_source is not None:
                h.view(g1 - g0, K, -1).add_(per_source[g0:g1].unsqueeze(1).to(h.dtype))
            return h

        return self.mlp.pool_groups(first, B * S, K).view(B, S, -1)

    def _forward_reference(self, xyz1: torch.Tensor, f1: torch.Tensor, xyz2: torch.Tensor, f2: torch.Tensor) -> torch.Tensor:
        _, idx = knn(xyz2, xyz1, self.k, backend="torch")
        offsets = (index_points(xyz2, idx) - xyz1.unsqueeze(2)).to(f1.dtype)
        g2 = index_points(f2, idx)
        f1e = f1.unsqueeze(2).expand_as(g2)
        distance = 1.0 - nn.functional.cosine_similarity(f1e, g2, dim=-1, eps=self.EPS).unsqueeze(-1)
        parts = [offsets, distance.to(f1.dtype)]
        if self.corr == "cosine_concat":
            parts += [f1e, g2]
        if self.position:
            parts.append(xyz1.unsqueeze(2).expand(-1, -1, self.k, -1).to(f1.dtype))
        return self.mlp(torch.cat(parts, dim=-1)).max(dim=2).values


# --- inference helpers ----------------------------------------------------------------------------


def set_backend(module: nn.Module, backend: str) -> nn.Module:
    """Set the ``backend`` of every set abstraction / flow embedding inside ``module``; returns it."""
    _check_module_backend(backend)
    for m in module.modules():
        if isinstance(m, (SetAbstraction, FlowEmbedding)):
            m.backend = backend
    return module


@torch.no_grad()
def _fold(linear: nn.Linear, bn: nn.BatchNorm1d) -> nn.Linear:
    scale = bn.weight.double() / torch.sqrt(bn.running_var.double() + bn.eps)
    bias = bn.bias.double() - bn.running_mean.double() * scale
    if linear.bias is not None:
        bias = bias + linear.bias.double() * scale
    out = nn.Linear(linear.in_features, linear.out_features, bias=True, device=linear.weight.device,
                    dtype=linear.weight.dtype)
    out.weight.copy_((linear.weight.double() * scale[:, None]).to(linear.weight.dtype))
    out.bias.copy_(bias.to(linear.weight.dtype))
    return out


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """An eval-mode copy of ``model`` in which every ``BatchNorm1d`` of a :class:`SharedMLP` is merged
    into the ``Linear`` before it (inference: ``y = W'x + b'`` with ``W' = γ/σ · W`` and
    ``b' = β − γ μ/σ``, σ = √(running_var + eps), computed in float64).

    The outputs equal the eval-mode model's to float rounding. The copy is for inference only: its
    state dict has other keys, and switching it to training mode raises ``RuntimeError``.
    ``model`` itself is unchanged.
    """
    folded = copy.deepcopy(model).eval()
    for m in folded.modules():
        if not isinstance(m, SharedMLP) or m.folded:
            continue
        layers: list[nn.Module] = []
        src = list(m.layers)
        i = 0
        while i < len(src):
            if isinstance(src[i], nn.Linear) and i + 1 < len(src) and isinstance(src[i + 1], nn.BatchNorm1d):
                layers.append(_fold(src[i], src[i + 1]))
                i += 2
            else:
                layers.append(src[i])
                i += 1
        m.layers = nn.ModuleList(layers)
        m.folded = True
    return folded
