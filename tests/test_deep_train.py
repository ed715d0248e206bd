"""Hierarchical training: overfitting, exact resume, checkpoints, run folder, bad input (CLI)."""

import csv
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_deep_shards_fixture import make_shards  # noqa: E402

from kittiodom.app.cli import main  # noqa: E402
from kittiodom.errors import InputError  # noqa: E402
from kittiodom.estimators.deep import checkpoint as ckpt  # noqa: E402
from kittiodom.estimators.deep.config import train_config  # noqa: E402
from kittiodom.estimators.deep.train import train  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return make_shards(tmp_path_factory.mktemp("deep") / "shards", frames=5, nonground=384, ground=128)


def _metrics(run, k):
    with open(run / f"iter_{k}" / "metrics.csv") as f:
        return list(csv.DictReader(f))


def test_tiny_overfits_a_handful_of_pairs(shards, tmp_path):
    cfg = train_config("tiny", epochs=60, iterations=1, lr=3e-3, lr_step=30, ohem_start=1.0, batch_size=4)
    summary = train(shards, tmp_path / "run", cfg, val_shards=shards, show_progress=False)
    rows = _metrics(tmp_path / "run", 1)
    assert len(rows) == 60 and summary["complete"]
    first, last = float(rows[0]["val_error"]), float(rows[-1]["val_error"])
    assert last <= first / 10, (first, last)  # eval-mode error on the training pairs
    assert float(rows[-1]["val_rte_mean"]) < float(rows[0]["val_rte_mean"]) / 5
    it = summary["iterations"][0]
    assert it["best_epoch"] is not None and it["best_val_error"] <= last + 1e-12


def _tensors(state):
    return {k: v.clone() for k, v in state.items()}


def test_resume_is_exact_and_checkpoints_round_trip(shards, tmp_path):
    """With motion augmentation on: a resumed run draws exactly the motions of an uninterrupted one."""
    cfg = train_config("tiny", epochs=3, iterations=2, batch_size=2, augment=1.0)
    full = train(shards, tmp_path / "full", cfg, val_shards=shards, show_progress=False)
    train(shards, tmp_path / "plain", train_config("tiny", epochs=3, iterations=2, batch_size=2), show_progress=False,
          stop_after=1)
    assert _metrics(tmp_path / "plain", 1)[0]["train_loss"] != _metrics(tmp_path / "full", 1)[0]["train_loss"]
    part = train(shards, tmp_path / "part", cfg, val_shards=shards, show_progress=False, stop_after=4)
    assert not part["complete"] and ckpt.trained_iterations(tmp_path / "part") == 1
    with pytest.raises(InputError, match="--resume"):
        train(shards, tmp_path / "part", cfg, show_progress=False)
    resumed = train(shards, tmp_path / "part", cfg, val_shards=shards, resume=True, show_progress=False)
    assert resumed["complete"] and full["complete"]
    for k in (1, 2):
        a = ckpt.load(tmp_path / "full" / f"iter_{k}" / "last.pt")
        b = ckpt.load(tmp_path / "part" / f"iter_{k}" / "last.pt")
        for name in a["model"]:
            assert torch.equal(a["model"][name], b["model"][name]), (k, name)
        assert a["history"][-1]["train_loss"] == b["history"][-1]["train_loss"]
        assert _metrics(tmp_path / "full", k)[-1]["val_rte_mean"] == _metrics(tmp_path / "part", k)[-1]["val_rte_mean"]

    # a checkpoint holds weights, config, statistics, version, optimizer and RNG state ...
    path = tmp_path / "full" / "iter_2" / "best.pt"
    payload = ckpt.load(path)
    for key in ("model", "model_config", "train_config", "stats", "version", "optimizer", "rng", "sampling"):
        assert key in payload
    from kittiodom import __version__

    assert payload["version"] == __version__ and payload["iteration"] == 2
    # ... and round-trips bit for bit
    copy = tmp_path / "copy.pt"
    ckpt.save(copy, payload)
    again = ckpt.load(copy)
    for name, value in payload["model"].items():
        assert torch.equal(value, again["model"][name]) and value.dtype == again["model"][name].dtype
    assert again["stats"] == payload["stats"] and again["model_config"] == payload["model_config"]
    assert torch.equal(again["rng"]["torch"], payload["rng"]["torch"])
    net_a, codec = ckpt.build_model(payload)
    net_b, _ = ckpt.build_model(again)
    pair = [torch.from_numpy(np.random.default_rng(0).normal(0, 10, (1, n, 3)).astype(np.float32))
            for n in (384, 128, 384, 128)]
    with torch.no_grad():
        assert all(torch.equal(x, y) for x, y in zip(net_a(*pair), net_b(*pair), strict=True))

    run = json.loads((tmp_path / "full" / "run.json").read_text())
    assert [it["iteration"] for it in run["iterations"]] == [1, 2]
    assert run["sampling"]["nonground"] == 384 and run["model_config"]["name"] == "tiny"


def test_cli_train_and_bad_input(shards, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--shards", str(shards), "--out", str(out), "--preset", "tiny", "--iterations", "1",
            "--epochs", "1", "--loss", "indiv", "--labels", "tmat"]
    assert main(args) == 0
    payload = ckpt.load(out / "iter_1" / "last.pt")
    assert payload["labels"] == "tmat" and payload["loss"]["w"].shape == (12,)
    # resuming with another configuration
    assert main(args[:-4] + ["--loss", "comp", "--labels", "tmat", "--resume"]) == 2
    assert "cannot resume: loss is 'indiv' in the run but 'comp' was asked" in capsys.readouterr().err
    assert main(args + ["--resume"]) == 0  # the same configuration: nothing left to do
    before = (out / "iter_1" / "best.pt").read_bytes()
    assert main(args + ["--resume", "--iterations", "2"]) == 0  # one more iteration on top of the first
    assert ckpt.trained_iterations(out) == 2 and (out / "iter_1" / "best.pt").read_bytes() == before
    # resuming on shards sampled differently from the run's
    other = make_shards(tmp_path / "other", frames=3, nonground=512, ground=128)
    assert main(["train", "--shards", str(other)] + args[3:] + ["--resume"]) == 2
    assert "trained on sampling '384+128', the shards are sampled as '512+128'" in capsys.readouterr().err
    # the model does not fit the shards' sampling
    assert main(["train", "--shards", str(shards), "--out", str(tmp_path / "p"), "--preset", "paper"]) == 2
    assert "expects 8000 nonground" in capsys.readouterr().err
    # shards without labels
    unlabelled = make_shards(tmp_path / "unlabelled", frames=3, nonground=384, ground=128, labelled=False)
    assert main(["train", "--shards", str(unlabelled), "--out", str(tmp_path / "u"), "--preset", "tiny"]) == 2
    err = capsys.readouterr().err
    assert "without ground-truth labels" in err and "manifest.json" in err
    assert not (tmp_path / "u").exists()
    if not torch.cuda.is_available():
        assert main(["train", "--shards", str(shards), "--out", str(tmp_path / "c"), "--preset", "tiny",
                     "--device", "cuda"]) == 2
        assert "CUDA is not available" in capsys.readouterr().err


def _parameters(path):
    """A checkpoint's learned parameters (batch-norm running statistics move without a learning rate)."""
    model = ckpt.load(path)["model"]
    return {k: v for k, v in model.items() if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))}


def test_fine_tuning_starts_from_the_source_runs_weights(shards, tmp_path, cli_refuses):
    """``init_from``: each iteration starts from the source run's best weights of that iteration, so a
    fine-tune at a vanishing learning rate keeps them, and a run from scratch does not."""
    src = tmp_path / "src"
    train(shards, src, train_config("tiny", epochs=2, iterations=2, batch_size=2), show_progress=False)
    cfg = train_config("tiny", epochs=1, iterations=2, batch_size=2, lr=1e-12, init_from=str(src))
    train(shards, tmp_path / "ft", cfg, show_progress=False)
    scratch = train_config("tiny", epochs=1, iterations=2, batch_size=2, lr=1e-12, seed=5)
    train(shards, tmp_path / "scratch", scratch, show_progress=False)
    for k in (1, 2):
        a, b = _parameters(src / f"iter_{k}" / "best.pt"), _parameters(tmp_path / "ft" / f"iter_{k}" / "best.pt")
        c = _parameters(tmp_path / "scratch" / f"iter_{k}" / "best.pt")
        assert all(torch.allclose(a[n], b[n], atol=1e-6) for n in a), k
        assert not all(torch.allclose(a[n], c[n], atol=1e-3) for n in a), k
    # init_iterations=1: iteration 2 starts from scratch
    one = train_config("tiny", epochs=1, iterations=2, batch_size=2, lr=1e-12, init_from=str(src), init_iterations=1)
    train(shards, tmp_path / "one", one, show_progress=False)
    for k, same in ((1, True), (2, False)):
        a, b = _parameters(src / f"iter_{k}" / "best.pt"), _parameters(tmp_path / "one" / f"iter_{k}" / "best.pt")
        assert all(torch.allclose(a[n], b[n], atol=1e-6 if same else 1e-3) for n in a) == same, k

    base = ["train", "--shards", str(shards), "--preset", "tiny", "--iterations", "1", "--epochs", "1"]
    cases = [
        (["--init-from", str(tmp_path / "nowhere")], "not a training run folder (no run.json)"),
        (["--param", f"init_from={src}", "--param", "init_iterations=3"],
         "init_iterations=3, but the run has 2 finished iteration(s)"),
        (["--param", f"init_from={src}", "--labels", "tmat"], "the run's labels are 'euler', this run's 'tmat'"),
        (["--param", "init_from=pretrained"], "the run is of preset 'small', this one of 'tiny'"),
    ]
    for i, (extra, message) in enumerate(cases):
        out = tmp_path / f"bad{i}"
        cli_refuses(base + ["--out", str(out)] + extra, message, out)


def test_fine_tuning_may_change_the_loss_mode(shards, tmp_path):
    """``--loss indiv`` from a ``comp`` run: the network starts from the source, the loss weights
    (one per output instead of two) from zero."""
    src = tmp_path / "src"
    train(shards, src, train_config("tiny", epochs=1, iterations=1, batch_size=2), show_progress=False)
    cfg = train_config("tiny", epochs=1, iterations=1, batch_size=2, lr=1e-12, loss="indiv", init_from=str(src))
    train(shards, tmp_path / "ft", cfg, show_progress=False)
    a, b = _parameters(src / "iter_1" / "best.pt"), _parameters(tmp_path / "ft" / "iter_1" / "best.pt")
    assert all(torch.allclose(a[n], b[n], atol=1e-6) for n in a)
    weights = ckpt.load(tmp_path / "ft" / "iter_1" / "best.pt")["loss"]["w"]
    assert weights.shape == (6,) and torch.allclose(weights, torch.zeros(6), atol=1e-6)


def test_keep_iterations_builds_a_new_iteration_on_a_finished_runs_first(shards, tmp_path, monkeypatch):
    from kittiodom.estimators.deep import train as train_module
    from kittiodom.shards import ShardDataset

    seen = []
    original = train_module.Trainer._train_epoch

    def spy(self, net, criterion, optimizer, scaler, loader, codec, labels, priors, *args, **kwargs):
        seen.append(np.array(priors))
        return original(self, net, criterion, optimizer, scaler, loader, codec, labels, priors, *args, **kwargs)

    src = tmp_path / "src"
    train(shards, src, train_config("tiny", epochs=1, iterations=2, batch_size=2), show_progress=False)
    monkeypatch.setattr(train_module.Trainer, "_train_epoch", spy)
    cfg = train_config("tiny", epochs=1, iterations=2, batch_size=2, lr=1e-12, init_from=str(src), keep_iterations=1)
    summary = train(shards, tmp_path / "new", cfg, show_progress=False)
    assert summary["complete"] and ckpt.trained_iterations(tmp_path / "new") == 2
    kept, original_1 = (ckpt.load(r / "iter_1" / "best.pt") for r in (tmp_path / "new", src))
    assert all(torch.equal(kept["model"][n], original_1["model"][n]) for n in original_1["model"])
    assert kept["kept_from"] == str(src / "iter_1" / "best.pt")
    assert not (tmp_path / "new" / "iter_1" / "last.pt").exists()
    assert summary["iterations"][0]["kept_from"] and summary["iterations"][0]["best_epoch"] == 1
    # only iteration 2 trained, on the kept iteration's estimates, from the source's iteration 2 (init_from)
    assert len(seen) == 1
    chain, _ = ckpt.load_chain(src, 1)
    expected = train_module.chain_priors(chain, ShardDataset(shards), 4, torch.device("cpu"), 0, "", show=False)
    np.testing.assert_allclose(seen[0], expected, atol=1e-9)
    new2, src2 = (ckpt.load(r / "iter_2" / "best.pt")["model"] for r in (tmp_path / "new", src))
    weights = [n for n in src2 if "running_" not in n and "num_batches" not in n]  # batch norm's statistics move
    assert weights and all(torch.allclose(new2[n], src2[n], atol=1e-6) for n in weights)
    chain, payloads = ckpt.load_chain(tmp_path / "new")  # what `deep:RUN` loads
    assert len(chain) == 2 and [p["iteration"] for p in payloads] == [1, 2]
    with pytest.raises(InputError, match="keep_iterations needs --init-from"):
        train_config("tiny", iterations=2, keep_iterations=1)
    with pytest.raises(InputError, match="keep_iterations=2 leaves nothing to train"):
        train_config("tiny", iterations=2, keep_iterations=2, init_from=str(src))
    with pytest.raises(InputError, match="keep_iterations=3, but the run has 2 finished"):
        train(shards, tmp_path / "bad", train_config("tiny", iterations=4, keep_iterations=3, init_from=str(src)),
              show_progress=False)
    assert not (tmp_path / "bad").exists()


RETIRED = {"crossfit": [], "later_prior": "chain", "augment_later": None, "keep_from": None}
"""Training settings kittiodom no longer has, at their no-op values."""


def test_a_run_holding_removed_settings_at_their_no_op_values_still_resumes(shards, tmp_path):
    """Its run.json and checkpoints hold removed settings (and the model's ``head``) at the values
    that did nothing: they are ignored; any other value is refused in one line."""
    run = tmp_path / "old"
    cfg = train_config("tiny", epochs=2, iterations=1, batch_size=2)
    train(shards, run, cfg, show_progress=False, stop_after=1)
    summary = json.loads((run / "run.json").read_text())
    summary["train_config"].update(RETIRED)
    summary["model_config"]["head"] = "flatten"
    (run / "run.json").write_text(json.dumps(summary))
    for name in ("last.pt", "best.pt"):
        payload = ckpt.load(run / "iter_1" / name)
        payload["train_config"].update(RETIRED)
        payload["model_config"]["head"] = "flatten"
        ckpt.save(run / "iter_1" / name, payload)
    with pytest.raises(InputError, match="cannot resume: batch_size is 2 in the run but 4 was asked"):
        train(shards, run, train_config("tiny", epochs=2, iterations=1, batch_size=4), resume=True,
              show_progress=False)
    assert train(shards, run, cfg, resume=True, show_progress=False)["complete"]
    assert len(ckpt.load_chain(run)[0]) == 1
    summary = json.loads((run / "run.json").read_text())
    summary["train_config"]["later_prior"] = "truth"
    (run / "run.json").write_text(json.dumps(summary))
    with pytest.raises(InputError, match=r"later_prior = 'truth' is a setting kittiodom no longer has"):
        train(shards, run, cfg, resume=True, show_progress=False)
    payload = ckpt.load(run / "iter_1" / "best.pt")
    payload["model_config"]["head"] = "pool"
    ckpt.save(run / "iter_1" / "best.pt", payload)
    with pytest.raises(InputError, match=r"head = 'pool' is a setting kittiodom no longer has"):
        ckpt.load_chain(run)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_mixed_precision_training_and_resume(shards, tmp_path):
    cfg = train_config("tiny", epochs=2, iterations=2, batch_size=2, device="cuda")
    full = train(shards, tmp_path / "full", cfg, val_shards=shards, show_progress=False)
    assert full["complete"] and ckpt.load(tmp_path / "full" / "iter_1" / "last.pt")["train_config"]["amp"]
    train(shards, tmp_path / "part", cfg, val_shards=shards, show_progress=False, stop_after=3)
    resumed = train(shards, tmp_path / "part", cfg, val_shards=shards, resume=True, show_progress=False)
    assert resumed["complete"]
    for it in resumed["iterations"]:
        assert np.isfinite(it["best_val_rte_mean"])


def test_planning_ahead_trains_bit_identical_weights(shards, tmp_path, monkeypatch):
    """The index selection computed one batch ahead in a thread (the default on CPU) changes no weight."""
    from kittiodom.estimators.deep.model import OdometryNet
    from kittiodom.estimators.deep.train import Trainer

    calls = []
    real_plan = OdometryNet.plan
    monkeypatch.setattr(OdometryNet, "plan", lambda self, *a: calls.append(1) or real_plan(self, *a))
    cfg = train_config("tiny", epochs=2, iterations=1, batch_size=2, augment=1.0)
    weights = {}
    for ahead in (False, True):
        monkeypatch.setattr(Trainer, "plan_ahead", ahead)
        train(shards, tmp_path / str(ahead), cfg, val_shards=shards, show_progress=False)
        weights[ahead] = ckpt.load(tmp_path / str(ahead) / "iter_1" / "last.pt")["model"]
        assert bool(calls) == ahead  # the planned run used its plans, the other computed them in the step
    assert weights[True].keys() == weights[False].keys()
    for name, value in weights[False].items():
        assert torch.equal(value, weights[True][name]), name


def test_a_run_saved_before_settings_were_added_resumes_and_grows(shards, tmp_path):
    """A run.json and checkpoints without the settings added since (``best_by``, the model's
    ``grouping``) read as those settings' old behaviour: the run resumes and trains another
    iteration."""
    run = tmp_path / "old"
    cfg = train_config("tiny", epochs=2, iterations=1, batch_size=2)
    train(shards, run, cfg, show_progress=False, stop_after=1)
    summary = json.loads((run / "run.json").read_text())
    del summary["train_config"]["best_by"], summary["model_config"]["grouping"]
    (run / "run.json").write_text(json.dumps(summary))
    for name in ("last.pt", "best.pt"):
        payload = ckpt.load(run / "iter_1" / name)
        del payload["train_config"]["best_by"], payload["model_config"]["grouping"]
        ckpt.save(run / "iter_1" / name, payload)
    assert train(shards, run, cfg, resume=True, show_progress=False)["complete"]
    grown = train(shards, run, train_config("tiny", epochs=2, iterations=2, batch_size=2), resume=True,
                  show_progress=False)
    assert grown["complete"] and len(ckpt.load_chain(run)[0]) == 2
