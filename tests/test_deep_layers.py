"""FPS, ball query and kNN against plain-loop references; set abstraction and flow embedding shapes."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from kittiodom.estimators.deep import kernels, layers  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _cloud(B, N, seed, scale=2.0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, N, 3, generator=g) * scale


def _fps_reference(pts: np.ndarray, n: int) -> list[int]:
    chosen = [0]
    nearest = [float("inf")] * len(pts)
    for _ in range(n - 1):
        last = pts[chosen[-1]]
        best, best_d = -1, -1.0
        for j, p in enumerate(pts):
            d = float(((p - last) ** 2).sum())
            nearest[j] = min(nearest[j], d)
            if nearest[j] > best_d:
                best, best_d = j, nearest[j]
        chosen.append(best)
    return chosen


def _ball_reference(pts: np.ndarray, centre: np.ndarray, r: float, k: int) -> list[int]:
    found = []
    for j, p in enumerate(pts):
        if float(((p - centre) ** 2).sum()) < r * r:
            found.append(j)
            if len(found) == k:
                break
    if not found:
        found = [int(np.argmin(((pts - centre) ** 2).sum(1)))]
    return found + [found[0]] * (k - len(found))


@pytest.mark.parametrize("backend", ["torch", "fpsample", "bucket"])
def test_fps_equals_brute_force(backend):
    xyz = _cloud(2, 150, 0)
    idx = kernels.farthest_point_sample(xyz, 40, backend=backend)
    assert idx.shape == (2, 40) and idx.dtype == torch.long
    for b in range(2):
        assert idx[b].tolist() == _fps_reference(xyz[b].double().numpy(), 40)
    assert len(set(idx[0].tolist())) == 40


def test_fps_backends_agree_on_a_large_cloud():
    xyz = _cloud(1, 3000, 12, scale=80.0)
    a = kernels.farthest_point_sample(xyz, 500, backend="torch")
    assert torch.equal(a, kernels.farthest_point_sample(xyz, 500, backend="fpsample"))
    assert torch.equal(a, kernels.farthest_point_sample(xyz, 500, backend="bucket"))


def test_fps_rejects_too_many_points():
    with pytest.raises(ValueError):
        kernels.farthest_point_sample(_cloud(1, 5, 0), 6)


@pytest.mark.parametrize("backend", ["torch", "kdtree"])
def test_ball_query_equals_brute_force(backend):
    xyz = _cloud(2, 200, 1)
    centres = torch.cat([xyz[:, :30], _cloud(2, 10, 2, scale=6.0) + 3.0], dim=1)  # the last ones are empty balls
    idx = kernels.ball_query(xyz, centres, radius=0.4, nsample=8, backend=backend)
    assert idx.shape == (2, 40, 8)
    for b in range(2):
        pts = xyz[b].double().numpy()
        for s in range(40):
            assert idx[b, s].tolist() == _ball_reference(pts, centres[b, s].double().numpy(), 0.4, 8), (b, s)


def test_ball_query_chunked_equals_unchunked(monkeypatch):
    xyz, centres = _cloud(2, 300, 3), _cloud(2, 64, 4)
    whole = kernels.ball_query(xyz, centres, 0.5, 16, backend="torch")
    monkeypatch.setattr(kernels, "_CHUNK_ELEMENTS", 2 * 300 * 5)  # 5 centres per chunk
    assert torch.equal(kernels.ball_query(xyz, centres, 0.5, 16, backend="torch"), whole)
    assert torch.equal(kernels.ball_query(xyz, centres, 0.5, 16), whole)


@pytest.mark.parametrize("backend", ["torch", "kdtree"])
def test_knn_equals_brute_force(backend):
    xyz, queries = _cloud(2, 120, 5), _cloud(2, 25, 6)
    d2, idx = kernels.knn(xyz, queries, 10, backend=backend)
    assert idx.shape == d2.shape == (2, 25, 10)
    for b in range(2):
        pts = xyz[b].double().numpy()
        for s in range(25):
            d = ((pts - queries[b, s].double().numpy()) ** 2).sum(1)
            order = sorted(range(len(pts)), key=lambda j: d[j])[:10]
            assert idx[b, s].tolist() == order
            np.testing.assert_allclose(d2[b, s].numpy(), d[order], atol=1e-5)


def test_set_abstraction_groups_offsets_and_features():
    torch.manual_seed(0)
    xyz = _cloud(2, 256, 7)
    feats = torch.randn(2, 256, 5)
    sa = layers.SetAbstraction(npoint=32, radius=0.5, nsample=16, in_channels=5, mlp=(8, 12))
    centres, out = sa(xyz, feats)
    assert centres.shape == (2, 32, 3) and out.shape == (2, 32, 12)
    assert torch.equal(centres, kernels.index_points(xyz, kernels.farthest_point_sample(xyz, 32)))
    assert (out >= 0).all()  # ReLU then max pool


def test_flow_embedding_shapes_and_neighbour_use():
    torch.manual_seed(0)
    xyz1, xyz2 = _cloud(1, 64, 8), _cloud(1, 80, 9)
    f1, f2 = torch.randn(1, 64, 6), torch.randn(1, 80, 6)
    for corr in ("cosine", "cosine_concat"):
        fe = layers.FlowEmbedding(k=10, in_channels=6, mlp=(16, 16), corr=corr).eval()
        out = fe(xyz1, f1, xyz2, f2)
        assert out.shape == (1, 64, 16)
        # a frame-2 point that is nobody's neighbour cannot change the output
        far = torch.cat([xyz2, torch.full((1, 1, 3), 100.0)], 1)
        farf = torch.cat([f2, torch.randn(1, 1, 6)], 1)
        assert torch.allclose(fe(xyz1, f1, far, farf), out)
    with pytest.raises(ValueError):
        layers.FlowEmbedding(k=10, in_channels=6, mlp=(16,), corr="dot")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    """CUDA runs the tensor path; on these clouds (no float32 border case) it matches both CPU paths."""
    xyz, centres = _cloud(2, 500, 10), _cloud(2, 50, 11)
    cuda = torch.device("cuda")
    assert torch.equal(kernels.farthest_point_sample(xyz, 64), kernels.farthest_point_sample(xyz.to(cuda), 64).cpu())
    gpu = kernels.ball_query(xyz.to(cuda), centres.to(cuda), 0.3, 16).cpu()
    assert torch.equal(kernels.ball_query(xyz, centres, 0.3, 16, backend="torch"), gpu)
    assert torch.equal(kernels.ball_query(xyz, centres, 0.3, 16), gpu)
    gpu_knn = kernels.knn(xyz.to(cuda), centres.to(cuda), 10)[1].cpu()
    assert torch.equal(kernels.knn(xyz, centres, 10, backend="torch")[1], gpu_knn)
    assert torch.equal(kernels.knn(xyz, centres, 10)[1], gpu_knn)
    net = layers.SetAbstraction(32, 0.4, 8, 0, (8,)).eval()
    with torch.no_grad():
        cpu_out = net(xyz)[1]
        gpu_out = net.to(cuda)(xyz.to(cuda))[1].cpu()
    torch.testing.assert_close(cpu_out, gpu_out, rtol=1e-4, atol=1e-5)
