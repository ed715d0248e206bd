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


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="the deep model needs PyTorch")
def test_recipe_runs_end_to_end_at_toy_size(tmp_path):
    work, report = tmp_path / "work", tmp_path / "report"
    env = {**os.environ, "TOY": "1", "KITTIODOM_NO_PROGRESS": "1", "MPLBACKEND": "Agg",
           "KITTIODOM": str(Path(sys.executable).with_name("kittiodom"))}
    out = subprocess.run(["bash", str(ROOT / "scripts" / "simkitti_recipe.sh"), str(work), str(report)], env=env,
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    for step in ("simulate", "prepare", "evaluate-baselines", "train", "finetune", "train-temporal", "evaluate", "report",
                 "done"):
        assert f"== {step}" in out.stdout
    deep = json.loads((work / "eval" / "deep" / "comparison.json").read_text())
    assert deep["estimators"] == ["deep-it1", "deep-it1-s2", "deep-it1-level", "deep-it2", "deep-it2-s2",
                                  "deep-it2-level", "deep-it2-s2-level", "deep-stage1", "deep+icp",
                                  "deep+icp-voxel", "deep+icp-gate0.3"]
    # the shipped stage is stage 1 fine-tuned: it starts from stage 1's weights and trains on
    final = json.loads((work / "model-finetuned" / "run.json").read_text())
    assert final["complete"] and final["train_config"]["init_from"] == str(work / "model")
    baselines = json.loads((work / "eval" / "baselines" / "comparison.json").read_text())
    assert baselines["estimators"] == ["identity", "constant-velocity", "icp", "icp-from-identity", "icp-gate0.3",
                                       "icp-gate0.3-from-identity", "icp-sampled", "icp-sampled-from-identity",
                                       "kiss-icp"]
    temporal = json.loads((work / "eval" / "temporal" / "comparison.json").read_text())
    assert temporal["estimators"] == ["deep-temporal-fclf", "deep-temporal-posf", "deep-temporal-pref"]
    md = (report / "report.md").read_text()
    assert "## Temporal model" in md and "temporal, PREF, window 5" in md
    assert "deep-it2" in md and "[quoted]" in md and "09" in md and "10" in md
