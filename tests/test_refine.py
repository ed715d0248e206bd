"""The fine-level refinement: the weighted point-to-plane Gauss–Newton solver on its own, its
training (``kittiodom train-refine``), and its use by ``deep`` / ``deep+icp``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_deep_shards_fixture import make_shards  # noqa: E402

from kittiodom.app.cli import main  # noqa: E402
from kittiodom.errors import InputError  # noqa: E402
from kittiodom.estimators.deep.config import train_config  # noqa: E402
from kittiodom.estimators.deep.refine import RefineConfig, Refiner, load, se3_exp_left  # noqa: E402
from kittiodom.estimators.deep.refine_train import pose_errors, refine_configs  # noqa: E402
from kittiodom.estimators.deep.train import train  # noqa: E402
from kittiodom.estimators.registry import create  # noqa: E402
from kittiodom.kitti import read_scan  # noqa: E402
from kittiodom.shards import ShardDataset  # noqa: E402
from kittiodom.transforms import rotation_angle  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SCANS = Path(__file__).resolve().parent / "data" / "kitti" / "sequences" / "00" / "velodyne"


def street(n: int = 3000, seed: int = 0) -> torch.Tensor:
    """(1, n, 3) float64 points on a road, two facades and poles: every motion is observable."""
    rng = np.random.default_rng(seed)
    k = n // 4
    road = np.c_[rng.uniform(-30, 30, (k, 2)), np.full(k, -1.7)]
    left = np.c_[rng.uniform(-30, 30, k), np.full(k, 8.0), rng.uniform(-1.7, 6, k)]
    right = np.c_[rng.uniform(-30, 30, k), np.full(k, -7.0) + 0.3 * np.sin(rng.uniform(-30, 30, k)),
                  rng.uniform(-1.7, 6, k)]
    m = n - 3 * k
    angle = rng.uniform(0, 2 * np.pi, m)
    centre = rng.integers(0, 6, m)
    poles = np.c_[np.array([-20, -10, 0, 10, 20, 5.0])[centre] + 0.2 * np.cos(angle),
                  np.array([4, -3, 5, -4, 3, 0.0])[centre] + 0.2 * np.sin(angle), rng.uniform(-1.7, 4, m)]
    return torch.from_numpy(np.concatenate([road, left, right, poles]))[None]


def motion(rot_deg=(0.3, -0.2, 1.5), trans=(1.0, 0.05, -0.02)) -> torch.Tensor:
    return se3_exp_left(torch.tensor([[*np.radians(rot_deg), *trans]], dtype=torch.float64))


def errors(T: torch.Tensor, truth: torch.Tensor) -> tuple[float, float]:
    """Rotation (°) and translation (m) errors of one transform, in float64 numpy."""
    E = np.linalg.inv(truth[0].numpy()) @ T[0].detach().numpy()
    return float(np.degrees(rotation_angle(E[:3, :3]))), float(np.linalg.norm(E[:3, 3]))


def test_exact_correspondences_recover_a_known_motion_to_1e6():
    src = street()
    truth = motion()
    tgt = src @ truth[:, :3, :3].transpose(1, 2) + truth[:, :3, 3]
    start = se3_exp_left(torch.tensor([[0.002, -0.003, 0.006, 0.15, -0.08, 0.05]], dtype=torch.float64)) @ truth
    assert min(errors(start, truth)) > 0.1  # 0.4° and 18 cm off
    out = Refiner(RefineConfig(steps=8))(src, tgt, start, weights="uniform")
    assert bool(out.ok[0])
    assert float((out.T - truth).abs().max()) < 1e-6  # every entry of the 4x4 (rotation and metres)
    learned = Refiner(RefineConfig(steps=8)).double()(src, tgt, start)  # the untrained network weighs every pair alike
    assert float((learned.T.detach() - truth).abs().max()) < 1e-6


def test_gradients_reach_the_weight_network():
    """The loss's gradient with respect to the weight network equals central finite differences."""
    torch.manual_seed(0)
    src = street(800, seed=1)
    truth = motion()
    noise = torch.from_numpy(np.random.default_rng(2).normal(0, 0.03, src.shape))
    tgt = src @ truth[:, :3, :3].transpose(1, 2) + truth[:, :3, 3] + noise
    start = se3_exp_left(torch.tensor([[0.001, -0.002, 0.005, 0.1, -0.05, 0.03]], dtype=torch.float64)) @ truth
    model = Refiner(RefineConfig(steps=2)).double()
    with torch.no_grad():  # weights that depend on the features, so that the gradient is not ~0
        for p in model.weights.parameters():
            p.normal_(0, 0.5)
    target = model.prepare(tgt)

    def loss() -> torch.Tensor:
        a, t = pose_errors(model(src, target, start).T, truth)
        return (a * 1000 + t * 100).sum()

    value = loss()
    value.backward()
    param = model.weights.mlp[0].weight
    analytic = param.grad.clone()
    assert float(analytic.abs().max()) > 0
    eps = 1e-6
    for idx in [(0, 0), (3, 1), (7, 4), (12, 5)]:
        with torch.no_grad():
            param[idx] += eps
            up = float(loss())
            param[idx] -= 2 * eps
            down = float(loss())
            param[idx] += eps
        numeric = (up - down) / (2 * eps)
        assert numeric == pytest.approx(float(analytic[idx]), rel=1e-4, abs=1e-7), idx


@pytest.mark.parametrize("case", ["a plane", "too few points"])
def test_degenerate_inputs_give_a_failed_pair_not_nan(case):
    rng = np.random.default_rng(0)
    if case == "a plane":
        src = torch.from_numpy(np.c_[rng.uniform(-20, 20, (2000, 2)), np.full(2000, -1.7)])[None]
    else:
        src = street(12)
    truth = motion()
    tgt = src @ truth[:, :3, :3].transpose(1, 2) + truth[:, :3, 3]
    start = se3_exp_left(torch.tensor([[0.0, 0.0, 0.01, 0.1, 0.0, 0.0]], dtype=torch.float64)) @ truth
    out = Refiner()(src, tgt, start, weights="uniform")
    assert not bool(out.ok[0])
    assert torch.isfinite(out.T).all()
    torch.testing.assert_close(out.T, start)


def test_parameters_are_checked():
    with pytest.raises(InputError, match="unknown train-refine parameter 'stpes'"):
        refine_configs({"stpes": "3"})
    with pytest.raises(InputError, match="steps must be 1 to 20"):
        refine_configs({"steps": "0"})
    with pytest.raises(InputError, match="lr='fast': expected a number"):
        refine_configs({"lr": "fast"})
    model, train_ = refine_configs({"steps": "2", "epochs": "4", "lr": "3e-4"})
    assert (model.steps, train_.epochs, train_.lr) == (2, 4, 3e-4)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, one_torch_thread_module):
    """A tiny coarse run, and a refinement trained into its RUN_DIR/refine by the command."""
    root = tmp_path_factory.mktemp("refine")
    shards = make_shards(root / "shards", frames=9, nonground=1024, ground=256)
    train(shards, root / "run", train_config("tiny", epochs=2, iterations=1), val_shards=shards, show_progress=False)
    code = main(["train-refine", "--shards", str(shards), "--out", str(root / "run" / "refine"), "--epochs", "2",
                 "--batch-size", "4", "--no-progress"])
    assert code == 0
    return shards, root / "run"


def test_train_refine_writes_a_loadable_refinement_that_beats_its_start(trained):
    shards, run_dir = trained
    summary = json.loads((run_dir / "refine" / "run.json").read_text())
    assert summary["provenance"]["kind"] == "kittiodom-train-refine" and summary["complete"]
    v = summary["validation"]
    assert v["val_pairs"] == 8 and v["val_failed"] == 0.0
    # refined from perturbations of 0.35° / 12 cm about the vertical / forward: well below them
    assert v["val_rotation_deg"] < v["val_start_rotation_deg"] / 2
    assert v["val_translation_m"] < 0.8 * v["val_start_translation_m"]  # 1280 points over 160 m: sparse
    model, payload = load(run_dir / "refine")
    assert payload["sampling"]["nonground"] == 1024 and model.config == RefineConfig()
    assert (run_dir / "refine" / "metrics.csv").read_text().count("\n") == 3


def test_train_refine_refuses_to_overwrite_and_resumes(trained, tmp_path, capsys):
    shards, run_dir = trained
    out = run_dir / "refine"
    assert main(["train-refine", "--shards", str(shards), "--out", str(out), "--no-progress"]) == 2
    assert "holds a train-refine run; add --resume" in capsys.readouterr().err
    before = (out / "refine.pt").read_bytes()
    assert main(["train-refine", "--shards", str(shards), "--out", str(out), "--epochs", "2", "--batch-size", "4",
                 "--resume", "--no-progress"]) == 0  # already complete: nothing more to train
    assert (out / "refine.pt").read_bytes() == before
    assert main(["train-refine", "--shards", str(shards), "--out", str(out), "--epochs", "2", "--lr", "1e-2",
                 "--resume", "--no-progress"]) == 2
    assert "the settings differ" in capsys.readouterr().err
    assert main(["train-refine", "--shards", str(shards), "--out", str(out), "--epochs", "1", "--batch-size", "4",
                 "--resume", "--no-progress"]) == 2
    assert "has done 2 epochs, more than --epochs 1" in capsys.readouterr().err


def test_deep_uses_the_runs_refinement_and_says_so(trained):
    shards, run_dir = trained
    p = ShardDataset(shards).pair(3)
    src, tgt = (p.source_nonground, p.source_ground), (p.target_nonground, p.target_ground)
    refined = create(f"deep:{run_dir}")
    plain = create(f"deep:{run_dir}", {"refine": "none"})
    assert refined.describe_config()["refine"] == str(run_dir / "refine")
    assert plain.describe_config()["refine"] == "none" and plain.refiner is None
    r, c = refined.register(src, tgt), plain.register(src, tgt)
    np.testing.assert_allclose(r.info["coarse_transformation"], c.transformation, atol=1e-12)
    assert r.info["refined"] is True

    def err(T):
        E = np.linalg.inv(p.T) @ T
        return float(np.degrees(rotation_angle(E[:3, :3]))), float(np.linalg.norm(E[:3, 3]))

    assert err(r.transformation)[1] < err(c.transformation)[1]
    explicit = create(f"deep:{run_dir}", {"refine": str(run_dir / "refine"), "refine_steps": "1"})
    assert explicit.refiner.config.steps == 1
    icp = create(f"deep+icp:{run_dir}")
    assert "coarse_transformation" in icp.register(src, tgt).info


def test_deep_refuses_a_refinement_of_other_clouds(trained, tmp_path):
    shards, run_dir = trained
    other = make_shards(tmp_path / "other", frames=3, nonground=512, ground=256)
    assert main(["train-refine", "--shards", str(other), "--out", str(tmp_path / "ref"), "--epochs", "1",
                 "--no-progress"]) == 0
    with pytest.raises(InputError, match="the refinement was trained on .* clouds, the network on"):
        create(f"deep:{run_dir}", {"refine": str(tmp_path / "ref")})
    with pytest.raises(InputError, match="refinement folder not found"):
        create(f"deep:{run_dir}", {"refine": str(tmp_path / "nowhere")})


def test_deep_refines_raw_scans(trained):
    """On raw real scans, the frames' clouds and normals are prepared once in preprocess."""
    _, run_dir = trained
    est = create(f"deep:{run_dir}")
    a, b = (est.preprocess(read_scan(SCANS / f"{f:06d}.bin")) for f in (94, 95))
    assert a.refine is not None and a.refine.normals.shape[1] == 1280
    out = est.register(a, b)
    assert np.isfinite(out.transformation).all() and "refined" in out.info


def test_train_refine_resume_refuses_other_shards(tmp_path, capsys):
    a = make_shards(tmp_path / "a", frames=4, nonground=256, ground=128, seed=1)
    b = make_shards(tmp_path / "b", frames=4, nonground=256, ground=128, seed=2)
    out = tmp_path / "ref"
    assert main(["train-refine", "--shards", str(a), "--out", str(out), "--epochs", "1", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["train-refine", "--shards", str(b), "--out", str(out), "--epochs", "2", "--resume",
                 "--no-progress"]) == 2
    assert "not the ones the run trained on" in capsys.readouterr().err
