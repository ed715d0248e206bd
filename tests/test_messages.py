"""Messages a new user meets: a path of the wrong kind is not "not found", a closed pipe is no
error, and register's own JSON output is a valid initial guess."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import KITTI

from kittiodom.app.cli import main

SCANS = KITTI / "sequences" / "00" / "velodyne"


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_a_file_given_as_dataset_says_it_is_a_file(tmp_path, capsys):
    poses = KITTI / "poses" / "00.txt"
    assert main(["evaluate", "--estimator", "identity", "--dataset", str(poses), "--out", str(tmp_path / "o")]) == 2
    err = _one_error_line(capsys)
    assert str(poses) in err and "a file, not a dataset folder" in err and "not found" not in err


def test_a_folder_given_as_parameter_file_says_it_is_a_folder(tmp_path, capsys):
    assert main(["register", "--params", str(tmp_path), str(SCANS / "000094.bin"), str(SCANS / "000095.bin")]) == 2
    err = _one_error_line(capsys)
    assert str(tmp_path) in err and "a folder" in err and "not found" not in err


def test_register_json_output_is_an_initial_guess(tmp_path, capsys):
    pair = [str(SCANS / "000094.bin"), str(SCANS / "000095.bin")]
    assert main(["register", "--estimator", "icp", "--json", *pair]) == 0
    guess = tmp_path / "guess.json"
    guess.write_text(capsys.readouterr().out)
    first = np.array(json.loads(guess.read_text())["T"])
    assert np.linalg.norm(first[:3, 3]) > 0.3  # a real motion, not the identity
    assert main(["register", "--estimator", "icp", "--init", str(guess), "--json", *pair]) == 0
    again = np.array(json.loads(capsys.readouterr().out)["T"])
    assert np.abs(again - first).max() < 0.01  # started at its own answer, ICP stays there
    guess.write_text('{"not": "register output"}')
    assert main(["register", "--estimator", "identity", "--init", str(guess), *pair]) == 2
    assert "register --json" in _one_error_line(capsys)


def test_a_closed_pipe_is_not_an_error():
    """``kittiodom estimators --json | head``: the reader left; no "error: Broken pipe", exit 0."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        out = subprocess.run([sys.executable, "-P", "-m", "kittiodom", "estimators", "--json"], stdout=write_end,
                             stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write_end)
    assert out.returncode == 0 and out.stderr == ""


def test_a_misspelt_estimator_gets_a_suggestion(tmp_path, capsys):
    assert main(["evaluate", "--estimator", "kiss_icp", "--dataset", str(KITTI), "--sequences", "00",
                 "--out", str(tmp_path / "o")]) == 2
    err = _one_error_line(capsys)
    assert "unknown estimator 'kiss_icp' (did you mean 'kiss-icp'?)" in err and "available: " in err


def test_a_cuda_device_names_the_option_the_user_gave(capsys):
    pytest.importorskip("torch")
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the message is for machines without it")
    pair = [str(SCANS / "000094.bin"), str(SCANS / "000095.bin")]
    assert main(["register", "--estimator", "deep:pretrained", "--param", "device=cuda", *pair]) == 2
    err = _one_error_line(capsys)
    assert "--param device=cuda: CUDA is not available" in err and "use --param device=cpu" in err
    assert "--device" not in err


def test_evaluate_and_report_show_an_overall_bar_that_stays(tmp_path, monkeypatch):
    """One bar over every (estimator, sequence) run of evaluate, and one over the report's figures,
    both left on screen when done (``leave=True``); the bars of a run's scans vanish."""
    import kittiodom.app.evaluation as evaluation
    import kittiodom.app.report.figures as figures
    from kittiodom import progress as real

    bars = []

    def spy(iterable, desc, total=None, unit="it", leave=False):
        items = list(iterable)
        bars.append((desc, len(items), leave))
        return real.progress(items, desc, total, unit, leave)

    monkeypatch.setattr(evaluation, "progress", spy)
    monkeypatch.setattr(figures, "progress", spy)
    results = tmp_path / "orb"
    results.mkdir()
    orb = (KITTI.parent / "trajectories" / "kitti00_orb_slam2.txt").read_bytes()
    (results / "00.txt").write_bytes(orb)
    out = tmp_path / "ev"
    assert main(["evaluate", "--estimator", f"file:{results}", "--estimator", f"file:{results}", "--label", "a",
                 "--label", "b", "--dataset", str(KITTI), "--sequences", "00", "--out", str(out), "--no-plots"]) == 0
    assert ("evaluate", 2, True) in bars
    assert main(["report", str(out), "--out", str(tmp_path / "report")]) == 0
    assert any(desc == "report figures" and n >= 3 and leave for desc, n, leave in bars)


def test_a_negative_value_reaches_its_option(tmp_path, capsys):
    """``--frames -1:5`` is checked by --frames itself, not refused by argparse as a missing argument."""
    from kittiodom.app.cli import joined_values

    assert joined_values(["evaluate", "--frames", "-1:5", "--quiet", "--seed", "-3"]) == [
        "evaluate", "--frames=-1:5", "--quiet", "--seed=-3"]
    assert joined_values(["--frames=0:5", "-1"]) == ["--frames=0:5", "-1"]
    assert main(["evaluate", "--estimator", "identity", "--dataset", str(KITTI), "--sequences", "00", "--frames", "-1:5",
                 "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err.strip() == "error: --frames: expected A:B (either may be left out), not '-1:5'"
    assert not (tmp_path / "out").exists()
