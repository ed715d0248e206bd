"""The CPU index selection (KD-tree ball query / kNN, bucket FPS) against exact float64 brute force,
the tensor path against the same reference up to float32 border cases, and the fast layers,
batch-norm folding and thread settings against the previous implementation.

Rule for the tensor (``backend="torch"``) path, whose squared distances are ``|a|² + |b|² − 2a·b`` in
float32: a result may differ from the exact one only where the exact squared distances leave less
than ``TOL = 1e-6 · (|c|² + max |x|²) + 1e-9`` of room, i.e. a point within TOL of the ball's
border (ball query), or two candidates within TOL of each other across the k-th place (kNN).
The CPU path has no such exception.
"""

import os
import platform
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from deep_reference import use_reference  # noqa: E402

from kittiodom.estimators.deep import kernels, layers, runtime  # noqa: E402
from kittiodom.estimators.deep.config import preset  # noqa: E402
from kittiodom.estimators.deep.model import OdometryNet  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _cloud(B, N, seed, scale):
    """Uniform in a cube of half-size ``scale`` (metres) around the origin, float32."""
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(B, N, 3, generator=g) * 2 - 1) * scale


def _kitti_like(B, N, seed):
    """Points on a ring 2–50 m from the sensor, within ±3 m of height, as in a KITTI scan."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(2.0, 50.0, (B, N))
    a = rng.uniform(-np.pi, np.pi, (B, N))
    z = rng.uniform(-3.0, 3.0, (B, N))
    return torch.from_numpy(np.stack([r * np.cos(a), r * np.sin(a), z], -1).astype(np.float32))


def _tol(pts, centre):
    return 1e-6 * (float((centre**2).sum()) + float((pts**2).sum(1).max())) + 1e-9


def _ball_ref(pts, centre, r, k):
    """PointNet++ ball query in float64: first k indices with d² < r², padded; empty → nearest."""
    d2 = ((pts - centre) ** 2).sum(1)
    found = np.flatnonzero(d2 < r * r)[:k].tolist()
    if not found:
        found = [int(np.argmin(d2))]
    return found + [found[0]] * (k - len(found)), d2


def _knn_ref(pts, q, k):
    d2 = ((pts - q) ** 2).sum(1)
    order = np.lexsort((np.arange(len(pts)), d2))  # nearest first, lower index on exact ties
    return order[:k].tolist(), d2[order]


CASES = [  # (B, N, S, scale m, radius m, nsample)
    (2, 300, 60, 2.0, 0.5, 8),
    (3, 2000, 200, 50.0, 4.0, 32),
    (2, 4000, 300, 50.0, 1.0, 16),
]


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("kind", ["uniform", "kitti"])
def test_ball_query_kdtree_is_exact_and_tensor_path_differs_only_at_borders(case, kind):
    B, N, S, scale, r, k = case
    xyz = _cloud(B, N, 1, scale) if kind == "uniform" else _kitti_like(B, N, 1)
    # half the centres are cloud points, half anywhere (some balls are empty: nearest point)
    far = _cloud(B, S - S // 2, 2, scale * 1.5) if kind == "uniform" else _kitti_like(B, S - S // 2, 2) * 1.2
    centres = torch.cat([xyz[:, : S // 2], far], 1)
    fast = kernels.ball_query(xyz, centres, r, k)
    assert torch.equal(fast, kernels.ball_query(xyz, centres, r, k, backend="kdtree"))
    tensor = kernels.ball_query(xyz, centres, r, k, backend="torch")
    assert fast.shape == tensor.shape == (B, S, k) and fast.dtype == torch.long
    differing = 0
    for b in range(B):
        pts = xyz[b].double().numpy()
        for s in range(S):
            c = centres[b, s].double().numpy()
            want, d2 = _ball_ref(pts, c, r, k)
            assert fast[b, s].tolist() == want, (b, s)
            if tensor[b, s].tolist() != want:
                differing += 1
                border = np.abs(d2 - r * r) <= _tol(pts, c)
                tie = np.sort(d2)[:2]  # an empty ball's nearest point: a near-tie
                assert border.any() or (tie[1] - tie[0]) <= _tol(pts, c), (b, s)
    assert differing <= max(1, B * S // 100)


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("kind", ["uniform", "kitti"])
def test_knn_kdtree_is_exact_and_tensor_path_differs_only_at_near_ties(case, kind):
    B, N, S, scale, _, _ = case
    xyz = _cloud(B, N, 3, scale) if kind == "uniform" else _kitti_like(B, N, 3)
    queries = _cloud(B, S, 4, scale) if kind == "uniform" else _kitti_like(B, S, 4)
    k = 10
    d2, idx = kernels.knn(xyz, queries, k)
    t_d2, t_idx = kernels.knn(xyz, queries, k, backend="torch")
    assert idx.shape == d2.shape == (B, S, k) and d2.dtype == torch.float32
    for b in range(B):
        pts = xyz[b].double().numpy()
        for s in range(S):
            q = queries[b, s].double().numpy()
            want, sorted_d2 = _knn_ref(pts, q, k)
            assert idx[b, s].tolist() == want, (b, s)
            np.testing.assert_array_equal(d2[b, s].numpy(), sorted_d2[:k].astype(np.float32))
            got = t_idx[b, s].tolist()
            if got != want:
                gaps = np.diff(sorted_d2[: k + 1])
                wrong = [i for i in range(k) if got[i] != want[i]]
                tol = _tol(pts, q)
                # every misplaced rank sits next to a near-tie
                assert all(gaps[max(0, i - 1) : i + 1].min() <= tol for i in wrong), (b, s)


def test_points_on_the_border_at_50_m():
    """Points within 1e-6 m of a 1 m ball around a centre 49 m out: the CPU path decides each by its
    exact distance; the tensor path may err on them, and only on them."""
    rng = np.random.default_rng(4)
    centre = np.array([45.0, -19.0, 1.5])
    u = rng.normal(size=(400, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    radii = 1.0 + rng.uniform(-1e-6, 1e-6, (400, 1))
    pts = torch.from_numpy((centre + u * radii).astype(np.float32))[None]
    c = torch.from_numpy(centre.astype(np.float32))[None, None]
    p64, c64 = pts[0].double().numpy(), c[0, 0].double().numpy()
    want, d2 = _ball_ref(p64, c64, 1.0, 64)
    assert 0 < int((d2 < 1.0).sum()) < 400  # both sides of the border are there
    assert (np.abs(d2 - 1.0) <= _tol(p64, c64)).all()
    assert kernels.ball_query(pts, c, 1.0, 64)[0, 0].tolist() == want
    tensor = kernels.ball_query(pts, c, 1.0, 64, backend="torch")[0, 0].tolist()
    assert set(tensor) <= set(range(400))  # whatever it decided, it is among the border points


def test_exact_ties_take_the_lower_index():
    pts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [1, 0, 0], [5, 5, 5]]])
    # kNN: distances 1 (indices 1, 2, 3, 4), 0 (0)
    _, idx = kernels.knn(pts, pts[:, :1], 4)
    assert idx[0, 0].tolist() == [0, 1, 2, 3]
    # an empty ball at equal distance from 1 and 4 (the same point twice) and 2: nearest = 1
    far = torch.tensor([[[3.0, 0, 0]]])
    assert kernels.ball_query(pts, far, 0.5, 3)[0, 0].tolist() == [1, 1, 1]
    assert kernels.ball_query(pts, far, 0.5, 3, backend="torch")[0, 0].tolist() == [1, 1, 1]


def test_clouds_of_a_batch_do_not_mix():
    """The KD-tree holds all clouds of a batch at once (moved apart): far-apart clouds and centres
    outside their own cloud still only see their own cloud."""
    a = _cloud(1, 500, 5, 2.0)
    b = _cloud(1, 500, 6, 2.0) + 1000.0
    xyz = torch.cat([a, b])
    centres = torch.cat([a[:, :20], b[:, :20] - 2000.0], 1).expand(2, -1, -1).contiguous()
    got = kernels.ball_query(xyz, centres, 0.3, 8)
    _, knn_idx = kernels.knn(xyz, centres, 5)
    for i in range(2):
        pts = xyz[i].double().numpy()
        for s in range(40):
            c = centres[i, s].double().numpy()
            assert got[i, s].tolist() == _ball_ref(pts, c, 0.3, 8)[0]
            assert knn_idx[i, s].tolist() == _knn_ref(pts, c, 5)[0]


def _fps_ref32(pts: np.ndarray, n: int, start: int = 0) -> list[int]:
    """Vanilla FPS with the tensor loop's float32 arithmetic, first index on ties."""
    near = np.full(len(pts), np.inf, np.float32)
    out = [start]
    for _ in range(n - 1):
        d = pts - pts[out[-1]]
        near = np.minimum(near, (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2])
        out.append(int(np.argmax(near)))
    return out


def _grid(seed):
    g = np.stack(np.meshgrid(np.arange(12.0), np.arange(10.0), np.arange(6.0), indexing="ij"), -1).reshape(-1, 3)
    return g[np.random.default_rng(seed).permutation(len(g))].astype(np.float32) * 0.5


@pytest.mark.parametrize("backend", ["torch", "fpsample", "bucket", "auto"])
def test_fps_backends_are_exact_with_ties(backend):
    """A grid has many exactly tied distances: every backend takes the first index (fpsample alone
    would take the last one)."""
    clouds = torch.from_numpy(np.stack([_grid(0), _grid(1)]))
    idx = kernels.farthest_point_sample(clouds, 150, start=3, backend=backend)
    for b in range(2):
        assert idx[b].tolist() == _fps_ref32(clouds[b].numpy(), 150, start=3)


def test_bucket_fps_equals_fpsample_on_kitti_scale_clouds():
    xyz = _kitti_like(4, 5000, 7)
    a = kernels.farthest_point_sample(xyz, 900, backend="bucket")
    assert torch.equal(a, kernels.farthest_point_sample(xyz, 900, backend="fpsample"))
    assert torch.equal(a[:1, :200], kernels.farthest_point_sample(xyz[:1], 200, backend="torch"))


def test_auto_fps_uses_the_cpu_backends(monkeypatch):
    import fpsample

    calls = []
    real = fpsample.fps_sampling
    monkeypatch.setattr(fpsample, "fps_sampling", lambda *a, **k: calls.append(1) or real(*a, **k))
    small = _cloud(2, 200, 8, 2.0)
    kernels.farthest_point_sample(small, 20)
    assert len(calls) == 2  # fpsample, one call per cloud
    big = _cloud(8, 4096, 9, 20.0)
    bucket = kernels.farthest_point_sample(big, 50)
    assert len(calls) == 2  # the bucket loop
    assert torch.equal(bucket, kernels.farthest_point_sample(big, 50, backend="fpsample"))


@pytest.mark.parametrize("cloud", ["uniform", "grid"])
def test_fps_of_an_fps_sequence_is_its_prefix(cloud):
    """Why ``fps_ordered`` may skip FPS: sampling an FPS sequence again gives its prefix, ties included."""
    xyz = _cloud(2, 3000, 10, 30.0) if cloud == "uniform" else torch.from_numpy(np.stack([_grid(2), _grid(3)]))
    first = kernels.index_points(xyz, kernels.farthest_point_sample(xyz, 400))
    again = kernels.farthest_point_sample(first, 200)
    assert torch.equal(again, torch.arange(200).expand(2, -1))
    sa = layers.SetAbstraction(200, 2.0, 8, 0, (8,))
    assert torch.equal(sa.select(first, fps_ordered=True)[0], sa.select(first)[0])


def _same_indices(*args):
    """Guard: these inputs select the same indices on both paths (no float32 border case)."""
    xyz, centres, r, k = args
    assert torch.equal(kernels.ball_query(xyz, centres, r, k), kernels.ball_query(xyz, centres, r, k, backend="torch"))


@pytest.mark.parametrize("train", [True, False])
@pytest.mark.parametrize("with_features", [True, False])
def test_set_abstraction_fast_equals_reference(train, with_features):
    # in training, native float32 batch norm over every slot rounds about 10x more than the fast
    # layers' statistics over distinct members (tests/test_deep_members.py): compare in float64
    dtype = torch.float64 if train else torch.float32
    torch.manual_seed(0)
    xyz = _cloud(2, 600, 11, 3.0).to(dtype)
    feats = torch.randn(2, 600, 5, dtype=dtype, requires_grad=True) if with_features else None
    fast = layers.SetAbstraction(64, 0.6, 16, 5 if with_features else 0, (8, 12, 10)).to(dtype).train(train)
    ref = use_reference(layers.SetAbstraction(64, 0.6, 16, 5 if with_features else 0, (8, 12, 10))).to(dtype)
    ref.train(train)
    ref.load_state_dict(fast.state_dict())
    _same_indices(xyz, fast.select(xyz)[0], 0.6, 16)
    c1, out1 = fast(xyz, feats)
    c2, out2 = ref(xyz, feats)
    assert torch.equal(c1, c2)
    torch.testing.assert_close(out1, out2, rtol=1e-5, atol=1e-5)
    if with_features:
        (g1,) = torch.autograd.grad(out1.square().sum(), feats)
        (g2,) = torch.autograd.grad(out2.square().sum(), feats)
        # each feature's gradient sums its neighbourhoods' terms in another order on each path:
        # float32 rounding relative to the gradients' scale (up to about 15 here), not to each entry
        torch.testing.assert_close(g1, g2, rtol=1e-4, atol=1e-5 * float(g2.abs().max()))
    if train:
        for a, b in zip(fast.buffers(), ref.buffers(), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("corr", ["cosine", "cosine_concat"])
@pytest.mark.parametrize("position", [True, False])
def test_flow_embedding_fast_equals_reference(corr, position):
    torch.manual_seed(0)
    xyz1, xyz2 = _cloud(2, 90, 12, 4.0), _cloud(2, 110, 13, 4.0)
    f1 = torch.relu(torch.randn(2, 90, 6)).requires_grad_()
    f2 = torch.relu(torch.randn(2, 110, 6))
    f2[0, :3] = 0.0  # zero features: cosine's eps
    fast = layers.FlowEmbedding(8, 6, (16, 12), corr=corr, position=position).train()
    ref = use_reference(layers.FlowEmbedding(8, 6, (16, 12), corr=corr, position=position)).train()
    ref.load_state_dict(fast.state_dict())
    out1, out2 = fast(xyz1, f1, xyz2, f2), ref(xyz1, f1, xyz2, f2)
    torch.testing.assert_close(out1, out2, rtol=1e-5, atol=1e-5)
    (g1,) = torch.autograd.grad(out1.sum(), f1)
    (g2,) = torch.autograd.grad(out2.sum(), f1)
    torch.testing.assert_close(g1, g2, rtol=1e-4, atol=1e-5)
    fast.eval()
    ref.eval()
    with torch.no_grad():
        torch.testing.assert_close(fast(xyz1, f1, xyz2, f2), ref(xyz1, f1, xyz2, f2), rtol=1e-5, atol=1e-5)


def _pair(B, n, m, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [(torch.rand(B, k, 3, generator=g) - 0.5) * 40.0 for k in (n, m, n, m)]


def _net(name="tiny", seed=0):
    torch.manual_seed(seed)
    net = OdometryNet(preset(name))
    with torch.no_grad():  # running statistics away from (0, 1), so that folding has work to do
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    return net


def test_network_fast_equals_reference_in_training_and_inference():
    # float64: see test_set_abstraction_fast_equals_reference
    clouds = [c.double() for c in _pair(2, 300, 100)]
    fast = _net().double()
    ref = use_reference(_net()).double()
    torch.manual_seed(5)
    r1 = fast.train()(*clouds)
    torch.manual_seed(5)
    r2 = ref.train()(*clouds)
    for a, b in zip(r1, r2, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    (r1[0].square().sum() + r1[1].square().sum()).backward()
    (r2[0].square().sum() + r2[1].square().sum()).backward()
    for (name, p), q in zip(fast.named_parameters(), ref.parameters(), strict=True):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-3, atol=1e-5 * float(q.grad.abs().max()) + 1e-7, msg=name)
    for a, b in zip(fast.buffers(), ref.buffers(), strict=True):  # batch statistics per frame, as before
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        for a, b in zip(fast.eval()(*clouds), ref.eval()(*clouds), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_fold_batchnorm_gives_the_same_outputs():
    net = _net("small").eval()
    clouds = _pair(2, 600, 200, seed=1)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    folded = runtime.fold_batchnorm(net)
    assert not folded.training
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in folded.modules())
    assert any(isinstance(m, torch.nn.BatchNorm1d) for m in net.modules())
    with torch.no_grad():
        want, got = net(*clouds), folded(*clouds)
        ref = use_reference(runtime.fold_batchnorm(net))(*clouds)
    for a, b, c in zip(want, got, ref, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(c, a, rtol=1e-5, atol=1e-6)
    for k, v in net.state_dict().items():  # the original is untouched and still trains
        assert torch.equal(v, before[k])
    net.train()
    with pytest.raises(RuntimeError, match="folded"):
        folded.train()
    assert runtime.fold_batchnorm(folded) is not folded  # folding twice is harmless


def test_inference_in_blocks_equals_one_block(monkeypatch):
    net = runtime.fold_batchnorm(_net())
    clouds = _pair(2, 300, 100, seed=2)
    with torch.no_grad():
        whole = net(*clouds)
        monkeypatch.setattr(layers.SharedMLP, "POOL_ROWS", 40)
        blocks = net(*clouds)
    for a, b in zip(whole, blocks, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_blocks_on_worker_threads_equal_one_thread(monkeypatch):
    net = runtime.fold_batchnorm(_net())
    clouds = _pair(2, 300, 100, seed=4)
    monkeypatch.setattr(layers.SharedMLP, "POOL_ROWS", 64)
    with torch.no_grad():
        serial = net(*clouds)
    torch.set_num_threads(2)  # the fixture restores the count
    with torch.no_grad():
        threaded = net(*clouds)
    with torch.inference_mode():
        inference = net(*clouds)
    assert torch.get_num_threads() == 2  # the workers' single thread is their own
    for a, b, c in zip(serial, threaded, inference, strict=True):
        assert torch.equal(a, b) and torch.equal(a, c)
        assert not b.requires_grad


def test_frames_of_other_shapes_are_encoded_apart():
    net = _net().eval()
    a, b, c, d = _pair(1, 300, 100, seed=3)
    c2 = torch.cat([c, c[:, :50] + 0.1], 1)
    with torch.no_grad():
        fast = net(a, b, c2, d)
        ref = use_reference(net)(a, b, c2, d)
    for x, y in zip(fast, ref, strict=True):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6)


def test_thread_settings(monkeypatch):
    before = torch.get_num_threads()
    try:
        monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
        monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
        monkeypatch.setattr(runtime, "available_cpus", lambda: 1)
        # torch still has its count from import time, more than the CPUs available: lowered
        monkeypatch.setattr(runtime, "_threads_configured", False)
        torch.set_num_threads(2)
        monkeypatch.setattr(runtime, "_THREADS_AT_IMPORT", 2)
        assert runtime.configure_threads() == 1
        # ... but never raised
        monkeypatch.setattr(runtime, "_threads_configured", False)
        monkeypatch.setattr(runtime, "_THREADS_AT_IMPORT", 1)
        monkeypatch.setattr(runtime, "available_cpus", lambda: 4)
        assert runtime.configure_threads() == 1
        monkeypatch.setattr(runtime, "available_cpus", lambda: 1)
        # once per process
        torch.set_num_threads(2)
        assert runtime.configure_threads() == 2
        # the user changed it after import: left alone
        monkeypatch.setattr(runtime, "_threads_configured", False)
        monkeypatch.setattr(runtime, "_THREADS_AT_IMPORT", 3)
        assert runtime.configure_threads() == 2
        # an environment variable chose it: left alone
        monkeypatch.setattr(runtime, "_threads_configured", False)
        monkeypatch.setattr(runtime, "_THREADS_AT_IMPORT", 2)
        monkeypatch.setenv("OMP_NUM_THREADS", "2")
        assert runtime.configure_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert runtime.available_cpus() >= 1


_FREED_MEMORY = """
import os, sys, threading
import torch
from kittiodom.estimators.deep import runtime
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
kept = runtime.keep_freed_memory() if sys.argv[1] == "keep" else False
before = rss()
x = torch.ones(64 * 2**20)  # 256 MB, freed at once
del x
held = rss() - before
in_thread = []  # the trainer plans batches in another thread: its allocations still work
t = threading.Thread(target=lambda: in_thread.append(float(torch.ones(64 * 2**20).sum())))
t.start(); t.join()
print(kept, held, in_thread[0] == 64 * 2**20)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the setting is glibc's")
@pytest.mark.parametrize("how", ["keep", "default", "user-set"])
def test_freed_memory_is_kept_for_reuse_by_training_processes(how):
    """A freed 256 MB tensor stays in the process for the next step (without the setting glibc
    unmaps it, and the next step faults its pages in again); a user's own malloc setting wins."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k not in ("GLIBC_TUNABLES", "LD_PRELOAD")}
    if how == "user-set":
        env["MALLOC_MMAP_MAX_"] = "65536"
    out = subprocess.run([sys.executable, "-c", _FREED_MEMORY, "default" if how == "default" else "keep"],
                         capture_output=True, text=True, env=env, check=True).stdout.split()
    kept, held, thread_ok = out[0] == "True", float(out[1]), out[2] == "True"
    assert kept == (how == "keep")
    assert thread_ok
    if how == "keep":
        assert held > 200
    else:
        assert held < 50


def test_unknown_backends_are_refused():
    xyz = _cloud(1, 50, 0, 1.0)
    with pytest.raises(ValueError, match="index backend"):
        kernels.ball_query(xyz, xyz, 0.5, 4, backend="grid")
    with pytest.raises(ValueError, match="FPS backend"):
        kernels.farthest_point_sample(xyz, 4, backend="grid")
