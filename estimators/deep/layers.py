"""The nn modules of PointNet++ and FlowNet3D: shared MLP, set abstraction, flow embedding.

Conventions: coordinates ``xyz`` are (B, N, 3) float tensors in metres; per-point features are
channels-last (B, N, C). Index selection (FPS, ball query, kNN) is :mod:`kittiodom.estimators.deep.kernels`.

Set abstraction and flow embedding compute their first MLP layer without building the grouped
input: a ``Linear`` of a concatenation ``[offsets, features]`` is the sum of a ``Linear`` of each
part, so the feature part is computed once per *point* and gathered (once) for every group
member, and only the 3 (or 4) offset channels are computed per member. At inference the MLP runs
in blocks that stay in cache (:meth:`SharedMLP.pool_groups`), and
:func:`~kittiodom.estimators.deep.runtime.fold_batchnorm` merges batch norm into the weights.
A sparse ball repeats its first member to fill its ``nsample`` slots, and the copies give the same
rows through every layer; set abstraction computes each distinct member once (:class:`Members`),
with batch norm's statistics weighted by the copies (:class:`WeightedBatchNorm`) and the max over
each group's rows. The result equals the direct definition (``tests/deep_reference.py``) up to
float rounding, gradients and batch-norm running statistics included.
"""

from __future__ import annotations

import bisect
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import torch
from torch import nn

from kittiodom.estimators.deep.kernels import ball_query, farthest_point_sample, flat_index, gather_rows, index_points, knn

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



class Members:
    """The distinct members of ``G`` groups of ``k`` slots, in the groups' order.

    ``rows`` (U,): each distinct member's position in the (G·k) slots; ``heavy`` (H,): the rows of
    the first members that also fill the slots repeating them, ``extra`` (H,): how many such slots;
    ``segment`` (U,): a row's group; ``starts``: the first row of every group and U at the end
    (G + 1 ints); ``slots``: G·k.
    """

    def __init__(self, group: torch.Tensor):
        """``group`` (..., k): member indices per group; slots equal to a group's first index are
        its copies (a ball query's padding), every other slot is kept as it is."""
        k = group.shape[-1]
        idx = group.reshape(-1, k)
        keep = idx != idx[:, :1]
        keep[:, 0] = True
        self.k, self.slots = k, idx.numel()
        self.rows = keep.view(-1).nonzero().squeeze(1)
        lengths = keep.sum(1)
        starts = torch.zeros(len(idx) + 1, dtype=torch.long, device=group.device)
        torch.cumsum(lengths, 0, out=starts[1:])
        self.heavy = starts[:-1][lengths < k]
        self.extra = (k - lengths[lengths < k]).float()
        self.segment = torch.div(self.rows, k, rounding_mode="floor")
        self.starts = starts.tolist()

    @property
    def groups(self) -> int:
        return len(self.starts) - 1

    def blocks(self, rows: int) -> list[tuple[int, int]]:
        """Consecutive group ranges (g0, g1) of at most ``rows`` distinct members each (or of one group)."""
        out, g0, G = [], 0, self.groups
        while g0 < G:
            g1 = bisect.bisect_right(self.starts, self.starts[g0] + rows, g0 + 1, G + 1) - 1
            g1 = max(g1, g0 + 1)
            out.append((g0, g1))
            g0 = g1
        return out


if hasattr(torch.amp, "custom_fwd"):
    _float32_in_cuda_autocast = torch.amp.custom_fwd(device_type="cuda", cast_inputs=torch.float32)
    _backward_in_cuda_autocast = torch.amp.custom_bwd(device_type="cuda")
else:  # torch < 2.4
    _float32_in_cuda_autocast = torch.cuda.amp.custom_fwd(cast_inputs=torch.float32)
    _backward_in_cuda_autocast = torch.cuda.amp.custom_bwd


class WeightedBatchNorm(torch.autograd.Function):
    """Batch norm with batch statistics over rows of which some stand for several identical rows
    (the same output, gradients, mean and variance as on the rows repeated).

    ``apply(x (U, C), heavy (H,), extra (H,), total, gamma (C), beta (C), eps)`` → (y (U, C),
    mean (C), biased variance (C)): row ``heavy[i]`` stands for ``1 + extra[i]`` rows, every other
    row for one, ``total`` rows in all (an int, U + Σ extra). Sums over all rows are torch's
    (cascaded) sums, plus the heavy rows' extra terms, in float32 at least (as native batch norm
    keeps float32 statistics of half-precision inputs; under CUDA autocast too).
    """

    @staticmethod
    @_float32_in_cuda_autocast
    def forward(ctx, x, heavy, extra, total, gamma, beta, eps):
        if total <= 1:
            raise ValueError(f"batch norm in training needs more than 1 value per channel, got {total}")
        dtype = torch.promote_types(x.dtype, torch.float32)
        xf, extra = x.to(dtype), extra.to(dtype)
        mean = (xf.sum(0) + extra @ xf.index_select(0, heavy)) / total
        d = xf - mean
        dd = d * d
        var = (dd.sum(0) + extra @ dd.index_select(0, heavy)) / total
        invstd = torch.rsqrt(var + eps)
        ctx.save_for_backward(d, heavy, extra, gamma, invstd)
        ctx.total, ctx.dtypes = total, (x.dtype, gamma.dtype, beta.dtype)
        ctx.mark_non_differentiable(mean, var)
        return torch.addcmul(beta.to(dtype), d, gamma.to(dtype) * invstd).to(x.dtype), mean, var

    @staticmethod
    @_backward_in_cuda_autocast
    def backward(ctx, dy, _mean, _var):
        d, heavy, extra, gamma, invstd = ctx.saved_tensors
        n, (x_dtype, gamma_dtype, beta_dtype) = ctx.total, ctx.dtypes
        dy = dy.to(d.dtype)
        dbeta = dy.sum(0)
        dgamma = (dy * d).sum(0) * invstd
        scale = gamma.to(d.dtype) * invstd
        # dx_r = γ/σ · (dy_r − w_r/N · Σ dy − w_r/N · x̂_r · Σ dy·x̂), w_r the rows that row r stands for
        shift_of = (scale * dbeta / n, scale * invstd * dgamma / n)
        dx = (dy * scale).sub_(torch.addcmul(shift_of[0], d, shift_of[1]))
        heavy_shift = torch.addcmul(shift_of[0], d.index_select(0, heavy), shift_of[1])
        dx.index_add_(0, heavy, heavy_shift.mul_(extra.unsqueeze(1)), alpha=-1)
        return dx.to(x_dtype), None, None, None, dgamma.to(gamma_dtype), dbeta.to(beta_dtype), None


def _weighted_batch_norm(bn: nn.BatchNorm1d, x: torch.Tensor, members: Members) -> torch.Tensor:
    """``bn`` (training mode) on the distinct members' rows ``x``, as on every slot: its running
    statistics updated as ``BatchNorm1d`` updates them on the repeated rows."""
    n = members.slots
    y, mean, var = WeightedBatchNorm.apply(x, members.heavy, members.extra, n, bn.weight, bn.bias, bn.eps)
    if bn.training and bn.track_running_stats and bn.running_mean is not None:
        with torch.no_grad():
            bn.num_batches_tracked.add_(1)
            m = bn.momentum if bn.momentum is not None else 1.0 / float(bn.num_batches_tracked)
            bn.running_mean.mul_(1 - m).add_(mean.to(bn.running_mean.dtype), alpha=m)
            bn.running_var.mul_(1 - m).add_(var.to(bn.running_var.dtype), alpha=m * n / (n - 1))
    return y


def _normalises_by_batch(m: nn.Module) -> bool:
    """Whether ``m`` is a batch norm that normalises by the statistics of its batch (training
    mode, or no running statistics)."""
    return isinstance(m, nn.modules.batchnorm._BatchNorm) and (m.training or m.running_mean is None)


def _weighted_statistics(mlp: SharedMLP) -> bool:
    """Whether every batch norm of ``mlp`` that uses batch statistics can be weighted (plain
    affine ``BatchNorm1d``; synchronised ones take the repeated rows)."""
    return all(type(m) is nn.BatchNorm1d and m.affine for m in mlp.layers if _normalises_by_batch(m))


class SegmentMax(torch.autograd.Function):
    """``apply(h (U, C), segment (U,), groups)``: the max (groups, C) of the rows of each group
    (``segment``: a row's group; every group has a row). The gradient goes to the rows that hold
    the max, shared equally among ties, as ``scatter_reduce``'s (whose backward gathers and
    scatters with an index per element; this one moves whole rows)."""

    @staticmethod
    def forward(ctx, h, segment, groups):
        index = segment.unsqueeze(1).expand(-1, h.shape[1])
        out = h.new_empty(groups, h.shape[1]).scatter_reduce_(0, index, h, "amax", include_self=False)
        ctx.save_for_backward(h, segment, out)
        return out

    @staticmethod
    def backward(ctx, grad):
        h, segment, out = ctx.saved_tensors
        held = (h == out.index_select(0, segment)).to(grad.dtype)
        ties = torch.zeros_like(out, dtype=grad.dtype).index_add_(0, segment, held)
        return held.mul_((grad / ties).index_select(0, segment)), None, None


class SharedMLP(nn.Module):
    """PointNet shared MLP on channels-last maps (..., C): per width a 1x1 convolution (a
    ``Linear`` on the last axis, the same operation without im2col), ``BatchNorm`` over every
    position and ``ReLU``. After :func:`~kittiodom.estimators.deep.runtime.fold_batchnorm` each
    ``BatchNorm`` is merged into the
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
        return any(_normalises_by_batch(m) for m in self.layers)

    def pool(self, h: torch.Tensor, k: int, members: Members | tuple[torch.Tensor, int] | None = None) -> torch.Tensor:
        """Max over groups of ``k`` rows of the layers after the first ``Linear``.

        ``h`` (G·k, width) is the first ``Linear``'s output for G groups of ``k`` members; returns
        (G, C_out). The last ``ReLU`` is applied after the max (ReLU is monotonic, so the result
        is the same, on k times fewer values). With ``members`` (:class:`Members`, or at inference
        ``(segment, G)`` of a block of groups), ``h`` holds each group's distinct members only.
        """
        rest = list(self.layers[1:])
        last_relu = bool(rest) and isinstance(rest[-1], nn.ReLU)
        for layer in rest[:-1] if last_relu else rest:
            if members is not None and _normalises_by_batch(layer):
                h = _weighted_batch_norm(layer, h, members)
            else:
                h = layer(h)
        if members is not None:
            segment, groups = (members.segment, members.groups) if isinstance(members, Members) else members
            h = SegmentMax.apply(h, segment, groups)
        else:
            h = h.view(-1, k, h.shape[-1])
            # amax needs no argmax indices, but its backward is several passes over h; max's is one scatter
            h = h.max(dim=1).values if torch.is_grad_enabled() and h.requires_grad else h.amax(dim=1)
        return torch.relu(h) if last_relu else h

    def pool_groups(
        self, first: Callable[[int, int], torch.Tensor], groups: int, k: int, members: Members | None = None
    ) -> torch.Tensor:
        """:meth:`pool` of ``first(g0, g1)`` (the first ``Linear``'s output for groups g0..g1−1), (groups, C_out).

        With ``members``, ``first(g0, g1)`` gives the rows of those groups' distinct members only
        (``members.starts[g0]`` to ``members.starts[g1]``).

        Without batch statistics (eval mode, or folded) the groups go through in blocks of about
        ``POOL_ROWS`` rows: every intermediate stays small (in cache, and its memory is reused
        instead of freshly mapped). Batch norm in training mode needs all rows at once. At
        inference on CPU the blocks are shared out to ``torch.get_num_threads()`` worker threads
        running torch single-threaded (:func:`_block_workers`): no thread waits for the others
        after every operation, which on a busy machine costs a scheduling delay each time.
        """
        if members is not None:
            return self._pool_members(first, members)
        step = groups if self._batch_statistics() else max(1, self.POOL_ROWS // k)
        if step >= groups:
            return self.pool(first(0, groups), k)
        blocks = [(g0, min(groups, g0 + step)) for g0 in range(0, groups, step)]
        return self._pool_blocks(blocks, lambda g0, g1: self.pool(first(g0, g1), k))

    def _pool_members(self, first: Callable[[int, int], torch.Tensor], members: Members) -> torch.Tensor:
        G, k = members.groups, members.k
        if self._batch_statistics():
            return self.pool(first(0, G), k, members)
        blocks = members.blocks(self.POOL_ROWS)

        def block(g0: int, g1: int) -> torch.Tensor:
            r0, r1 = members.starts[g0], members.starts[g1]
            return self.pool(first(g0, g1), k, (members.segment[r0:r1] - g0, g1 - g0))

        return block(0, G) if len(blocks) == 1 else self._pool_blocks(blocks, block)

    def _pool_blocks(self, blocks: list[tuple[int, int]], pooled: Callable[[int, int], torch.Tensor]) -> torch.Tensor:
        threads = torch.get_num_threads()
        if threads > 1 and not torch.is_grad_enabled() and self.first.weight.device.type == "cpu":

            inference = torch.is_inference_mode_enabled()

            def block(bounds: tuple[int, int]) -> torch.Tensor:
                with torch.inference_mode(inference), torch.no_grad():  # grad modes are per thread
                    return pooled(*bounds)

            return torch.cat(list(_block_workers(threads).map(block, blocks)))
        return torch.cat([pooled(g0, g1) for g0, g1 in blocks])


def shared_mlp(in_channels: int, widths: tuple[int, ...] | list[int]) -> SharedMLP:
    """A :class:`SharedMLP` of the given widths."""
    return SharedMLP(in_channels, widths)


def _linear_part(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """``x @ weight.T (+ bias)`` on the last axis (a column slice of a ``Linear``'s weight)."""
    return nn.functional.linear(x, weight, bias)


def _narrow_part(weight: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``weight.T`` (in, out) of a slice of few input columns (the offsets'), copied row-major.

    Autograd gives the gradient of a product's transposed (column-major) operand in that layout,
    which for a 3-column slice is a (width × rows) by (rows × 3) product that runs at a few
    percent of the machine's speed (7× slower on CPU than the (3 × rows) by (rows × width) one it
    computes for a row-major operand).
    """
    return weight.t().to(dtype).contiguous()


# --- set abstraction and flow embedding --------------------------------------------------------------


class SetAbstraction(nn.Module):
    """PointNet++ set abstraction: FPS centres, ball-query groups, shared MLP, max pool.

    Input: ``xyz`` (B, N, 3) and optional ``features`` (B, N, C). Output: the ``npoint`` centres
    (B, npoint, 3) and their features (B, npoint, mlp[-1]). Each group member is described by
    its offset from the centre in metres, followed by its input features. ``grouping``: ``ball``
    (ball query of ``radius``) or ``knn`` (the ``nsample`` nearest points).
    """

    GROUPINGS = ("ball", "knn")

    distinct_members = True
    """Run the MLP on each ball's distinct members only (:class:`Members`; the same result). Off:
    on every slot, a sparse ball's copies included (the direct definition, for comparison). kNN
    groups have no copies and always run on every slot."""

    def __init__(
        self, npoint: int, radius: float, nsample: int, in_channels: int, mlp: tuple[int, ...],
        grouping: str = "ball",
    ):
        super().__init__()
        if grouping not in self.GROUPINGS:
            raise ValueError(f"set abstraction grouping must be one of {self.GROUPINGS}, not {grouping!r}")
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.grouping = grouping
        self.in_channels = in_channels
        self.mlp = shared_mlp(in_channels + 3, mlp)
        self.out_channels = mlp[-1]

    def select(self, xyz: torch.Tensor, fps_ordered: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Index selection only: the centres (B, npoint, 3) and their groups (B, npoint, nsample).

        ``fps_ordered``: ``xyz`` is itself a farthest-point-sampling sequence from its first point
        (another set abstraction's centres), so its FPS is the prefix ``0..npoint−1`` and is not
        computed: at every step the point the larger sampling chose is in the subset, and every
        other candidate comes after it in the subset's order, ties included.
        """
        if fps_ordered and self.npoint <= xyz.shape[1]:
            centres = xyz[:, : self.npoint]
        else:
            centres = index_points(xyz, farthest_point_sample(xyz, self.npoint))
        if self.grouping == "knn":
            return centres, knn(xyz, centres, self.nsample)[1]
        return centres, ball_query(xyz, centres, self.radius, self.nsample)

    def forward(
        self,
        xyz: torch.Tensor,
        features: torch.Tensor | None = None,
        fps_ordered: bool = False,
        selection: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``fps_ordered`` as for :meth:`select`; ``selection``: its result, if already computed."""
        B, N, _ = xyz.shape
        centres, group = selection if selection is not None else self.select(xyz, fps_ordered)
        S, K = self.npoint, self.nsample
        flat = flat_index(group, N)
        members = None
        if self.distinct_members and self.grouping == "ball" and _weighted_statistics(self.mlp):
            members = Members(group)
            flat = flat.view(-1)[members.rows]
            offsets = gather_rows(xyz, flat) - centres.reshape(-1, 3)[members.segment]
        else:
            offsets = (gather_rows(xyz, flat).view(B, S, K, 3) - centres.unsqueeze(2)).view(-1, 3)
        lin = self.mlp.first
        w_xyz = lin.weight[:, :3]
        per_point = None
        if features is not None:  # the features' part of the first Linear, once per point: (B·N, width)
            per_point = _linear_part(features, lin.weight[:, 3:], lin.bias).reshape(B * N, -1)
        w_offsets = _narrow_part(w_xyz, offsets.dtype if per_point is None else per_point.dtype)

        def first(g0: int, g1: int) -> torch.Tensor:
            rows = slice(g0 * K, g1 * K) if members is None else slice(members.starts[g0], members.starts[g1])
            if per_point is None:
                h = offsets[rows] @ w_offsets
                return h if lin.bias is None else h.add_(lin.bias)
            h = per_point.index_select(0, flat[rows])
            return h.addmm_(offsets[rows].to(h.dtype), w_offsets)

        return centres, self.mlp.pool_groups(first, B * S, K, members).view(B, S, -1)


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
    ):
        super().__init__()
        if corr not in self.CORRELATIONS:
            raise ValueError(f"flow embedding correlation must be one of {self.CORRELATIONS}, not {corr!r}")
        self.k, self.corr, self.position = k, corr, position
        self.in_channels = in_channels
        c_in = 3 + 1 + (2 * in_channels if corr == "cosine_concat" else 0) + (3 if position else 0)
        self.mlp = shared_mlp(c_in, mlp)
        self.out_channels = mlp[-1]

    def select(self, xyz1: torch.Tensor, xyz2: torch.Tensor) -> torch.Tensor:
        """Index selection only: the ``k`` nearest points of frame 2 to each point of frame 1, (B, S, k)."""
        return knn(xyz2, xyz1, self.k)[1]

    def forward(
        self, xyz1: torch.Tensor, f1: torch.Tensor, xyz2: torch.Tensor, f2: torch.Tensor,
        idx: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``idx``: :meth:`select`'s result, if already computed."""
        B, S, _ = xyz1.shape
        N2, K, C = xyz2.shape[1], self.k, self.in_channels
        if idx is None:
            idx = self.select(xyz1, xyz2)
        flat = flat_index(idx, N2)
        offsets = gather_rows(xyz2, flat).view(B, S, K, 3) - xyz1.unsqueeze(2)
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

        w_pair = _narrow_part(w[:, :4], w.dtype)

        def first(g0: int, g1: int) -> torch.Tensor:
            rows = slice(g0 * K, g1 * K)
            if per_target is None:
                h = pair[rows].to(w.dtype) @ w_pair
                if bias is not None:
                    h = h.add_(bias)
            else:
                h = per_target.index_select(0, flat[rows])
                h.addmm_(pair[rows].to(h.dtype), w_pair.to(h.dtype))
            if per_source is not None:
                h.view(g1 - g0, K, -1).add_(per_source[g0:g1].unsqueeze(1).to(h.dtype))
            return h

        return self.mlp.pool_groups(first, B * S, K).view(B, S, -1)
