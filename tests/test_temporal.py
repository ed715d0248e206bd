"""The temporal model (paper Section 4.3): levels, windows, frozen base, training, resume, estimator."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_deep_shards_fixture import make_shards  # noqa: E402

from kittiodom.app.cli import main  # noqa: E402
from kittiodom.estimators.deep.config import train_config  # noqa: E402
from kittiodom.estimators.deep.temporal import features as tf  # noqa: E402
from kittiodom.estimators.deep.temporal.config import LEVELS, TemporalConfig, TemporalTrainConfig  # noqa: E402
from kittiodom.estimators.deep.temporal.model import TemporalNet  # noqa: E402
from kittiodom.estimators.deep.temporal.saved import load_temporal  # noqa: E402
from kittiodom.estimators.deep.temporal.train import train_temporal  # noqa: E402
from kittiodom.estimators.deep.train import train  # noqa: E402
from kittiodom.estimators.deep.train_common import open_shards  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def setup(tmp_path_factory, one_torch_thread_module):
    root = tmp_path_factory.mktemp("temporal")
    shards = make_shards(root / "shards", frames=10, nonground=384, ground=128)
    base = root / "base"
    train(shards, base, train_config("tiny", epochs=1, iterations=1), show_progress=False)
    return shards, base


def _train(setup, out, level="fclf", epochs=2, run_length=4, batch_size=4, **model):
    shards, base = setup
    cfg = TemporalConfig(level=level, **model)
    tc = TemporalTrainConfig(epochs=epochs, batch_size=batch_size, lr_step=100, run_length=run_length)
    return train_temporal(str(base), shards, out, cfg, tc, val_shards=shards, show_progress=False)


@pytest.mark.parametrize("level", LEVELS)
def test_cache_and_output_shapes_for_each_level(setup, tmp_path, level):
    shards, base_dir = setup
    base = tf.base_from_run(base_dir)
    ds = open_shards(shards)
    cache = tf.read_cache(tf.build_cache(base, ds, level, tmp_path, "train", show_progress=False))
    items = len(ds.frame_index) if level == "pref" else len(ds)
    shapes = tf.level_shapes(base.config, level)
    assert {k: tuple(v.shape) for k, v in cache.items()} == {k: (items, *s) for k, s in shapes.items()}
    assert sum(v[0].numel() * 4 for v in cache.values()) == tf.bytes_per_item(base.config, level)
    cfg = TemporalConfig(level=level)
    net = TemporalNet(cfg, base.config, 3, base.trainable).eval()
    w = tf.windows(ds, cfg.steps)
    rot, trans = net(tf.WindowInputs(cache, level, ds, w).batch(np.arange(len(ds)), torch.device("cpu")))
    assert rot.shape == (len(ds), 3) and trans.shape == (len(ds), 3)
    if level == "fclf":  # the cached vector is exactly what the base's heads see for the pair
        pair = ds.pair(3)
        clouds = [torch.from_numpy(a)[None] for a in (pair.source_nonground, pair.source_ground,
                                                       pair.target_nonground, pair.target_ground)]
        _, _, feats = base.net(*clouds, return_features=True)
        assert torch.allclose(feats["FCLF"][0], cache["fclf"][3], atol=1e-4)


def test_windows_chain_pairs_and_pad_at_the_start(setup):
    ds = open_shards(setup[0])
    w = tf.windows(ds, 4)
    assert w.shape == (9, 4)
    assert w[0].tolist() == [0, 0, 0, 0] and w[1].tolist() == [0, 0, 0, 1] and w[2].tolist() == [0, 0, 1, 2]
    assert w[8].tolist() == [5, 6, 7, 8]
    assert np.all(w[:, -1] == np.arange(9))  # the last pair is the predicted one


def test_an_epoch_keeps_the_rebalancing_and_batches_share_pairs(setup, monkeypatch):
    ds = open_shards(setup[0])
    repeats = np.array([1, 3, 1, 1, 2, 1, 1, 1, 1])
    monkeypatch.setattr(ds, "repeats", repeats)
    order = tf.epoch_order(ds, run_length=2, seed=0, epoch=0)
    assert np.array_equal(np.bincount(order, minlength=9), repeats)  # window i appears repeats[i] times
    others = [tf.epoch_order(ds, run_length=2, seed=0, epoch=e) for e in (1, 2, 3)]
    assert any(not np.array_equal(order, o) for o in others)  # reshuffled each epoch
    assert np.array_equal(order, tf.epoch_order(ds, run_length=2, seed=0, epoch=0))  # and seeded
    w = tf.windows(ds, 4)
    batch = tf.WindowInputs({"fclf": torch.arange(9.0)[:, None]}, "fclf", ds, w).batch(order[:6], torch.device("cpu"))
    assert len(batch["fclf"]) < 6 * 4  # each distinct pair once
    assert torch.equal(batch["fclf"][batch["index"]][..., 0], torch.from_numpy(w[order[:6]]).float())


@pytest.mark.parametrize("level", ["posf", "pref"])
def test_gradients_reach_the_temporal_layers_and_not_the_frozen_base(setup, tmp_path, level):
    shards, base_dir = setup
    base = tf.base_from_run(base_dir)
    ds = open_shards(shards)
    cache = tf.read_cache(tf.build_cache(base, ds, level, tmp_path, "train", show_progress=False))
    net = TemporalNet(TemporalConfig(level=level, dropout=0.0), base.config, 3, base.trainable).train()
    before = {k: v.clone() for k, v in base.trainable.state_dict().items()}
    rot, trans = net(tf.WindowInputs(cache, level, ds, tf.windows(ds, 4)).batch(np.arange(6), torch.device("cpu")))
    (rot.square().sum() + trans.square().sum()).backward()
    relearned = net.post if level == "posf" else net.flow
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in relearned.parameters())
    assert all(p.grad is not None for p in net.lstm.parameters())
    assert all(p.grad is None and not p.requires_grad for p in base.trainable.parameters())
    assert all(p.grad is None for p in base.net.parameters())
    torch.optim.SGD(net.parameters(), lr=1.0).step()
    assert all(torch.equal(before[k], v) for k, v in base.trainable.state_dict().items())  # the base is untouched


def test_a_tiny_configuration_overfits_a_few_windows(setup, tmp_path):
    # All 9 windows in one batch: with batches of 4 the batch-norm statistics and the shuffle make
    # the curve noisy (3.3–5.9× over bases and seeds); full batches give 4.9–5.2× in eval mode.
    summary = _train(setup, tmp_path / "t", epochs=100, dropout=0.0, run_length=1, batch_size=9)
    train_errors = [r["train_error"] for r in summary["history"]]
    errors = [r["val_error"] for r in summary["history"]]
    assert summary["complete"] and len(errors) == 100
    assert min(train_errors[-5:]) < train_errors[0] / 20, (train_errors[0], train_errors[-5:])  # ≥ 62× measured
    assert min(errors[-5:]) < errors[0] / 4, (errors[0], errors[-5:])  # the running statistics lag the fit


def test_resume_is_exact_and_the_checkpoint_round_trips(setup, tmp_path):
    _train(setup, tmp_path / "full", epochs=3)
    shards, base = setup
    cfg, tc = TemporalConfig(), TemporalTrainConfig(epochs=3, batch_size=4, lr_step=100)
    from kittiodom.estimators.deep.temporal.train import TemporalTrainer

    TemporalTrainer(str(base), shards, tmp_path / "cut", cfg, tc, val_shards=shards, show_progress=False,
                    stop_after=2).run()
    train_temporal(str(base), shards, tmp_path / "cut", cfg, tc, val_shards=shards, resume=True,
                   show_progress=False)
    a = torch.load(tmp_path / "full" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "cut" / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    net, base_model, payload = load_temporal(tmp_path / "full")
    saved = TemporalNet(cfg, base_model.config, 3)
    saved.load_state_dict(torch.load(tmp_path / "full" / "best.pt", weights_only=True)["model"])
    x = {"fclf": torch.randn(5, base_model.config.flat_features), "index": torch.tensor([[0, 1, 2, 3], [1, 2, 3, 4]])}
    assert torch.equal(net(x)[0], saved.eval()(x)[0])
    with pytest.raises(Exception, match="pass --resume"):
        _train(setup, tmp_path / "full", epochs=3)


def test_bad_input_gives_one_line(setup, tmp_path, capsys):
    shards, base = setup
    cases = [
        (["--from", str(tmp_path), "--features", "fclf"], "run.json"),
        (["--from", str(base), "--features", "conv5"], "choose one of fclf, posf, pref"),
        (["--from", str(base), "--features", "fclf", "--window", "11"], "shorter than the window of 11"),
        (["--from", str(base), "--features", "fclf", "--window", "1"], "window must be"),
    ]
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    (unfinished / "run.json").write_text((base / "run.json").read_text())
    (unfinished / ".kittiodom-output.json").write_text((base / ".kittiodom-output.json").read_text())
    cases.append((["--from", str(unfinished), "--features", "fclf"], "no finished iteration"))
    for i, (args, message) in enumerate(cases):
        code = main(["train-temporal", *args, "--shards", str(shards), "--out", str(tmp_path / f"o{i}"),
                     "--no-progress"])
        err = capsys.readouterr().err.strip()
        assert code == 2 and message in err and len(err.splitlines()) == 1, (args, err)
        assert not (tmp_path / f"o{i}" / "best.pt").exists()


@pytest.mark.slow
def test_online_estimator_is_causal_and_matches_training_windows(tmp_path, capsys):
    sim, shards, base, temporal, out = (tmp_path / n for n in ("sim", "shards", "base", "temporal", "eval"))
    assert main(["simulate", "--out", str(sim), "--sequence-id", "00", "--frames", "0:9", "--seed", "5",
                 "--azimuth-steps", "300", "--workers", "1", "--no-progress"]) == 0
    assert main(["prepare", "--dataset", str(sim), "--sequences", "00", "--train-sequences", "00",
                 "--sampling", "400+200", "--out", str(shards)]) == 0
    assert main(["train", "--shards", str(shards), "--out", str(base), "--preset", "tiny", "--iterations", "1",
                 "--epochs", "1"]) == 0
    assert main(["train-temporal", "--from", str(base), "--features", "posf", "--shards", str(shards),
                 "--out", str(temporal), "--epochs", "2", "--no-progress"]) == 0
    capsys.readouterr()

    from kittiodom.dataset import KittiOdometry
    from kittiodom.estimators.base import Frame
    from kittiodom.estimators.deep.temporal.estimator import DeepTemporalEstimator

    seq = KittiOdometry(sim).sequence("00")
    est = DeepTemporalEstimator(DeepTemporalEstimator.build_config({"checkpoint": str(temporal)}))
    online = [est.step(Frame(i, seq.scan(i))) for i in range(9)]
    assert online[0] is None
    T_online = np.stack([r.transformation for r in online[1:]])
    # the training windows over the cached features give the same estimates (same sampling, same padding)
    net, b, _ = load_temporal(temporal)
    ds = open_shards(shards)
    cache = tf.read_cache(tf.build_cache(b, ds, "posf", temporal / "cache", "train", show_progress=False))
    consecutive = np.flatnonzero(~ds.pair_table["identity"])
    inputs = tf.WindowInputs(cache, "posf", ds, tf.windows(ds, net.config.steps)).batch(consecutive, torch.device("cpu"))
    with torch.no_grad():
        T_train = b.codec.decode(*(t.numpy() for t in net(inputs)))
    order = np.argsort(ds.pair_table["source_frame"][consecutive])
    assert np.allclose(T_online, T_train[order], atol=1e-4)
    # no future frame reaches an estimate: other scans after frame 6 leave the first six estimates unchanged
    est.reset()
    other = [est.step(Frame(i, seq.scan(i if i < 7 else 0))) for i in range(9)]
    assert all(np.array_equal(a.transformation, c.transformation) for a, c in zip(online[1:7], other[1:7], strict=True))
    assert not np.allclose(online[8].transformation, other[8].transformation)

    assert main(["evaluate", "--estimator", f"deep-temporal:{temporal}", "--dataset", str(sim), "--sequences", "00",
                 "--out", str(out), "--no-plots", "--quiet"]) == 0
    import csv

    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert rows[0]["sequence"] == "00" and int(rows[0]["frames"]) == 9
    assert int(rows[0]["failed_frames"]) == 0 and math.isfinite(float(rows[0]["rte_m"]))
    # the report's temporal table: the temporal variant beside the registration model it was built on
    assert main(["evaluate", "--estimator", f"deep:{base}", "--dataset", str(sim), "--sequences", "00",
                 "--out", str(tmp_path / "eval-deep"), "--no-plots", "--quiet"]) == 0
    assert main(["report", str(out), str(tmp_path / "eval-deep"), "--out", str(tmp_path / "report")]) == 0
    md = (tmp_path / "report" / "report.md").read_text()
    section = md.split("## Temporal model", 1)[1].split("\n## ", 1)[0]
    assert "temporal, POSF, window 5" in section and "registration, iteration 1" in section
    table = list(csv.DictReader(open(tmp_path / "report" / "tables" / "temporal.csv")))
    assert {r["model"] for r in table} == {"temporal, POSF, window 5", "registration, iteration 1"}
    assert all(float(r["runtime_ms_per_frame"]) > 0 for r in table)
    capsys.readouterr()
    code = main(["evaluate", "--estimator", f"deep-temporal:{temporal}", "--dataset", str(sim), "--sequences", "00",
                 "--frames", "0:3", "--out", str(tmp_path / "short"), "--no-plots", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "fewer than the 5" in err and len(err.splitlines()) == 1, err


def test_a_cache_larger_than_memory_is_read_from_disk_with_the_same_batches(setup, tmp_path):
    shards, base_dir = setup
    base = tf.base_from_run(base_dir)
    ds = open_shards(shards)
    path = tf.build_cache(base, ds, "pref", tmp_path, "train", show_progress=False)
    w = tf.windows(ds, 4)
    memory = tf.WindowInputs(tf.read_cache(path), "pref", ds, w).batch(np.array([8, 0, 3, 3]), torch.device("cpu"))
    disk_cache = tf.read_cache(path, memory_limit=0)
    assert not isinstance(disk_cache["xyz"], torch.Tensor)
    disk = tf.WindowInputs(disk_cache, "pref", ds, w).batch(np.array([8, 0, 3, 3]), torch.device("cpu"))
    assert disk.keys() == memory.keys() and all(torch.equal(disk[k], memory[k]) for k in memory)
