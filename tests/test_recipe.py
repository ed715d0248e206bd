"""The shipped model's recipe (scripts/simkitti_recipe.sh) end to end, at toy size (TOY=1)."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run_recipe(work: Path, report: Path, **extra: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "TOY": "1", "KITTIODOM_NO_PROGRESS": "1", "MPLBACKEND": "Agg",
           "KITTIODOM": str(Path(sys.executable).with_name("kittiodom")), **extra}
    out = subprocess.run(["bash", str(ROOT / "scripts" / "simkitti_recipe.sh"), str(work), str(report)], env=env,
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out


def _estimators(folder: Path) -> list[str]:
    return json.loads((folder / "comparison.json").read_text())["estimators"]


BASELINES = ["identity", "constant-velocity", "icp", "icp-from-identity", "icp-gate0.3", "icp-gate0.3-from-identity",
             "icp-sampled", "icp-sampled-from-identity", "kiss-icp"]


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="the deep model needs PyTorch")
def test_recipe_runs_end_to_end_at_toy_size_split_training_equals_one_run_and_full_reruns_only_what_changed(tmp_path):
    work, report = tmp_path / "work", tmp_path / "report"
    out = _run_recipe(work, report)
    steps = ["simulate", "prepare", "stage1-iteration1", "stage1-iteration2", "stage2-iteration2", "evaluate",
             "report", "done"]
    positions = [out.stdout.find(f"== {step} (") for step in steps]
    assert -1 not in positions and positions == sorted(positions), out.stdout
    assert "== train-temporal" not in out.stdout  # FULL=1 only
    assert _estimators(work / "eval" / "baselines") == BASELINES
    assert _estimators(work / "eval" / "deep-it1") == ["deep-it1", "deep-it1-refined", "deep-it1-level", "deep-stage1"]
    assert _estimators(work / "eval" / "deep") == ["deep-it2", "deep-it2-refined", "deep-it2-level", "deep+icp",
                                                   "deep+icp-voxel", "deep+icp-gate0.3", "deep-refined+icp-gate0.3"]
    refine = json.loads((work / "refine" / "run.json").read_text())  # the refinement, trained beside stage 2
    assert refine["complete"] and refine["validation"]["val_pairs"] > 0
    # the shipped stage is stage 1 fine-tuned: it starts from stage 1's weights
    final = json.loads((work / "model-finetuned" / "run.json").read_text())
    assert final["complete"] and final["train_config"]["init_from"] == str(work / "model")
    assert [it["iteration"] for it in final["iterations"]] == [1, 2]
    md = (report / "report.md").read_text()
    assert "deep-it1" in md and "deep-it2" in md and "deep+icp-gate0.3" in md and "kiss-icp" in md
    assert "[quoted]" in md and "09" in md and "10" in md

    # stage 2 trained as the recipe does it (iteration 1 beside stage 1's iteration 2, then resumed
    # for iteration 2) holds the same weights as one uninterrupted `train --iterations 2`
    import torch

    from kittiodom.estimators.deep import checkpoint as ckpt

    one = tmp_path / "one-run"
    subprocess.run([str(Path(sys.executable).with_name("kittiodom")), "train", "--shards", str(work / "shards" / "train"),
                    "--val-shards", str(work / "shards" / "val"), "--out", str(one), "--preset", "tiny",
                    "--iterations", "2", "--epochs", "1", "--lr", "2.5e-4", "--lr-step", "1", "--init-from",
                    str(work / "model"), "--param", "augment=0", "--param", "ohem_start=1.0", "--threads", "1",
                    "--seed", "0"], check=True, capture_output=True, env={**os.environ, "KITTIODOM_NO_PROGRESS": "1"})
    for k in (1, 2):
        a = ckpt.load(ckpt.iteration_dir(work / "model-finetuned", k) / "best.pt")["model"]
        b = ckpt.load(ckpt.iteration_dir(one, k) / "best.pt")["model"]
        assert a.keys() == b.keys()
        assert all(torch.equal(a[key], b[key]) for key in a), f"iteration {k} differs"

    # FULL=1 over the finished default run: no training or evaluation is redone but those whose rows
    # change; it adds the sampling ensemble's rows and the temporal models to the report
    trained = {run: _weights_mtimes(work / run) for run in ("model", "model-finetuned", "refine")}
    out = _run_recipe(work, report, FULL="1")
    assert f"{work / 'eval' / 'baselines'}: already evaluated" in (work / "baselines.log").read_text()
    assert {run: _weights_mtimes(work / run) for run in trained} == trained
    # the rows already evaluated are taken from the default run's results (evaluate --reuse): 4 of
    # iteration 1 and 7 of the shipped model, on 09 and 10; only the new rows run
    assert "reusing 8 finished estimates" in (work / "evaluate-iteration1.log").read_text()
    assert "reusing 14 finished estimates" in out.stderr
    assert "== train-temporal" in out.stdout
    assert _estimators(work / "eval" / "baselines") == BASELINES
    assert _estimators(work / "eval" / "deep-it1") == ["deep-it1", "deep-it1-refined", "deep-it1-s2", "deep-it1-level",
                                                       "deep-stage1"]
    assert _estimators(work / "eval" / "deep") == ["deep-it2", "deep-it2-refined", "deep-it2-s2", "deep-it2-level",
                                                   "deep-it2-s2-level", "deep+icp", "deep+icp-voxel", "deep+icp-gate0.3",
                                                   "deep-refined+icp-gate0.3"]
    assert _estimators(work / "eval" / "temporal") == ["deep-temporal-fclf", "deep-temporal-posf",
                                                       "deep-temporal-pref"]
    md = (report / "report.md").read_text()
    assert "## Temporal model" in md and "temporal, PREF, window 5" in md and "deep-it2-s2-level" in md


def _weights_mtimes(run: Path) -> list[int]:
    return [p.stat().st_mtime_ns for p in sorted([*run.glob("iter_*/*.pt"), *run.glob("*.pt")])]
