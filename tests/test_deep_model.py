"""The registration network: the paper's layer shapes, gradients, presets and sampling checks."""

import pytest

torch = pytest.importorskip("torch")

from kittiodom.errors import InputError  # noqa: E402
from kittiodom.estimators.deep.config import PRESETS, ModelConfig, preset  # noqa: E402
from kittiodom.estimators.deep.model import OdometryNet  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _clouds(B, n, m, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [(torch.rand(B, k, 3, generator=g) - 0.5) * 60.0 for k in (n, m, n, m)]


def test_paper_preset_layer_shapes_and_gradients():
    torch.manual_seed(0)
    net = OdometryNet(preset("paper"))
    shapes = {}
    for name in ("ground", "sa1", "sa2", "post"):
        getattr(net, name).register_forward_hook(
            lambda m, i, o, name=name: shapes.setdefault(name, []).append((tuple(o[0].shape), tuple(o[1].shape)))
        )
    rot, trans, feats = net(*_clouds(1, 8000, 4000), return_features=True)
    assert shapes["ground"][0] == ((1, 400, 3), (1, 400, 128))
    assert shapes["sa1"][0] == ((1, 1500, 3), (1, 1500, 96))
    assert shapes["sa2"][0] == ((1, 800, 3), (1, 800, 128))
    src, tgt = feats["PREF"]
    assert src.xyz.shape == (1, 1200, 3) and src.features.shape == tgt.features.shape == (1, 1200, 128)
    assert feats["POSF"].shape == (1, 1200, 128)
    assert shapes["post"][0] == ((1, 300, 3), (1, 300, 64))
    assert feats["FCLF"].shape == (1, 19200)
    assert rot.shape == trans.shape == (1, 3)
    assert net.rotation_head[0].in_features == 19200 and net.rotation_head[0].out_features == 128
    assert abs(net.dropout.p - 0.4) < 1e-12
    (rot.square().sum() + trans.square().sum()).backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert missing == []


def test_siamese_weights_are_shared():
    net = OdometryNet(preset("tiny")).eval()
    a, b, c, d = _clouds(1, 300, 100, seed=1)
    with torch.no_grad():
        _, _, f = net(a, b, c, d, return_features=True)
        _, _, g = net(c, d, a, b, return_features=True)
    assert torch.equal(f["PREF"][0].features, g["PREF"][1].features)


def test_6k_preset_has_no_ground_branch():
    net = OdometryNet(preset("6k")).eval()
    assert net.ground is None
    g = torch.Generator().manual_seed(2)
    src, tgt = ((torch.rand(1, 6000, 3, generator=g) - 0.5) * 60 for _ in range(2))
    empty = torch.zeros(1, 0, 3)
    with torch.no_grad():
        rot, trans, f = net(src, empty, tgt, empty, return_features=True)
    assert f["POSF"].shape == (1, 1200, 128) and f["FCLF"].shape == (1, 19200) and trans.shape == (1, 3)


def test_tmat_has_nine_rotation_outputs():
    net = OdometryNet(preset("tiny"), rotation_outputs=9).eval()
    with torch.no_grad():
        rot, trans = net(*_clouds(2, 200, 80))
    assert rot.shape == (2, 9) and trans.shape == (2, 3)


def test_configs_round_trip_and_validate():
    for name in PRESETS:
        cfg = preset(name)
        assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert preset("paper").embedded_points == 1200 and preset("paper").flat_features == 19200
    with pytest.raises(InputError, match="unknown preset"):
        preset("huge")


def test_sampling_checks():
    paper = preset("paper")
    paper.check_sampling({"name": "8k4k", "nonground": 8000, "ground": 4000, "split": True})
    with pytest.raises(InputError, match="expects 8000 nonground"):
        paper.check_sampling({"name": "4k2k", "nonground": 4000, "ground": 2000, "split": True})
    with pytest.raises(InputError, match="split"):
        paper.check_sampling({"name": "6k", "nonground": 6000, "ground": 0, "split": False})
    with pytest.raises(InputError, match="unsplit"):
        preset("6k").check_sampling({"name": "8k4k", "nonground": 8000, "ground": 4000, "split": True})
    preset("4k2k").check_sampling({"name": "4k2k", "nonground": 4000, "ground": 2000, "split": True})
    with pytest.raises(InputError, match="only 100"):
        preset("small").check_sampling({"name": "100+50", "nonground": 100, "ground": 50, "split": True})
