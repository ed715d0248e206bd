"""``--devkit float32``: the official devkit binary's float32 arithmetic (kittiodom.eval.devkit32).

Checked three ways: against the figures the official binary printed (``official_devkit_figures.csv``,
1e-6 relative; the rows of trajectories that may be copied are in tests/data, the CVO and LeoQLi
rows are read from ../shared/data, which may not be copied), segment by segment against a plain
scalar port of the C++ code (tests/devkit_port.py), and for what differs from float64.
"""

from __future__ import annotations

import csv
import functools
import json
from pathlib import Path

import devkit_port as dp
import numpy as np
import pytest
from conftest import KITTI, TRAJECTORIES

from kittiodom.app.cli import main
from kittiodom.eval.devkit32 import float32_sum, segment_errors32
from kittiodom.eval.drift import pool, segment_errors
from kittiodom.eval.metrics import evaluate_sequence
from kittiodom.kitti import read_poses

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
RTOL = 1e-6
PUBLIC = TRAJECTORIES / "official_devkit_figures_public.csv"
SHARED_FIGURES = SHARED / "trajectories" / "official_devkit_figures.csv"


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


PUBLIC_ROWS = _rows(PUBLIC)
PUBLIC_NAMES = {r["trajectory"] for r in PUBLIC_ROWS}
SHARED_ROWS = [r for r in _rows(SHARED_FIGURES) if r["trajectory"] not in PUBLIC_NAMES] if SHARED_FIGURES.is_file() else []


@functools.cache
def _scores(traj_file: str, seq: str, devkit: str):
    return evaluate_sequence(read_poses(KITTI / "poses" / f"{seq}.txt"), read_poses(traj_file), devkit=devkit)


def _check_row(traj_file: Path, row: dict) -> None:
    m = _scores(str(traj_file), row["sequence"], "float32")
    assert m.values["segments"] == int(row["segments"])
    np.testing.assert_allclose(m.values["t_rel_pct"], float(row["t_rel_pct"]), rtol=RTOL)
    np.testing.assert_allclose(m.values["r_rel_deg_per_100m"], float(row["r_rel_deg_per_100m"]), rtol=RTOL)


@pytest.mark.parametrize("row", PUBLIC_ROWS, ids=[r["trajectory"] for r in PUBLIC_ROWS])
def test_float32_matches_the_official_binary(row):
    _check_row(TRAJECTORIES / row["trajectory"], row)


@pytest.mark.skipif(not SHARED_ROWS, reason="../shared/data (CVO, LeoQLi trajectories) not present")
@pytest.mark.parametrize("index", range(24))
def test_float32_matches_the_official_binary_shared(index):
    """The CVO and LeoQLi trajectories, read from ../shared/data (their files state no licence)."""
    assert len(SHARED_ROWS) == 24
    row = SHARED_ROWS[index]
    _check_row(SHARED / "trajectories" / row["trajectory"], row)


def test_the_shared_figures_hold_what_tests_data_copies():
    if not SHARED_FIGURES.is_file():
        pytest.skip("../shared/data not present")
    shared = {r["trajectory"]: r for r in _rows(SHARED_FIGURES)}
    assert len(shared) == 28
    for row in PUBLIC_ROWS:
        assert shared[row["trajectory"]] == row


def test_float64_default_is_unchanged_and_differs_from_the_binary():
    """The default stays the float64 definition (the plain float64 port), and that differs from
    the binary's figures by more than float32 mode does: the difference this mode explains."""
    for row in PUBLIC_ROWS:
        est = TRAJECTORIES / row["trajectory"]
        m64 = _scores(str(est), row["sequence"], "float64")
        default = evaluate_sequence(read_poses(KITTI / "poses" / f"{row['sequence']}.txt"), read_poses(est))
        assert default.values == m64.values
        port = dp.mean_errors(dp.calc_sequence_errors(dp.load_poses(KITTI / "poses" / f"{row['sequence']}.txt"),
                                                      dp.load_poses(est)))
        np.testing.assert_allclose([m64.values["t_rel_pct"], m64.values["r_rel_deg_per_100m"]], port, rtol=1e-9)
    orb = _scores(str(TRAJECTORIES / "kitti00_orb_slam2.txt"), "00", "float64").values["r_rel_deg_per_100m"]
    assert abs(orb / float(PUBLIC_ROWS[0]["r_rel_deg_per_100m"]) - 1) > 1e-5  # float64 is 8.6e-5 off here


@pytest.mark.parametrize("traj, seq", [("kitti00_orb_slam2.txt", "00"), ("example_1/10.txt", "10")])
def test_segments_equal_a_plain_port_of_the_binary(traj, seq):
    gt_d, est_d = dp.load_poses(KITTI / "poses" / f"{seq}.txt"), dp.load_poses(TRAJECTORIES / traj)
    err = dp.calc_sequence_errors32(gt_d, est_d)
    gt, est = read_poses(KITTI / "poses" / f"{seq}.txt"), read_poses(TRAJECTORIES / traj)
    s = segment_errors32(gt.poses, est.poses)
    np.testing.assert_array_equal(s.first_frame, [e[0] for e in err])
    np.testing.assert_array_equal(s.length, [e[3] for e in err])
    assert s.t_err.dtype == np.float32 and s.r_err.dtype == np.float32
    np.testing.assert_array_equal(s.speed, [e[4] for e in err])
    np.testing.assert_array_equal(s.t_err, [e[2] for e in err])  # bit for bit
    np.testing.assert_array_equal(s.r_err, [e[1] for e in err])
    np.testing.assert_allclose([s.t_rel_pct, s.r_rel_deg_per_100m], dp.save_stats32(err), rtol=1e-6)


def test_float32_distances_move_segment_ends_on_00():
    """On 00 the float32 path distances end four segments one frame off the float64 ones."""
    gt, est = read_poses(KITTI / "poses" / "00.txt"), read_poses(TRAJECTORIES / "kitti00_orb_slam2.txt")
    s32, s64 = segment_errors32(gt.poses, est.poses), segment_errors(gt.poses, est.poses)
    assert len(s32) == len(s64)
    moved = s32.speed != s64.speed.astype(np.float32)
    assert int(moved.sum()) == 4


def test_float32_sums_are_sequential():
    values = np.full(10**6, 0.1, dtype=np.float32)
    assert float32_sum(values) == np.cumsum(values, dtype=np.float32)[-1]
    assert float32_sum(values) != np.float32(values.sum(dtype=np.float32))  # numpy's pairwise sum differs
    assert abs(float(float32_sum(values)) - 1e5) > 1.0  # float32 accumulation drifts, as in the binary


def test_pooled_float32_over_sequences_is_the_binary_total():
    """Pooling float32 segments keeps float32 sums over the concatenated segments (``total_err``)."""
    parts = []
    for seq in ("09", "10"):
        gt, est = read_poses(KITTI / "poses" / f"{seq}.txt"), read_poses(TRAJECTORIES / "example_1" / f"{seq}.txt")
        parts.append(segment_errors32(gt.poses, est.poses))
    pooled = pool(parts)
    t = np.concatenate([p.t_err for p in parts])
    assert pooled.t_rel_pct == float(float32_sum(t) / np.float32(len(t))) * 100.0
    assert len(pooled) == 958 + 464


def test_cli_devkit_float32(tmp_path):
    out32, out64 = tmp_path / "o32", tmp_path / "o64"
    base = ["evaluate", "--estimator", f"file:{TRAJECTORIES / 'example_1'}", "--dataset", str(KITTI),
            "--sequences", "09", "10", "--no-plots", "--quiet"]
    assert main([*base, "--out", str(out32), "--devkit", "float32"]) == 0
    assert main([*base, "--out", str(out64)]) == 0
    d32 = json.loads((out32 / "metrics.json").read_text())
    d64 = json.loads((out64 / "metrics.json").read_text())
    for row in PUBLIC_ROWS[2:]:
        seq = row["sequence"]
        np.testing.assert_allclose(d32["sequences"][seq]["t_rel_pct"], float(row["t_rel_pct"]), rtol=RTOL)
        assert d32["sequences"][seq]["t_rel_pct"] != d64["sequences"][seq]["t_rel_pct"]
        assert d32["sequences"][seq]["ate_m"] == d64["sequences"][seq]["ate_m"]  # only the drift changes
    assert d32["pooled"]["devkit"] == "float32" and d64["pooled"]["devkit"] == "float64"
    assert json.loads((out32 / "run.json").read_text())["devkit"] == "float32"
