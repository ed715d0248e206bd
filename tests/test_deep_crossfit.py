"""Later iterations over kept or held-out earlier ones: ``keep_iterations`` and ``--crossfit``."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_deep_shards_fixture import make_shards  # noqa: E402

from kittiodom.errors import InputError  # noqa: E402
from kittiodom.estimators.deep import checkpoint as ckpt  # noqa: E402
from kittiodom.estimators.deep import train as train_module  # noqa: E402
from kittiodom.estimators.deep.train import chain_priors, default_config, train  # noqa: E402
from kittiodom.labels import residual  # noqa: E402
from kittiodom.shards import ShardDataset  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SIZE = {"frames": 5, "nonground": 384, "ground": 128}


@pytest.fixture(scope="module")
def data(tmp_path_factory, one_torch_thread_module):
    """Shards of two worlds (00, 01), shards of each world alone, and a tiny run on each alone."""
    root = tmp_path_factory.mktemp("crossfit")
    both = make_shards(root / "both", sequences=("00", "01"), seed=3, **SIZE)
    runs = {}
    for seq, seed in (("00", 4), ("01", 5)):
        alone = make_shards(root / f"only{seq}", sequence=seq, seed=seed, **SIZE)
        runs[seq] = root / f"run{seq}"
        train(alone, runs[seq], default_config("tiny", epochs=1, iterations=1, batch_size=2), show_progress=False)
    return both, runs


@pytest.fixture
def spy(monkeypatch):
    """The labels and priors every training epoch was given, in call order."""
    seen = []
    original = train_module.Trainer._train_epoch

    def record(self, net, criterion, optimizer, scaler, loader, codec, labels, priors, *args, **kwargs):
        seen.append((np.array(labels), np.array(priors)))
        return original(self, net, criterion, optimizer, scaler, loader, codec, labels, priors, *args, **kwargs)

    monkeypatch.setattr(train_module.Trainer, "_train_epoch", record)
    return seen


def _priors_of(run, ds):
    chain, _ = ckpt.load_chain(run, 1)
    return chain_priors(chain, ds, 4, torch.device("cpu"), 0, "", show=False)


def test_crossfit_gives_each_pair_the_prior_of_the_run_that_never_saw_its_world(data, tmp_path, spy):
    both, runs = data
    ds = ShardDataset(both)
    sequences = ds.pair_table["sequence"].astype(str)
    cfg = default_config("tiny", epochs=1, iterations=2, batch_size=2,
                         crossfit=(str(runs["00"]), str(runs["01"])))
    summary = train(both, tmp_path / "run", cfg, val_shards=both, show_progress=False)
    assert summary["complete"] and summary["train_sequences"] == ["00", "01"]
    (_, first), (labels, priors) = spy
    np.testing.assert_array_equal(first, np.broadcast_to(np.eye(4), first.shape))  # iteration 1: none
    # world 00's pairs from the run on 01, world 01's from the run on 00
    expected = np.where((sequences == "00")[:, None, None], _priors_of(runs["01"], ds), _priors_of(runs["00"], ds))
    np.testing.assert_allclose(priors, expected, atol=1e-9)
    assert not np.allclose(priors, _priors_of(tmp_path / "run", ds), atol=1e-4)  # not the in-sample chain
    # iteration 2 is normalized by the held-out residuals' spread
    stats = ckpt.load(tmp_path / "run" / "iter_2" / "best.pt")["stats"]
    from kittiodom.estimators.deep.loss import LabelStats

    np.testing.assert_allclose(stats["std"], LabelStats.of(residual(labels, [priors])).to_dict()["std"], rtol=1e-9)
    # a resumed run keeps the option
    again = train(both, tmp_path / "run", cfg, val_shards=both, resume=True, show_progress=False)
    assert again["complete"]


def test_crossfit_refuses_runs_that_leave_a_world_without_a_held_out_prior(data, tmp_path, cli_refuses):
    both, runs = data
    with pytest.raises(InputError, match=r"every run trained on sequence\(s\) 01"):
        train(both, tmp_path / "a", default_config("tiny", epochs=1, iterations=2, crossfit=(str(runs["01"]),)),
              show_progress=False)
    with pytest.raises(InputError, match="crossfit and later_prior=truth"):
        default_config("tiny", crossfit=(str(runs["00"]),), later_prior="truth", augment_later=1.0)
    base = ["train", "--shards", str(both), "--preset", "tiny", "--epochs", "1"]
    cases = [
        (["--iterations", "3", "--crossfit", str(runs["00"]), str(runs["01"])],
         "the run has 1 finished iteration(s); the priors of iteration 3 need 2"),
        (["--iterations", "2", "--crossfit", str(tmp_path / "nowhere")], "not a training run folder (no run.json)"),
        (["--iterations", "2", "--crossfit", "pretrained"], "--crossfit: the run is of preset 'small'"),
    ]
    for i, (extra, message) in enumerate(cases):
        out = tmp_path / f"bad{i}"
        cli_refuses(base + ["--out", str(out)] + extra, message, out)


def test_keep_iterations_builds_a_new_iteration_on_a_finished_runs_first(data, tmp_path, spy):
    both, runs = data
    src = tmp_path / "src"
    train(both, src, default_config("tiny", epochs=1, iterations=2, batch_size=2), show_progress=False)
    spy.clear()
    cfg = default_config("tiny", epochs=1, iterations=2, batch_size=2, lr=1e-12, init_from=str(src), keep_iterations=1)
    summary = train(both, tmp_path / "new", cfg, show_progress=False)
    assert summary["complete"] and ckpt.trained_iterations(tmp_path / "new") == 2
    kept, original = (ckpt.load(r / "iter_1" / "best.pt") for r in (tmp_path / "new", src))
    assert all(torch.equal(kept["model"][n], original["model"][n]) for n in original["model"])
    assert kept["kept_from"] == str((src / "iter_1" / "best.pt").resolve())
    assert not (tmp_path / "new" / "iter_1" / "last.pt").exists()
    assert summary["iterations"][0]["kept_from"] and summary["iterations"][0]["best_epoch"] == 1
    # only iteration 2 trained, on the kept iteration's estimates, from the source's iteration 2 (init_from)
    assert len(spy) == 1
    np.testing.assert_allclose(spy[0][1], _priors_of(src, ShardDataset(both)), atol=1e-9)
    new2, src2 = (ckpt.load(r / "iter_2" / "best.pt")["model"] for r in (tmp_path / "new", src))
    weights = [n for n in src2 if "running_" not in n and "num_batches" not in n]  # batch norm's statistics move
    assert weights and all(torch.allclose(new2[n], src2[n], atol=1e-6) for n in weights)
    chain, payloads = ckpt.load_chain(tmp_path / "new")  # what `deep:RUN` loads
    assert len(chain) == 2 and [p["iteration"] for p in payloads] == [1, 2]
    # keep_from: iteration 1 kept from one run, iteration 2 started from another's
    other = tmp_path / "other"
    train(both, other, default_config("tiny", epochs=1, iterations=2, batch_size=2, seed=7), show_progress=False)
    spy.clear()
    mixed = default_config("tiny", epochs=1, iterations=2, batch_size=2, lr=1e-12, init_from=str(other),
                           keep_from=str(src), keep_iterations=1)
    train(both, tmp_path / "mixed", mixed, show_progress=False)
    kept = ckpt.load(tmp_path / "mixed" / "iter_1" / "best.pt")
    assert all(torch.equal(kept["model"][n], original["model"][n]) for n in original["model"])
    np.testing.assert_allclose(spy[0][1], _priors_of(src, ShardDataset(both)), atol=1e-9)
    mixed2, other2 = (ckpt.load(r / "iter_2" / "best.pt")["model"] for r in (tmp_path / "mixed", other))
    assert all(torch.allclose(mixed2[n], other2[n], atol=1e-6) for n in weights)
    assert not all(torch.allclose(mixed2[n], src2[n], atol=1e-3) for n in weights)
    with pytest.raises(InputError, match="keep_iterations needs --init-from or keep_from"):
        default_config("tiny", iterations=2, keep_iterations=1)
    with pytest.raises(InputError, match="keep_from names the run whose iterations keep_iterations keeps"):
        default_config("tiny", iterations=2, keep_from=str(src))
    with pytest.raises(InputError, match="keep_iterations=2 leaves nothing to train"):
        default_config("tiny", iterations=2, keep_iterations=2, init_from=str(src))
    with pytest.raises(InputError, match="keep_iterations=3, but the run has 2 finished"):
        train(both, tmp_path / "bad", default_config("tiny", iterations=4, keep_iterations=3, init_from=str(src)),
              show_progress=False)
    assert not (tmp_path / "bad").exists()


def test_a_run_written_before_these_settings_existed_still_resumes(data, tmp_path):
    """Its run.json and checkpoints lack ``crossfit`` and ``keep_iterations``: they count as the
    defaults it trained with, so ``--resume`` continues it, and a changed setting is still refused."""
    import json

    both, _ = data
    run = tmp_path / "old"
    cfg = default_config("tiny", epochs=2, iterations=1, batch_size=2)
    train(both, run, cfg, show_progress=False, stop_after=1)
    summary = json.loads((run / "run.json").read_text())
    for key in ("crossfit", "keep_iterations"):
        del summary["train_config"][key]
    (run / "run.json").write_text(json.dumps(summary))
    for name in ("last.pt", "best.pt"):
        payload = ckpt.load(run / "iter_1" / name)
        for key in ("crossfit", "keep_iterations"):
            del payload["train_config"][key]
        ckpt.save(run / "iter_1" / name, payload)
    with pytest.raises(InputError, match="cannot resume: batch_size is 2 in the run but 4 was asked"):
        train(both, run, default_config("tiny", epochs=2, iterations=1, batch_size=4), resume=True,
              show_progress=False)
    assert train(both, run, cfg, resume=True, show_progress=False)["complete"]
