"""Checkpoints hold only tensors and plain values: unsafe pickles are refused, saving keeps them loadable,
and a loaded network is folded for inference."""

import collections
import pickle

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from kittiodom.errors import InputError  # noqa: E402
from kittiodom.estimators.deep import checkpoint as ckpt  # noqa: E402
from kittiodom.estimators.deep.config import preset  # noqa: E402
from kittiodom.estimators.deep.loss import UncertaintyLoss  # noqa: E402
from kittiodom.estimators.deep.model import OdometryNet  # noqa: E402

MARK = []


class Payload:
    """Stands for anything a checkpoint must not contain; unpickling it would run code."""

    def __reduce__(self):
        return (MARK.append, ("unpickled",))


def _payload(net=None):
    """A checkpoint as training writes one (every kind of content it has)."""
    torch.manual_seed(0)
    net = net or OdometryNet(preset("tiny"))
    crit = UncertaintyLoss("comp")
    opt = torch.optim.Adam(list(net.parameters()) + list(crit.parameters()), lr=1e-3)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=2, gamma=0.5)
    g = torch.Generator().manual_seed(0)
    clouds = [torch.rand(2, n, 3, generator=g) * 20 for n in (300, 100, 300, 100)]
    rot, trans = net.train()(*clouds)
    loss, _ = crit(rot, trans, torch.zeros(2, 3), torch.zeros(2, 3))
    loss.backward()
    opt.step()
    sched.step()
    return {
        "format": ckpt.FORMAT, "version": "0", "iteration": 1, "model_config": net.config.to_dict(),
        "train_config": {"preset": "tiny", "lr": 1e-3, "device": "cpu"}, "sampling": {"name": "400+200", "split": True},
        "labels": "euler", "stats": {"mean": [0.0] * 6, "std": [1.0] * 6}, "model": net.state_dict(),
        "loss": crit.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
        "scaler": torch.amp.GradScaler("cuda", enabled=False).state_dict(), "epoch": 1, "complete": False,
        "best": {"epoch": 1, "score": np.float64(0.5)}, "history": [{"epoch": 1, "w": [np.float32(0.1)]}],
        "rng": {"torch": torch.get_rng_state()},
    }


def test_a_pickled_object_is_refused_in_one_line(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": ckpt.FORMAT, "model": {}, "extra": Payload()}, path)
    with pytest.raises(InputError) as err:
        ckpt.load(path)
    message = str(err.value)
    assert "\n" not in message and str(path) in message and "refused" in message
    assert MARK == []  # nothing was unpickled
    # a whole pickled module (what torch.save(model) writes) is refused too
    whole = tmp_path / "module.pt"
    torch.save(OdometryNet(preset("tiny")), whole)
    with pytest.raises(InputError, match="refused: the checkpoint holds a pickled") as err:
        ckpt.load(whole)
    assert "\n" not in str(err.value) and str(whole) in str(err.value)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_unreadable_and_foreign_files_are_one_line_errors(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="unreadable checkpoint") as err:
        ckpt.load(bad)
    assert "\n" not in str(err.value) and str(bad) in str(err.value)
    raw = tmp_path / "raw.pkl"
    raw.write_bytes(pickle.dumps({"format": ckpt.FORMAT}))
    with pytest.raises(InputError):
        ckpt.load(raw)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(InputError, match="not a kittiodom-deep/1 checkpoint"):
        ckpt.load(foreign)
    with pytest.raises(InputError, match="checkpoint not found"):
        ckpt.load(tmp_path / "missing.pt")


def test_training_checkpoints_round_trip_with_weights_only(tmp_path):
    payload = _payload()
    path = tmp_path / "last.pt"
    ckpt.save(path, payload)
    again = ckpt.load(path)
    assert again["best"] == {"epoch": 1, "score": 0.5} and type(again["best"]["score"]) is float
    assert again["history"][0]["w"] == [pytest.approx(0.1)]
    assert torch.equal(again["rng"]["torch"], payload["rng"]["torch"])
    assert isinstance(again["model"], collections.OrderedDict)
    for name, value in payload["model"].items():
        assert torch.equal(value, again["model"][name])
    # everything restores: weights, optimizer, scheduler, RNG
    net = OdometryNet(preset("tiny"))
    net.load_state_dict(again["model"])
    opt = torch.optim.Adam(list(net.parameters()) + list(UncertaintyLoss("comp").parameters()), lr=1e-3)
    opt.load_state_dict(again["optimizer"])
    torch.optim.lr_scheduler.StepLR(opt, step_size=2).load_state_dict(again["scheduler"])
    torch.set_rng_state(again["rng"]["torch"])
    # what the previous version wrote (torch.save of the same dict, no conversion) loads as well
    old = tmp_path / "old.pt"
    torch.save({k: v for k, v in payload.items() if k not in ("best", "history")}, old)
    assert ckpt.load(old)["epoch"] == 1


def test_save_refuses_what_could_not_be_loaded(tmp_path):
    with pytest.raises(TypeError, match="not loadable with weights_only"):
        ckpt.save(tmp_path / "x.pt", {"format": ckpt.FORMAT, "extra": Payload()})
    assert not (tmp_path / "x.pt").exists()
    out = ckpt.plain({"a": np.arange(3), "b": (np.int64(2), np.bool_(True))})
    assert torch.equal(out["a"], torch.arange(3)) and out["b"] == (2, True) and type(out["b"][0]) is int


def test_build_model_folds_batch_norm_for_inference():
    payload = _payload()
    net = OdometryNet(preset("tiny"))
    net.load_state_dict(payload["model"])
    net.eval()
    folded, codec = ckpt.build_model(payload)
    plain_net, _ = ckpt.build_model(payload, fold=False)
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in folded.modules())
    assert any(isinstance(m, torch.nn.BatchNorm1d) for m in plain_net.modules()) and not plain_net.training
    g = torch.Generator().manual_seed(1)
    clouds = [torch.rand(1, n, 3, generator=g) * 20 for n in (300, 100, 300, 100)]
    with torch.no_grad():
        for a, b, c in zip(net(*clouds), folded(*clouds), plain_net(*clouds), strict=True):
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)
            assert torch.equal(c, a)
    assert codec.rotation_outputs == 3
