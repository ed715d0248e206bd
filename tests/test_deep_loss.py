"""Label codecs, the uncertainty loss, adaptive OHEM and the hierarchical residual."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from kittiodom.estimators.deep.inference import move_points  # noqa: E402
from kittiodom.estimators.deep.loss import LabelCodec, LabelStats, UncertaintyLoss, ohem_fraction  # noqa: E402
from kittiodom.labels import residual  # noqa: E402
from kittiodom.transforms import from_vector, inverse, rotation_angle  # noqa: E402


def _random_T(n, seed, rot=0.05, trans=1.0):
    rng = np.random.default_rng(seed)
    return from_vector(np.concatenate([rng.normal(0, rot, (n, 3)), rng.normal(0, trans, (n, 3))], 1))


def test_stats_and_floor():
    T = _random_T(50, 0)
    T[:, 2, 3] = 0.0  # a component that never varies
    stats = LabelStats.of(T)
    assert stats.std[5] == pytest.approx(1e-3) and stats.std[0] > 0.01


@pytest.mark.parametrize("kind", ["euler", "tmat"])
def test_codec_round_trip(kind):
    T = _random_T(20, 1)
    codec = LabelCodec(kind, LabelStats.of(T))
    rot, trans = codec.encode(T)
    assert rot.shape == (20, codec.rotation_outputs) and trans.shape == (20, 3)
    assert abs(trans.mean()) < 1e-9 and trans.std() == pytest.approx(1.0)
    np.testing.assert_allclose(codec.decode(rot, trans), T, atol=1e-9)
    noisy = codec.decode(rot + 0.01, trans)
    Rs = noisy[:, :3, :3]
    np.testing.assert_allclose(Rs @ np.swapaxes(Rs, 1, 2), np.broadcast_to(np.eye(3), (20, 3, 3)), atol=1e-9)


def test_comp_and_indiv_losses():
    rot, trans = torch.zeros(4, 3), torch.zeros(4, 3)
    rot_t = torch.tensor([[3.0, 4.0, 0.0]] * 4)
    trans_t = torch.tensor([[0.0, 0.0, 1.0]] * 4)
    comp = UncertaintyLoss("comp")
    loss, err = comp(rot, trans, rot_t, trans_t)
    assert loss.item() == pytest.approx(5.0 + 1.0) and err.item() == pytest.approx(6.0)
    with torch.no_grad():
        comp.w.copy_(torch.tensor([np.log(5.0), 0.0]))
    loss, _ = comp(rot, trans, rot_t, trans_t)
    assert loss.item() == pytest.approx(1.0 + np.log(5.0) + 1.0)
    indiv = UncertaintyLoss("indiv")
    assert indiv.w.shape == (6,)
    loss, _ = indiv(rot, trans, rot_t, trans_t)
    assert loss.item() == pytest.approx(3.0 + 4.0 + 1.0)
    loss.backward()
    # d/dw (exp(-w)·e + w) = 1 − e at w = 0, averaged over the batch
    assert torch.allclose(indiv.w.grad, torch.tensor([-2.0, -3.0, 1.0, 1.0, 1.0, 0.0]))


def test_ohem_keeps_hardest_and_grows():
    crit = UncertaintyLoss("comp")
    err = torch.tensor([[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0], [10.0, 0, 0]])
    zero = torch.zeros(4, 3)
    loss, mean_err = crit(err, zero, zero, zero, keep_fraction=0.5)
    assert loss.item() == pytest.approx((10.0 + 3.0) / 2)
    assert mean_err.item() == pytest.approx(4.0)
    fractions = [ohem_fraction(e, 10, 0.5, 0.5) for e in range(10)]
    assert fractions[0] == 0.5 and fractions[5:] == [1.0] * 5
    assert all(a < b for a, b in zip(fractions[:6], fractions[1:6], strict=False))


def test_residual_composition_reproduces_ground_truth():
    T_gt = _random_T(10, 2)
    preds = [_random_T(10, 3 + k, rot=0.02, trans=0.3) for k in range(3)]
    product = np.broadcast_to(np.eye(4), (10, 4, 4)).copy()
    for k, T_hat in enumerate(preds):
        # what training does for iteration k + 2: residual label of the previous product
        R = residual(T_gt, preds[: k + 1])
        product = T_hat @ product
        np.testing.assert_allclose(R @ product, T_gt, atol=1e-12)
        np.testing.assert_allclose(R, T_gt @ inverse(product), atol=1e-12)
    # moving the source by the product and applying the residual lands where T_gt sends it
    pts = torch.from_numpy(np.random.default_rng(4).normal(0, 20, (10, 50, 3)))
    moved = move_points(torch.from_numpy(product), pts)
    via_residual = move_points(torch.from_numpy(R), moved)
    direct = move_points(torch.from_numpy(T_gt), pts)
    assert torch.allclose(via_residual, direct, atol=1e-9)
    assert rotation_angle(R).max() > 0  # the residual is not trivially the identity


def test_shared_normalization_gives_one_scale_to_the_angles_and_one_to_the_translations(tmp_path):
    """On the real labels of KITTI 00: per component, pitch and roll errors are magnified ~7x more
    than yaw's; shared, every angle (and every translation) has one scale, and a trained run
    records the shared statistics it decodes with."""
    from pathlib import Path

    from test_deep_shards_fixture import make_shards

    from kittiodom import kitti
    from kittiodom.estimators.deep import checkpoint as ckpt
    from kittiodom.estimators.deep.config import train_config
    from kittiodom.estimators.deep.train import train
    from kittiodom.labels import camera_to_lidar, frame_to_frame

    kitti_dir = Path(__file__).parent / "data" / "kitti"
    Tr = kitti.read_tr(kitti_dir / "sequences" / "00" / "calib.txt")
    labels = frame_to_frame(camera_to_lidar(kitti.read_poses(kitti_dir / "poses" / "00.txt").poses, Tr))
    component = LabelStats.of(labels)
    assert component.std[2] > 5 * max(component.std[0], component.std[1])  # yaw spreads most
    shared = component.shared()
    np.testing.assert_allclose(shared.std[:3], np.sqrt(np.mean(component.std[:3] ** 2)))
    np.testing.assert_allclose(shared.std[3:], np.sqrt(np.mean(component.std[3:] ** 2)))
    np.testing.assert_array_equal(shared.mean, component.mean)
    codec = LabelCodec("euler", shared)
    np.testing.assert_allclose(codec.decode(*codec.encode(labels[:50])), labels[:50], atol=1e-7)  # 6-digit files

    shards = make_shards(tmp_path / "shards", frames=4, nonground=512, ground=256)
    cfg = train_config("tiny", epochs=1, iterations=1, normalization="shared")
    train(shards, tmp_path / "run", cfg, show_progress=False)
    saved = ckpt.load(tmp_path / "run" / "iter_1" / "best.pt")
    assert saved["train_config"]["normalization"] == "shared"
    std = np.asarray(saved["stats"]["std"])
    assert np.ptp(std[:3]) == 0 and np.ptp(std[3:]) == 0
