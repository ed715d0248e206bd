"""The ``deep`` and ``deep+icp`` estimators on a trained tiny run."""

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from kittiodom.estimators.base import Frame  # noqa: E402
from kittiodom.estimators.deep import checkpoint as ckpt  # noqa: E402
from kittiodom.estimators.deep.estimator import _as_input  # noqa: E402
from kittiodom.estimators.deep.train import default_config, predict, rte_rre, train  # noqa: E402
from kittiodom.estimators.registry import create  # noqa: E402
from test_deep_shards_fixture import make_shards  # noqa: E402

from kittiodom.errors import InputError  # noqa: E402
from kittiodom.kitti import read_scan  # noqa: E402
from kittiodom.shards import ShardDataset  # noqa: E402

SCANS = Path(__file__).resolve().parent / "data" / "kitti" / "sequences" / "00" / "velodyne"


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("deep_est")
    shards = make_shards(root / "shards", frames=5, nonground=1024, ground=256)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    cfg = default_config("tiny", epochs=25, iterations=2, lr=3e-3, lr_step=15, ohem_start=1.0)
    train(shards, root / "run", cfg, val_shards=shards, show_progress=False)
    torch.set_num_threads(before)
    return shards, root / "run"


def _pair(shards, i):
    p = ShardDataset(shards).pair(i)
    return (p.source_nonground, p.source_ground), (p.target_nonground, p.target_ground), p.T


def test_deep_composes_its_iterations(run):
    shards, run_dir = run
    src, tgt, T_gt = _pair(shards, 1)
    one = create(f"deep:{run_dir}", {"iterations": "1"})
    both = create("deep", {"checkpoint": str(run_dir)})
    assert len(one.chain) == 1 and len(both.chain) == 2
    T1 = one.register(src, tgt)
    T12 = both.register(src, tgt)
    # iteration 2 sees the source moved by iteration 1 and its estimate is composed on the left
    clouds = both._clouds(_as_input(src), _as_input(tgt))
    T2 = predict(both.chain[1:], clouds, prior=T1[None])[0]
    np.testing.assert_allclose(T12, T2, atol=1e-12)
    np.testing.assert_allclose(T1, predict(both.chain[:1], clouds)[0], atol=1e-12)
    R = T12[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    # the trained model is better than no motion on its training pairs
    assert rte_rre(T_gt[None], T12[None])[0][0] < rte_rre(T_gt[None], np.eye(4)[None])[0][0]


def test_deep_icp_refines_the_deep_estimate(run):
    shards, run_dir = run
    est = create(f"deep+icp:{run_dir}", {"icp_max_correspondence_distance": "1.5"})
    deep_err, refined_err = [], []
    for i in range(4):
        (sng, sg), _, T_gt = _pair(shards, i)
        # the target shows the very points of the source, moved by T_gt, so ICP can be exact
        def move(x, T=T_gt):
            return (x @ T[:3, :3].T + T[:3, 3]).astype(np.float32)

        T = est.register((sng, sg), (move(sng), move(sg)))
        refined_err.append(rte_rre(T_gt[None], T[None])[0][0])
        deep_err.append(rte_rre(T_gt[None], est.last_deep[None])[0][0])
        icp_alone = est.icp.register(np.concatenate([sng, sg]), np.concatenate([move(sng), move(sg)]),
                                     init=est.last_deep)
        np.testing.assert_allclose(T, icp_alone, atol=1e-9)  # ICP started from the network's estimate
    assert np.mean(refined_err) < 0.5 * np.mean(deep_err), (deep_err, refined_err)


def test_deep_samples_raw_scans_like_its_shards(run):
    _, run_dir = run
    est = create(f"deep:{run_dir}")
    assert est.sampling.nonground == 1024 and est.sampling.ground == 256
    frames = [Frame(i, read_scan(SCANS / f"{f:06d}.bin"), 0.1 * i) for i, f in enumerate((94, 95))]
    assert est.step(frames[0]) is None
    T = est.step(frames[1])
    assert T.shape == (4, 4) and np.isfinite(T).all()
    prepared = est.preprocess(frames[0].points)
    assert prepared.nonground.shape == (1024, 3) and prepared.ground.shape == (256, 3)


def test_deep_bad_input(run, tmp_path):
    _, run_dir = run
    with pytest.raises(InputError, match="preset 'tiny', not 'paper'"):
        create(f"deep:{run_dir}", {"preset": "paper"})
    with pytest.raises(InputError, match="iterations=3 asked, but the run has 2"):
        create(f"deep:{run_dir}", {"iterations": "3"})
    with pytest.raises(InputError, match="needs a run folder"):
        create("deep")
    with pytest.raises(InputError, match="run folder not found"):
        create(f"deep:{tmp_path / 'nothing'}")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no finished iteration"):
        create(f"deep:{tmp_path / 'empty'}")
    bad = tmp_path / "bad" / "iter_1"
    bad.mkdir(parents=True)
    (bad / "last.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="unreadable checkpoint"):
        ckpt.load(bad / "last.pt")
    est = create(f"deep:{run_dir}")
    with pytest.raises(InputError, match="samples 96 nonground points inside the network, but the data has only 50"):
        est.register((np.zeros((50, 3)), np.zeros((256, 3))), (np.zeros((50, 3)), np.zeros((256, 3))))
