"""``kittiodom demo``: the whole pipeline on a short simulated drive, resumable, ending with a report.

The tests share one working folder (module scope): the baselines alone, then the deep model
added to the same folder (the finished steps are reused), then a rerun that only rewrites the
report. Each test also works on its own (it first makes what it builds on).
"""

from __future__ import annotations

import importlib.util
import json

import pytest
from test_report import md_table
from test_report_html import render

import kittiodom.app.demo as demo
from kittiodom.app.cli import main
from kittiodom.errors import KittiodomError

FRAMES = "20"
BASELINES = ["identity", "constant-velocity", "icp", "kiss-icp"]


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo")
    return root / "work", root / "report"


def _run(workspace, *extra: str) -> int:
    work, report = workspace
    return main(["demo", "--out", str(work), "--report", str(report), "--frames", FRAMES, "--workers", "1", *extra])


def test_demo_without_deep_model_writes_a_report(workspace, capsys):
    work, report = workspace
    assert _run(workspace, "--skip-deep") == 0
    out = capsys.readouterr().out
    # every step printed as the command a user would type
    assert "$ kittiodom simulate --out" in out and "$ kittiodom evaluate --estimator identity" in out
    assert "$ kittiodom report" in out
    assert out.strip().splitlines()[-1].startswith(f"report: {report / 'report.html'}")
    md = (report / "report.md").read_text()
    header, body = md_table(md, "Drift per sequence")
    assert header == ["Sequence", *BASELINES] and [r[0] for r in body] == ["09"]
    header, body = md_table(md, "Absolute trajectory error")
    assert [r[1] for r in body] == BASELINES and all(r[-2] == FRAMES for r in body)
    metrics = json.loads((work / "results" / "baselines" / "icp" / "metrics.json").read_text())
    # icp registers the simulated scans far better than standing still
    identity = json.loads((work / "results" / "baselines" / "identity" / "metrics.json").read_text())
    assert metrics["sequences"]["09"]["rte_m"] < 0.5 * identity["sequences"]["09"]["rte_m"]
    assert (report / "report.html").is_file() and (report / "plots" / "09_trajectory.png").is_file()
    # provenance names the step's own command line, not `kittiodom demo`
    run = json.loads((work / "results" / "baselines" / "icp" / "run.json").read_text())
    assert run["provenance"]["command"][1:] == demo.plan(demo.DemoConfig(work=work, report=report, frames=20, deep=False,
                                                           workers=1))[1].argv
    assert "$ kittiodom evaluate --estimator identity" in md
    assert "Simulated by `kittiodom simulate`, not recorded: sequence 09 (seed 1, frames 440:460" in md


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="the deep model needs PyTorch")
def test_demo_adds_the_deep_model_reusing_finished_steps(workspace, capsys):
    work, report = workspace
    assert _run(workspace, "--skip-deep") == 0  # the baselines (already there when run after the test above)
    capsys.readouterr()
    metrics = work / "results" / "baselines" / "icp" / "metrics.json"
    before = metrics.stat().st_mtime_ns
    config = demo.DemoConfig(work=work, report=report, frames=int(FRAMES), workers=1, iterations=2, epochs=1)
    result = demo.run_demo(config)
    out = capsys.readouterr().out
    assert "simulate-test: done earlier, skipped" in out and "evaluate-baselines: done earlier, skipped" in out
    assert metrics.stat().st_mtime_ns == before
    assert "$ kittiodom train --shards" in out and "--preset tiny" in out
    assert set(result.steps) == {"evaluate-pretrained", "simulate-train", "prepare-train", "prepare-val", "train",
                                 "evaluate-deep", "report"}
    md = (report / "report.md").read_text()
    header, _ = md_table(md, "Drift per sequence")
    assert header == ["Sequence", *BASELINES, "deep-pretrained-paper", "deep-pretrained", "deep+icp-pretrained", "deep-tiny",
                      "deep+icp-tiny"]
    header, body = md_table(md, "Training")
    assert [r[0] for r in body] == ["1", "2"]  # one row per hierarchical iteration
    assert (report / "plots" / "training_1.png").is_file()
    # the quick start's report opens in a real browser: every image decodes, no console error
    summary, errors = render(report / "report.html")
    assert errors == [] and summary["failed"] == [] and summary["images"] >= 3


def test_rerun_only_rewrites_the_report(workspace, capsys):
    assert _run(workspace, "--skip-deep") == 0  # nothing to redo when run after the tests above
    capsys.readouterr()
    assert _run(workspace, "--skip-deep") == 0
    out = capsys.readouterr().out
    assert out.count("done earlier, skipped") == 2
    assert "demo finished" in out and "(report " in out


def test_missing_command_fails_before_starting(tmp_path, monkeypatch, capsys):
    real = importlib.util.find_spec

    def find_spec(name, *args):
        return None if name == "kittiodom.app.commands.prepare" else real(name, *args)

    monkeypatch.setattr(demo.importlib.util, "find_spec", find_spec)
    monkeypatch.setattr(demo, "torch_available", lambda: True)
    assert main(["demo", "--out", str(tmp_path / "w"), "--report", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "not installed" in err and "`kittiodom prepare`" in err
    assert not (tmp_path / "w").exists() and not (tmp_path / "r").exists()


def test_refuses_a_folder_it_did_not_make(tmp_path, capsys):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "data.bin").write_bytes(b"x")
    for extra in ([], ["--fresh"]):
        assert main(["demo", "--out", str(foreign), "--report", str(tmp_path / "r"), "--skip-deep", *extra]) == 2
        assert "not a kittiodom demo output" in capsys.readouterr().err
    assert (foreign / "data.bin").read_bytes() == b"x"
    with pytest.raises(KittiodomError, match="at least 20"):
        demo.run_demo(demo.DemoConfig(work=tmp_path / "w", report=tmp_path / "r", frames=5, deep=False))


def test_changed_step_reruns_itself_and_everything_after_it(tmp_path, monkeypatch):
    """Resume logic alone (commands replaced by a recorder): an unchanged step is skipped, a step
    whose command changed starts over from clean outputs, and every later step reruns."""
    import kittiodom.app.cli

    calls: list[list[str]] = []

    def fake_main(argv):
        calls.append(argv)
        step = next((s for s in demo.plan(config) if s.argv == [a for a in argv if a != "--resume"]), None)
        for p in step.outputs if step else ():
            if p.suffix == ".txt":
                p.parent.mkdir(parents=True, exist_ok=True)
                p.write_text("x")
            else:
                (p / "made-by-fake").parent.mkdir(parents=True, exist_ok=True)
                (p / "made-by-fake").write_text(" ".join(argv))
        return 0

    monkeypatch.setattr(kittiodom.app.cli, "main", fake_main)
    monkeypatch.setattr(demo, "torch_available", lambda: True)
    monkeypatch.setattr(demo, "check_available", lambda steps: None)
    config = demo.DemoConfig(work=tmp_path / "w", report=tmp_path / "r", frames=30)
    demo.run_demo(config)
    assert [c[0] for c in calls] == ["simulate", "evaluate", "evaluate", "simulate", "prepare", "prepare", "train",
                                     "evaluate", "report"]
    calls.clear()
    demo.run_demo(config)
    assert [c[0] for c in calls] == ["report"]
    # change the training: the train step starts over (its old output gone) and the deep evaluation follows
    calls.clear()
    run_dir = config.work / "tiny"
    (run_dir / "stale.pt").write_text("old")
    config.epochs = 5
    demo.run_demo(config)
    assert [c[0] for c in calls] == ["train", "evaluate", "report"]
    assert "--resume" not in calls[0] and not (run_dir / "stale.pt").exists()
    # an interrupted step (no marker, output present) resumes instead
    calls.clear()
    (config.work / ".demo" / "train.json").unlink()
    demo.run_demo(config)
    assert calls[0][0] == "train" and calls[0][-1] == "--resume"
