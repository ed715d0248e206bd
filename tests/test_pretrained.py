"""Shipped models: export of a run for inference, ``deep:pretrained``, and their bad input."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_deep_shards_fixture import make_shards  # noqa: E402

from kittiodom.app.cli import main  # noqa: E402
from kittiodom.errors import InputError  # noqa: E402
from kittiodom.estimators.deep import pretrained  # noqa: E402
from kittiodom.estimators.deep.config import train_config  # noqa: E402
from kittiodom.estimators.deep.train import train  # noqa: E402
from kittiodom.estimators.registry import create  # noqa: E402
from kittiodom.kitti import read_scan  # noqa: E402
from kittiodom.shards import ShardDataset  # noqa: E402

SCANS = Path(__file__).resolve().parent / "data" / "kitti" / "sequences" / "00" / "velodyne"


@pytest.fixture(scope="module")
def run(tmp_path_factory, one_torch_thread_module):
    root = tmp_path_factory.mktemp("pretrained")
    shards = make_shards(root / "shards", frames=4, nonground=384, ground=128)
    train(shards, root / "run", train_config("tiny", epochs=2, iterations=2, batch_size=2), show_progress=False)
    return shards, root / "run"


def _size(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def test_an_exported_run_estimates_exactly_as_the_run(run, tmp_path):
    shards, run_dir = run
    out = pretrained.export_run(run_dir, tmp_path / "model")
    assert sorted(p.name for p in (out / "iter_1").iterdir()) == ["best.pt", "metrics.csv"]
    assert _size(out) < _size(run_dir) / 2  # no optimizer, scheduler or last.pt
    p = ShardDataset(shards).pair(0)
    clouds = (p.source_nonground, p.source_ground), (p.target_nonground, p.target_ground)
    a = create(f"deep:{run_dir}").register(*clouds).transformation
    b = create(f"deep:{out}").register(*clouds).transformation
    np.testing.assert_array_equal(a, b)
    assert len(create(f"deep:{out}").chain) == 2
    assert len(create(f"deep:{out}", {"iterations": "1"}).chain) == 1


def test_the_shipped_model_registers_real_scans():
    names = pretrained.available()
    assert pretrained.DEFAULT in names
    est = create("deep:pretrained", {"threads": "1"})
    assert est.model_config.name == "small" and len(est.chain) >= 2
    T = est.register(est.preprocess(read_scan(SCANS / "000094.bin")), est.preprocess(read_scan(SCANS / "000095.bin")))
    T = T.transformation
    assert np.isfinite(T).all() and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert -1.5 < T[0, 3] < 0.0  # the car drives forward: points move backwards into the next frame
    card = (pretrained.resolve("pretrained") / "MODEL_CARD.md").read_text()
    assert "simkitti" in card.lower() and "kittiodom train" in card
    files = [p for p in pretrained.resolve("pretrained").rglob("*") if p.is_file()]
    assert sum(p.stat().st_size for p in files) <= 20 * 2**20


def test_bad_pretrained_input_is_one_line(capsys):
    with pytest.raises(InputError, match="no pretrained model 'nope'; shipped: pretrained:simkitti-v1-small"):
        create("deep:pretrained:nope")
    est = create("deep:pretrained", {"threads": "1"})
    n, m = est.sampling.nonground, est.sampling.ground
    rng = np.random.default_rng(0)
    wrong = (rng.normal(0, 10, (2 * n, 3)).astype(np.float32), rng.normal(0, 10, (m, 3)).astype(np.float32))
    with pytest.raises(InputError, match=f"trained on {re.escape(est.sampling.name)} sampling"):
        est.register(wrong, wrong)
    scan = str(SCANS / "000094.bin")
    assert main(["register", "--estimator", "deep:pretrained:nope", scan, scan]) == 2
    err = capsys.readouterr().err.strip()
    assert "no pretrained model 'nope'" in err and len(err.splitlines()) == 1


def test_run_folders_record_a_provenance_header_and_the_paths_as_given(tmp_path, monkeypatch):
    """The shipped model's run.json and a fresh run's: the one provenance header, no absolute path."""
    import json

    from kittiodom.provenance import read_header

    shipped = pretrained.resolve("pretrained") / "run.json"
    run = json.loads(shipped.read_text())
    assert read_header(run, shipped)["kind"] == "kittiodom-train" and "version" not in run
    assert "/work" not in shipped.read_text() and not Path(run["shards"]).is_absolute()
    monkeypatch.chdir(tmp_path)
    make_shards(tmp_path / "data" / "shards", frames=3, nonground=384, ground=128)
    assert main(["train", "--shards", "data/shards", "--out", "run", "--preset", "tiny", "--iterations", "1",
                 "--epochs", "1"]) == 0
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    head = read_header(run, tmp_path / "run" / "run.json")
    assert head["kind"] == "kittiodom-train" and head["command"][:2] == ["kittiodom", "train"]
    assert run["shards"] == "data/shards" and run["val_shards"] is None


def test_the_shipped_refinement_brings_a_real_pair_to_centimetres(tmp_path):
    """On the real pair 94→95 of KITTI 00 (the model saw only simulated scans): the shipped model
    with its refinement is within 3 cm and 0.1° of the truth, the paper's network alone is not; an
    export of the shipped folder keeps the refinement and estimates exactly as the original."""
    from kittiodom.dataset import KittiOdometry
    from kittiodom.labels import relative_errors

    truth = KittiOdometry(SCANS.parents[2])["00"].labels("velodyne")[94]
    refined = create("deep:pretrained", {"threads": "1"})
    alone = create("deep:pretrained", {"threads": "1", "refine": "none"})
    assert refined.describe_config()["refine"] == str(pretrained.resolve("pretrained") / "refine")
    a, b = (refined.preprocess(read_scan(SCANS / f"{f:06d}.bin")) for f in (94, 95))
    result = refined.register(a, b)
    assert result.info["refined"] is True
    t, r = relative_errors(truth, result.transformation)
    assert float(t) < 0.03 and float(r) < 0.1
    t0, r0 = relative_errors(truth, alone.register(alone.preprocess(read_scan(SCANS / "000094.bin")),
                                                   alone.preprocess(read_scan(SCANS / "000095.bin"))).transformation)
    assert float(t0) > 3 * float(t) and float(r0) > 3 * float(r)
    out = pretrained.export_run(pretrained.resolve("pretrained"), tmp_path / "model")
    assert sorted(p.name for p in (out / "refine").iterdir()) == ["metrics.csv", "refine.pt", "run.json"]
    again = create(f"deep:{out}", {"threads": "1"})
    np.testing.assert_array_equal(again.register(a, b).transformation, result.transformation)
