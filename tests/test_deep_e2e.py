"""End to end from a fresh clone: simulate → prepare → train (tiny) → evaluate deep and deep+icp."""

import csv
import math

import pytest

torch = pytest.importorskip("torch")

from kittiodom.app.cli import main  # noqa: E402


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    monkeypatch.setenv("KITTIODOM_NO_PROGRESS", "1")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.slow
def test_prepare_train_evaluate(tmp_path):
    sim, shards, run, out = (tmp_path / n for n in ("sim", "shards", "run", "eval"))
    assert main(["simulate", "--out", str(sim), "--sequence-id", "00", "--frames", "100:108", "--seed", "3",
                 "--azimuth-steps", "300", "--workers", "1", "--no-progress"]) == 0
    assert main(["prepare", "--dataset", str(sim), "--sequences", "00", "--train-sequences", "00",
                 "--sampling", "400+200", "--out", str(shards)]) == 0
    assert main(["train", "--shards", str(shards), "--out", str(run), "--preset", "tiny", "--iterations", "2",
                 "--epochs", "2", "--val-shards", str(shards)]) == 0
    for k in (1, 2):
        rows = list(csv.DictReader(open(run / f"iter_{k}" / "metrics.csv")))
        assert len(rows) == 2 and all(math.isfinite(float(r["val_rte_mean"])) for r in rows)
    assert main(["evaluate", "--estimator", f"deep:{run}", "--estimator", f"deep+icp:{run}", "--param",
                 "icp_input=voxel", "--dataset", str(sim), "--sequences", "00", "--out", str(out),
                 "--no-plots", "--quiet"]) == 0
    rows = {(r["estimator"], r["sequence"]): r for r in csv.DictReader(open(out / "comparison.csv"))}
    for name in ("deep-run", "deep+icp-run"):
        row = rows[(name, "00")]
        assert int(row["frames"]) == 8 and int(row["failed_frames"]) == 0
        assert math.isfinite(float(row["rte_m"])) and float(row["rte_m"]) < 5.0
