"""End to end on a simulated sequence along the real trajectory of KITTI 00: kiss-icp, icp and the
constant-velocity floor compared by ``kittiodom evaluate``.

CI runs a shorter variant (200 frames, 1000 azimuth steps, about a minute on 2 cores). The
figures in docs/experiments come from the full variant, 300 frames at the simulator's default resolution::

    KITTIODOM_SIM_FRAMES=300 KITTIODOM_SIM_AZIMUTH=2000 pytest tests/test_estimators_sim.py
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import pytest

from kittiodom.app.cli import main

DATA = Path(__file__).parent / "data" / "kitti"
FRAMES = int(os.environ.get("KITTIODOM_SIM_FRAMES", "200"))
AZIMUTH = int(os.environ.get("KITTIODOM_SIM_AZIMUTH", "1000"))


@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> Path:
    from kittiodom.sim import SensorConfig, SimConfig, simulate

    root = tmp_path_factory.mktemp("sim")
    config = SimConfig(sequence_id="00", frames=(0, FRAMES), trajectory=DATA / "poses" / "00.txt", seed=0,
                       sensor=SensorConfig(azimuth_steps=AZIMUTH))
    simulate(root, config, workers=2, progress=False)
    return root


@pytest.mark.slow
def test_compare_on_simulated_sequence(simulated, tmp_path, capsys):
    out = tmp_path / "cmp"
    code = main(["evaluate", "--estimator", "kiss-icp", "--estimator", "icp", "--estimator", "constant-velocity",
                 "--dataset", str(simulated), "--sequences", "00", "--out", str(out), "--quiet"])
    table = capsys.readouterr().out
    assert code == 0
    print(table)  # shown with pytest -s: the figures of this run
    with open(out / "comparison.csv", newline="") as f:
        rows = {(r["estimator"], r["sequence"]): r for r in csv.DictReader(f)}
    t_rel = {name: float(rows[(name, "00")]["t_rel_pct"]) for name in ("kiss-icp", "icp", "constant-velocity")}
    rte = {name: float(rows[(name, "00")]["rte_m"]) for name in t_rel}
    assert int(rows[("kiss-icp", "00")]["frames"]) == FRAMES
    assert int(rows[("kiss-icp", "00")]["segments"]) > 0
    assert t_rel["kiss-icp"] < 2.0, t_rel
    assert t_rel["icp"] < t_rel["constant-velocity"] and rte["icp"] < rte["constant-velocity"], (t_rel, rte)
    assert json.loads((out / "comparison.json").read_text())["best_t_rel"]["00"] != "constant-velocity"
    for name in t_rel:  # the printed table has a row per estimator
        assert any(line.split()[:2] == ["00", name] or line.split()[:2] == ["00", name + "*"]
                   for line in table.splitlines()), table
        assert (out / name / "00.txt").is_file() and (out / name / "00_timings.csv").is_file()
    assert (out / "plots" / "00_trajectory.png").stat().st_size > 0
