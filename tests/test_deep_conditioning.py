"""Settings the paper leaves open (docs/deep.md, conditioning): kNN grouping, the checkpoint
picked by a validation figure, the validation's yaw error."""

import csv
import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_deep_shards_fixture import make_shards  # noqa: E402

from kittiodom.app.cli import main  # noqa: E402
from kittiodom.estimators.deep import checkpoint as ckpt  # noqa: E402
from kittiodom.estimators.deep import layers  # noqa: E402
from kittiodom.estimators.deep.config import ModelConfig, preset, train_config  # noqa: E402
from kittiodom.estimators.deep.model import OdometryNet  # noqa: E402
from kittiodom.estimators.deep.train import train  # noqa: E402
from kittiodom.transforms import from_vector  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return make_shards(tmp_path_factory.mktemp("cond") / "shards", frames=5, nonground=384, ground=128)


def _sparse_cloud(n=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(1, n, 3, generator=g) * torch.tensor([40.0, 40.0, 3.0]) - torch.tensor([20.0, 20.0, 0.0]))


def test_knn_grouping_takes_the_nearest_distinct_points_where_a_ball_repeats_its_centre():
    xyz = _sparse_cloud()
    ball = layers.SetAbstraction(64, 0.5, 8, 0, (8,))
    near = layers.SetAbstraction(64, 0.5, 8, 0, (8,), grouping="knn")
    centres, groups = near.select(xyz)
    d2 = ((centres[0, :, None, :] - xyz[0, None, :, :]) ** 2).sum(-1)
    expected = d2.argsort(dim=1)[:, :8]
    assert torch.equal(groups[0].sort(dim=1).values, expected.sort(dim=1).values)
    distinct_knn = np.mean([len(set(g.tolist())) for g in groups[0]])
    distinct_ball = np.mean([len(set(g.tolist())) for g in ball.select(xyz)[1][0]])
    assert distinct_knn == 8 and distinct_ball < 3  # 0.5 m balls in a 40 m square hold about their centre only
    with pytest.raises(ValueError, match="grouping must be one of"):
        layers.SetAbstraction(64, 0.5, 8, 0, (8,), grouping="radius")


def test_grouping_reaches_every_set_abstraction_and_old_configurations_read_as_the_paper():
    net = OdometryNet(ModelConfig.from_dict({**preset("small").to_dict(), "grouping": "knn"}))
    assert all(sa.grouping == "knn" for sa in (net.ground, net.sa1, net.sa2, net.post))
    old = preset("small").to_dict()
    del old["grouping"]  # a checkpoint saved before the setting existed
    paper = OdometryNet(ModelConfig.from_dict(old))
    assert all(sa.grouping == "ball" for sa in (paper.ground, paper.sa1, paper.sa2, paper.post))


def test_yaw_error_is_the_wrapped_difference_of_the_rotations_about_z():
    from kittiodom.estimators.deep.validation import yaw_errors

    truth = from_vector(np.array([[0.01, 0.0, math.radians(179.5), 1.0, 0.0, 0.0]]))
    wrong = from_vector(np.array([[0.01, 0.0, math.radians(-179.5), 1.0, 0.0, 0.0]]))
    tilted = from_vector(np.array([[0.01, 0.05, math.radians(179.5), 1.0, 0.0, 0.0]]))
    assert yaw_errors(truth, wrong)[0] == pytest.approx(1.0)
    assert yaw_errors(truth, tilted)[0] == pytest.approx(0.0, abs=1e-9)


def _metrics(run):
    with open(run / "iter_1" / "metrics.csv") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("best_by, column", [("rre", "val_rre_mean"), ("displacement", "val_displacement_mean"),
                                             ("loss", "val_error")])
def test_best_checkpoint_is_the_epoch_lowest_in_the_chosen_validation_figure(shards, tmp_path, best_by, column):
    cfg = train_config("tiny", epochs=4, iterations=1, lr=3e-3, batch_size=4, best_by=best_by)
    summary = train(shards, tmp_path / "run", cfg, val_shards=shards, show_progress=False)
    rows = _metrics(tmp_path / "run")
    values = [float(r[column]) for r in rows]
    best = int(np.argmin(values)) + 1
    assert summary["iterations"][0]["best_epoch"] == best
    assert ckpt.load(tmp_path / "run" / "iter_1" / "best.pt")["epoch"] == best
    for r in rows:  # the columns are what they say: displacement from RTE and RRE, yaw below RRE-ish bounds
        assert float(r["val_displacement_mean"]) >= float(r["val_rte_mean"])
        assert 0.0 <= float(r["val_yaw_mean"]) <= 180.0


def test_cli_model_params_train_record_and_reload(shards, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--shards", str(shards), "--out", str(out), "--preset", "tiny", "--iterations", "1",
            "--epochs", "1", "--model-param", "grouping=knn", "--model-param", "keep_prob=0.8",
            "--param", "best_by=rre"]
    assert main(args) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["model_config"]["grouping"] == "knn" and run["model_config"]["keep_prob"] == 0.8
    assert run["train_config"]["best_by"] == "rre"
    net, _ = ckpt.build_model(ckpt.load(out / "iter_1" / "best.pt"))
    assert net.sa1.grouping == "knn" and net.dropout.p == pytest.approx(0.2)
    # a resume with other model settings is refused
    other = [a if a != "grouping=knn" else "grouping=ball" for a in args]
    assert main(other + ["--resume"]) == 2
    assert "grouping" in capsys.readouterr().err
    for bad, words in ((["--model-param", "grouping=radius"], "grouping"),
                       (["--model-param", "colour=red"], "colour"),
                       (["--model-param", "scaled_geometry=true"], "scaled_geometry"),
                       (["--param", "ohem_rank=displacement"], "ohem_rank"),
                       (["--param", "best_by=drift"], "best_by")):
        assert main(["train", "--shards", str(shards), "--out", str(tmp_path / "bad"), "--preset", "tiny"] + bad) == 2
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
        assert not (tmp_path / "bad").exists()
