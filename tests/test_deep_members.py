"""Set abstraction on each group's distinct members (a sparse ball's copies computed once).

The fast layers run the MLP on the distinct members of every group, with batch norm's statistics
weighted by the copies and a max per group; these tests hold it to the computation on every slot
(``SetAbstraction.distinct_members = False``): outputs, every gradient and the running statistics.
"""

from __future__ import annotations

import copy
from types import SimpleNamespace

import pytest
import torch

from kittiodom.estimators.deep import layers
from kittiodom.estimators.deep.config import preset
from kittiodom.estimators.deep.distributed import convert_global_batchnorm
from kittiodom.estimators.deep.layers import Members, SegmentMax, WeightedBatchNorm
from kittiodom.estimators.deep.model import OdometryNet


def _sparse_cloud(B: int, N: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    """Points spread over 40 m with a few dense clumps: most 1 m balls hold one to three points."""
    g = torch.Generator().manual_seed(seed)
    xyz = (torch.rand(B, N, 3, generator=g, dtype=dtype) - 0.5) * 40.0
    xyz[:, : N // 4] = xyz[:, :1] + torch.randn(B, N // 4, 3, generator=g, dtype=dtype) * 0.6
    return xyz


def _both(module, *inputs, seed: int = 3):
    """Outputs, parameter gradients and buffers of ``module`` on every slot and on distinct members."""
    out = []
    for distinct in (False, True):
        m = copy.deepcopy(module)
        layers.SetAbstraction.distinct_members = distinct
        try:
            torch.manual_seed(seed)
            result = m(*inputs)
        finally:
            layers.SetAbstraction.distinct_members = True
        tensors = [t for t in (result if isinstance(result, tuple) else (result,))]
        loss = sum((t * torch.linspace(-1, 2, t.numel(), dtype=t.dtype, device=t.device).view_as(t)).sum() for t in tensors)
        loss.backward()
        grads = {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}
        out.append((tensors, grads, {n: b.clone() for n, b in m.named_buffers()}))
    return out


def test_members_of_padded_groups():
    group = torch.tensor([[[4, 7, 9, 4, 4, 4], [2, 2, 2, 2, 2, 2], [1, 3, 5, 6, 8, 0]]])
    m = Members(group)
    assert m.rows.tolist() == [0, 1, 2, 6, 12, 13, 14, 15, 16, 17]
    assert m.segment.tolist() == [0, 0, 0, 1, 2, 2, 2, 2, 2, 2]
    assert m.starts == [0, 3, 4, 10]
    assert m.heavy.tolist() == [0, 3] and m.extra.tolist() == [3.0, 5.0]  # 4 fills 4 slots, 2 all 6
    assert m.blocks(4) == [(0, 2), (2, 3)] and m.blocks(3) == [(0, 1), (1, 2), (2, 3)] and m.blocks(100) == [(0, 3)]


@pytest.mark.parametrize("extra_scale", [0, 5])
def test_weighted_batch_norm_equals_batch_norm_on_the_repeated_rows(extra_scale):
    torch.manual_seed(0)
    x = (torch.randn(60, 5, dtype=torch.float64) * 3 + 7).requires_grad_()
    heavy = torch.tensor([0, 7, 30, 59])
    extra = torch.tensor([1.0, 4.0, 2.0, 9.0]) * extra_scale
    counts = torch.ones(60, dtype=torch.long)
    counts[heavy] += extra.long()
    bn = torch.nn.BatchNorm1d(5).double()
    with torch.no_grad():
        bn.weight.uniform_(-1.5, 1.5)
        bn.bias.uniform_(-1, 1)
    ref_bn = copy.deepcopy(bn)
    dy = torch.randn(60, 5, dtype=torch.float64)

    y = layers._weighted_batch_norm(bn, x, SimpleNamespace(heavy=heavy, extra=extra, slots=int(counts.sum())))
    (y * dy).sum().backward()
    got = (y.detach(), x.grad.clone(), bn.weight.grad, bn.bias.grad)
    x.grad = None
    first = torch.cumsum(counts, 0) - counts  # each distinct row's first copy takes its gradient
    y_full = ref_bn(torch.repeat_interleave(x, counts, 0))
    (y_full[first] * dy).sum().backward()
    want = (y_full[first].detach(), x.grad, ref_bn.weight.grad, ref_bn.bias.grad)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    for a, b in zip(bn.buffers(), ref_bn.buffers(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_weighted_batch_norm_float32_is_nearer_exact_than_native():
    """The statistics are torch's cascaded sums: in float32 no less exact than native batch norm."""
    torch.manual_seed(1)
    x = torch.randn(4000, 8) * 0.5 + 40.0  # large mean against the spread, as coordinate features
    heavy, extra = torch.arange(0, 4000, 3), torch.full((1334,), 6.0)
    counts = torch.ones(4000, dtype=torch.long)
    counts[heavy] += 6
    first = torch.cumsum(counts, 0) - counts
    bn = torch.nn.BatchNorm1d(8)
    exact = copy.deepcopy(bn).double()(torch.repeat_interleave(x.double(), counts, 0))[first]
    native = copy.deepcopy(bn)(torch.repeat_interleave(x, counts, 0))[first]
    ours = WeightedBatchNorm.apply(x, heavy, extra, int(counts.sum()), bn.weight, bn.bias, bn.eps)[0]
    assert (ours.double() - exact).abs().max() <= (native.double() - exact).abs().max()


def test_segment_max_gradient_and_ties():
    torch.manual_seed(2)
    h = torch.randn(12, 3, dtype=torch.float64, requires_grad=True)
    segment = torch.tensor([0, 0, 0, 1, 2, 2, 2, 2, 3, 3, 4, 4])
    assert torch.autograd.gradcheck(lambda t: SegmentMax.apply(t, segment, 5), (h,))
    out = SegmentMax.apply(h, segment, 5)
    want = torch.stack([h[segment == g].max(0).values for g in range(5)])
    assert torch.equal(out, want)
    tied = h.detach().clone()
    tied[11] = tied[10] = torch.tensor([5.0, 5.0, 5.0], dtype=torch.float64)  # group 4: two equal rows
    tied.requires_grad_()
    SegmentMax.apply(tied, segment, 5).sum().backward()
    assert tied.grad[10].tolist() == [0.5, 0.5, 0.5] and tied.grad[11].tolist() == [0.5, 0.5, 0.5]
    assert tied.grad.sum().item() == pytest.approx(15.0)  # every group's gradient arrives once


@pytest.mark.parametrize("with_features", [False, True])
@pytest.mark.parametrize("train", [True, False])
def test_set_abstraction_on_distinct_members_equals_every_slot(train, with_features):
    xyz = _sparse_cloud(2, 500, 0)
    sa = layers.SetAbstraction(96, 1.0, 16, 4 if with_features else 0, (8, 12, 10)).double().train(train)
    with torch.no_grad():  # running statistics away from (0, 1), affine parameters of both signs
        for m in sa.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(-1.5, 1.5)
    distinct = Members(sa.select(xyz)[1])
    assert len(distinct.rows) < 0.6 * 2 * 96 * 16  # the test's balls are sparse
    feats = torch.randn(2, 500, 4, dtype=torch.float64) if with_features else None
    (out0, g0, b0), (out1, g1, b1) = _both(sa, xyz, feats)
    for a, b in zip(out0, out1, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    assert g0.keys() == g1.keys() and len(g0) == len(list(sa.parameters()))
    for name in g0:
        torch.testing.assert_close(g1[name], g0[name], rtol=1e-9, atol=1e-10, msg=name)
    for name in b0:
        torch.testing.assert_close(b1[name].double(), b0[name].double(), rtol=1e-12, atol=1e-12, msg=name)


def test_duplicated_points_in_the_cloud():
    """Exact duplicate points are distinct members with equal rows: ties in the max, same gradients."""
    xyz = _sparse_cloud(1, 300, 4)
    xyz[:, 150:200] = xyz[:, 100:150]
    sa = layers.SetAbstraction(64, 1.5, 16, 0, (8, 6)).double().train()
    (out0, g0, _), (out1, g1, _) = _both(sa, xyz)
    torch.testing.assert_close(out1[1], out0[1], rtol=1e-10, atol=1e-10)
    for name in g0:
        torch.testing.assert_close(g1[name], g0[name], rtol=1e-9, atol=1e-10, msg=name)


@pytest.mark.parametrize("name", ["small", "paper"])
def test_network_training_step_on_distinct_members_equals_every_slot(name):
    """A whole training forward and backward, KITTI-like clouds: the same loss, gradients and statistics."""
    torch.manual_seed(0)
    config = preset(name)
    n_ng, n_g = (2000, 1000) if name == "small" else (8000, 4000)
    clouds = [_sparse_cloud(1, n, s) for n, s in ((n_ng, 1), (n_g, 2), (n_ng, 3), (n_g, 4))]
    net = OdometryNet(config).double().train()
    (out0, g0, b0), (out1, g1, b1) = _both(net, *clouds)
    for a, b in zip(out0, out1, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)
    for key in g0:  # relative to each gradient's scale (sums of many terms in another order)
        torch.testing.assert_close(g1[key], g0[key], rtol=1e-9, atol=1e-10 * float(g0[key].abs().max()), msg=key)
    for key in b0:
        torch.testing.assert_close(b1[key].double(), b0[key].double(), rtol=1e-10, atol=1e-12, msg=key)


def test_synchronised_batch_norm_takes_every_slot():
    """Batch norm synchronised over ranks has no weighted statistics: the MLP runs on every slot."""
    sa = layers.SetAbstraction(32, 1.0, 8, 0, (8,)).train()
    assert layers._weighted_statistics(sa.mlp)
    convert_global_batchnorm(sa)
    assert not layers._weighted_statistics(sa.mlp)
    assert layers._weighted_statistics(sa.mlp.eval())  # eval mode: running statistics, any rows


def test_float32_training_is_float64_training_rounded():
    """In float32 (as training runs) distinct members give the float64 result to float32 rounding."""
    xyz = _sparse_cloud(2, 500, 5)
    feats = torch.randn(2, 500, 4, dtype=torch.float64)
    sa = layers.SetAbstraction(96, 1.0, 16, 4, (8, 12, 10)).double().train()
    sa32 = copy.deepcopy(sa).float()
    want = sa(xyz, feats)[1]
    got = sa32(xyz.float(), feats.float())[1]
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-5)
    for name, b in sa32.named_buffers():
        torch.testing.assert_close(b.double(), dict(sa.named_buffers())[name].double(), rtol=1e-5, atol=1e-6)


def test_half_precision_rows_keep_float32_statistics():
    """float16 rows (no autocast) whose sum overflows float16: statistics in float32, finite output."""
    x = (torch.randn(30000, 4) * 2 + 60).half()
    bn = torch.nn.BatchNorm1d(4).half()
    y = WeightedBatchNorm.apply(x, torch.tensor([0]), torch.tensor([3.0]), 30003, bn.weight, bn.bias, bn.eps)[0]
    assert y.dtype == torch.float16 and torch.isfinite(y).all()
    torch.testing.assert_close(y.float().std(0), torch.ones(4), rtol=1e-2, atol=1e-2)
    with pytest.raises(ValueError, match="more than 1 value"):
        WeightedBatchNorm.apply(x[:1], torch.tensor([], dtype=torch.long), torch.tensor([]), 1, bn.weight, bn.bias, 1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_training_on_distinct_members_equals_every_slot():
    """On CUDA: a set abstraction's training step equals the computation on every slot (float64),
    and under autocast (float16) its weighted statistics stay float32 and near every slot's."""
    cuda = torch.device("cuda")
    xyz = _sparse_cloud(2, 500, 6).to(cuda)
    feats = torch.randn(2, 500, 4, dtype=torch.float64).to(cuda)
    sa = layers.SetAbstraction(96, 1.0, 16, 4, (8, 12, 10)).double().train().to(cuda)
    (out0, g0, b0), (out1, g1, b1) = _both(sa, xyz, feats)
    torch.testing.assert_close(out1[1], out0[1], rtol=1e-9, atol=1e-10)
    for name in g0:
        torch.testing.assert_close(g1[name], g0[name], rtol=1e-8, atol=1e-10, msg=name)
    for name in b0:
        torch.testing.assert_close(b1[name].double(), b0[name].double(), rtol=1e-10, atol=1e-12, msg=name)

    sa32 = copy.deepcopy(sa).float()
    with torch.autocast("cuda", dtype=torch.float16):
        (amp0, ga, ba), (amp1, gb, bb) = _both(sa32, xyz.float(), feats.float())
    assert amp1[1].dtype == torch.float16 and torch.isfinite(amp1[1]).all()
    torch.testing.assert_close(amp1[1].float(), amp0[1].float(), rtol=2e-2, atol=2e-2)
    for name in ga:
        assert torch.isfinite(gb[name]).all(), name
        scale = float(ga[name].abs().max())
        torch.testing.assert_close(gb[name], ga[name], rtol=5e-2, atol=5e-2 * scale, msg=name)
    for name in ba:
        assert bb[name].dtype == ba[name].dtype, name
        torch.testing.assert_close(bb[name].double(), ba[name].double(), rtol=1e-2, atol=1e-3, msg=name)
