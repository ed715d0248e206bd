"""The report's statistics (issue 29): intervals, paired comparisons, several runs, the statistics
people expect, LaTeX of every table.

Inputs are real: ORB-SLAM2 and S-PTAM on KITTI 00 and the kitti-odom-eval example trajectories of
09 and 10, scored against the real ground truth by the real ``kittiodom evaluate``.
"""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from kittiodom.app.cli import main
from kittiodom.app.report.statistics import holm

DATA = Path(__file__).resolve().parent / "data"
TRAJ = DATA / "trajectories"
RESAMPLES = "200"


def evaluate(out: Path, estimators: list[tuple[str, str]], sequences=("00",)) -> Path:
    argv = ["evaluate", "--dataset", str(DATA / "kitti"), "--sequences", *sequences, "--out", str(out), "--quiet",
            "--no-plots"]
    for spec, label in estimators:
        argv += ["--estimator", spec, "--label", label]
    assert main(argv) == 0
    return out


def report(out: Path, *inputs: Path, extra: list[str] = ()) -> str:
    assert main(["report", *map(str, inputs), "--out", str(out), "--resamples", RESAMPLES, *extra]) == 0
    return (out / "report.md").read_text()


def md_table(md: str, heading: str) -> tuple[list[str], list[list[str]]]:
    lines = md.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith("## " + heading))
    j = next(k for k in range(i + 1, len(lines)) if lines[k].startswith("|"))
    rows = []
    while j < len(lines) and lines[j].startswith("|"):
        rows.append([c.strip() for c in lines[j].strip()[1:-1].split(" | ")])
        j += 1
    header, _sep, *body = rows
    return header, body


INTERVAL = re.compile(r"^(-?\d+\.\d+) \[(-?\d+\.\d+), (-?\d+\.\d+)\]†?$")


def parse_interval(cell: str) -> tuple[float, float, float]:
    m = INTERVAL.match(cell)
    assert m, cell
    return float(m.group(1)), float(m.group(2)), float(m.group(3))


@pytest.fixture(scope="module")
def orb_sptam(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("orb")
    for name, file in (("orb", "kitti00_orb_slam2.txt"), ("sptam", "kitti00_s_ptam.txt")):
        (root / name).mkdir()
        shutil.copy(TRAJ / file, root / name / "00.txt")
    return evaluate(root / "ev", [(f"file:{root / 'orb'}", "orb-slam2"), (f"file:{root / 'sptam'}", "s-ptam"),
                                  (f"file:{root / 'orb'}", "orb-slam2-again")])


def test_orb_slam2_beats_s_ptam_on_00_and_a_trajectory_ties_itself(tmp_path, orb_sptam):
    md = report(tmp_path / "r", orb_sptam, extra=["--intervals", "item"])
    header, body = md_table(md, "Paired comparisons")
    rows = {(r[0], r[1], r[2].split(" ")[0]): dict(zip(header, r, strict=True)) for r in body}
    t = rows[("orb-slam2", "s-ptam", "t_rel")]
    diff, low, high = parse_interval(t["A − B [interval]"])
    metrics = {lab: json.loads((orb_sptam / lab / "metrics.json").read_text())["sequences"]["00"]
               for lab in ("orb-slam2", "s-ptam")}
    assert diff == pytest.approx(metrics["orb-slam2"]["t_rel_pct"] - metrics["s-ptam"]["t_rel_pct"], abs=6e-4)
    assert low < diff < high < 0  # ORB-SLAM2's t_rel is lower, and the interval says it holds
    assert float(t["p"]) <= 0.01  # the smallest p a sign-flip test of RESAMPLES flips gives, rounded
    assert t["at 95%"] == "**A lower**"
    for stat in ("t_rel", "r_rel", "RTE", "RRE"):
        same = rows[("orb-slam2", "orb-slam2-again", stat)]
        d, lo, hi = parse_interval(same["A − B [interval]"])
        assert d == lo == hi == 0.0 and float(same["p"]) == 1.0 and same["at 95%"] == "not different"
    paired = pd.read_csv(tmp_path / "r" / "tables" / "paired.csv")
    assert set(paired["statistic"]) == {"t_rel_pct", "r_rel_deg_per_100m", "rte_m", "rre_deg"}
    assert (paired["p_holm"] >= paired["p_value"] - 1e-12).all()


def test_interval_table_holds_the_metrics_and_brackets_them(tmp_path, orb_sptam):
    md = report(tmp_path / "r", orb_sptam)
    header, body = md_table(md, "Confidence intervals")
    assert header == ["Sequence", "Estimator", "t_rel (%)", "r_rel (deg/100 m)", "ATE (m)", "RTE mean (m)",
                      "RRE mean (°)"]
    keys = ["t_rel_pct", "r_rel_deg_per_100m", "ate_m", "rte_m", "rre_deg"]
    decimals = [2, 2, 3, 4, 4]
    for row in body:
        m = json.loads((orb_sptam / row[1] / "metrics.json").read_text())["sequences"]["00"]
        for cell, key, d in zip(row[2:], keys, decimals, strict=True):
            est, low, high = parse_interval(cell)
            assert abs(est - m[key]) <= 0.5 * 10**-d + 1e-9
            assert low <= est <= high and high > low
    frame = pd.read_csv(tmp_path / "r" / "tables" / "intervals.csv")
    assert set(frame["scheme"]) == {"trajectory", "item"}
    assert (frame[frame["statistic"].isin(["rte_m", "rre_deg"])]["scheme"] == "item").all()
    # deterministic for a seed, another seed draws other resamples
    report(tmp_path / "again", orb_sptam)
    assert (tmp_path / "again" / "tables" / "intervals.csv").read_bytes() == \
        (tmp_path / "r" / "tables" / "intervals.csv").read_bytes()
    report(tmp_path / "seed", orb_sptam, extra=["--seed", "7"])
    assert (tmp_path / "seed" / "tables" / "intervals.csv").read_bytes() != \
        (tmp_path / "r" / "tables" / "intervals.csv").read_bytes()


def test_no_intervals_option_and_bad_statistics_options(tmp_path, orb_sptam, capsys):
    md = report(tmp_path / "none", orb_sptam, extra=["--intervals", "none"])
    assert "## Confidence intervals" not in md and "## Paired comparisons" not in md
    for bad, words in ((["--level", "1.5"], "--level"), (["--resamples", "0"], "--resamples"),
                       (["--block-frames", "0"], "--block-frames"), (["--baseline", "nope"], "--baseline"),
                       (["--group", "x=orb-slam2"], "--group"), (["--group", "x=orb-slam2,ghost"], "ghost")):
        capsys.readouterr()
        assert main(["report", str(orb_sptam), "--out", str(tmp_path / "bad"), *bad]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and words in err, err
        assert not (tmp_path / "bad").exists()


def _noisy_copy(src: Path, dst: Path, seed: int) -> None:
    """The example trajectory with a small random rotation composed on every pose (another 'run')."""
    from scipy.spatial.transform import Rotation

    from kittiodom.kitti import read_poses, write_poses

    dst.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for seq in ("09", "10"):
        traj = read_poses(src / f"{seq}.txt")
        poses = traj.poses.copy()
        drift = Rotation.from_rotvec(np.cumsum(rng.normal(0, 2e-5, (len(poses), 3)), axis=0)).as_matrix()
        poses[:, :3, :3] = poses[:, :3, :3] @ drift
        write_poses(dst / f"{seq}.txt", poses)


def test_several_runs_share_a_label_and_are_summarised(tmp_path):
    from scipy import stats

    folders = []
    for k in range(3):
        _noisy_copy(TRAJ / "example_1", tmp_path / f"run{k}", k)
        folders.append(evaluate(tmp_path / f"ev{k}", [(f"file:{tmp_path / f'run{k}'}", "method")], ("09", "10")))
    md = report(tmp_path / "r", *folders, extra=["--intervals", "none"])
    header, body = md_table(md, "Several runs")
    rows = {(r[0], r[1]): r for r in body}
    assert ("method", "pooled (micro)") in rows and ("method", "mean (macro)") in rows
    for seq in ("09", "10"):
        values = [json.loads((f / "metrics.json").read_text())["sequences"][seq]["t_rel_pct"] for f in folders]
        cell = rows[("method", seq)][3]
        mean, std, low, high = map(float, re.match(r"(\S+) ± (\S+) \[(\S+), (\S+)\]", cell).groups())
        half = stats.t.ppf(0.975, 2) * np.std(values, ddof=1) / math.sqrt(3)
        assert mean == pytest.approx(np.mean(values), abs=0.005)
        assert std == pytest.approx(np.std(values, ddof=1), abs=0.005)
        assert (low, high) == pytest.approx((np.mean(values) - half, np.mean(values) + half), abs=0.005)
        assert rows[("method", seq)][2] == "3"
    # each run is still shown on its own, labelled by its folder
    drift_header, _ = md_table(md, "Drift per sequence")
    assert drift_header[1:] == [f"method (ev{k})" for k in range(3)]
    # an explicit group over labels as shown
    md = report(tmp_path / "g", *folders, extra=["--group", "two=method (ev0),method (ev2)", "--intervals", "none"])
    _, body = md_table(md, "Several runs")
    assert {r[0] for r in body} == {"two"} and all(r[2] == "2" for r in body)


def test_statistics_people_expect_match_evo_and_the_tables(tmp_path, orb_sptam):
    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PosePath3D

    from kittiodom.kitti import read_poses
    from kittiodom.transforms import nearest_rigid

    m = json.loads((orb_sptam / "orb-slam2" / "metrics.json").read_text())["sequences"]["00"]
    gt = PosePath3D(poses_se3=list(nearest_rigid(read_poses(DATA / "kitti" / "poses" / "00.txt").poses)))
    est = PosePath3D(poses_se3=list(nearest_rigid(read_poses(TRAJ / "kitti00_orb_slam2.txt").poses)))
    for relation, prefix in ((evo_metrics.PoseRelation.translation_part, "ate"),
                             (evo_metrics.PoseRelation.rotation_angle_deg, "ate_rot")):
        ape = evo_metrics.APE(relation)
        ape.process_data((gt, est))
        s = ape.get_all_statistics()
        if prefix == "ate":
            assert m["ate_m"] == pytest.approx(s["rmse"], rel=1e-8)
            for key in ("mean", "median", "std", "max"):
                assert m[f"ate_{key}_m"] == pytest.approx(s[key], rel=1e-8)
        else:
            assert m["ate_rot_deg"] == pytest.approx(s["rmse"], rel=1e-8)
            assert m["ate_rot_max_deg"] == pytest.approx(s["max"], rel=1e-8)
    errors = pd.read_csv(orb_sptam / "orb-slam2" / "00_errors.csv")
    for col, unit in (("rte", "m"), ("rre", "deg")):
        v = errors[f"{col}_{unit}"].to_numpy()
        assert m[f"{col}_median_{unit}"] == pytest.approx(np.median(v), rel=1e-8)
        assert m[f"{col}_std_{unit}"] == pytest.approx(np.std(v), rel=1e-8)
        assert m[f"{col}_max_{unit}"] == pytest.approx(np.max(v), rel=1e-8)


def test_pooled_rows_over_all_sequences(tmp_path):
    ev = evaluate(tmp_path / "ev", [(f"file:{TRAJ / 'example_1'}", "a"), (f"file:{TRAJ / 'example_0'}", "b")],
                  ("09", "10"))
    md = report(tmp_path / "r", ev, extra=["--intervals", "none"])
    header, body = md_table(md, "Frame-to-frame errors")
    rows = {(r[0], r[1]): dict(zip(header, r, strict=True)) for r in body}
    for label in ("a", "b"):
        pairs = pd.concat([pd.read_csv(ev / label / f"{s}_errors.csv") for s in ("09", "10")])
        per_seq = [pd.read_csv(ev / label / f"{s}_errors.csv")["rte_m"].mean() for s in ("09", "10")]
        pooled = float(rows[("pooled (micro)", label)]["RTE mean (m)"].strip("*"))
        macro = float(rows[("mean (macro)", label)]["RTE mean (m)"].strip("*"))
        assert pooled == pytest.approx(pairs["rte_m"].mean(), abs=5e-5)
        assert macro == pytest.approx(np.mean(per_seq), abs=5e-5)
        assert float(rows[("pooled (micro)", label)]["max (m)"].strip("*")) == pytest.approx(pairs["rte_m"].max(),
                                                                                            abs=5e-5)
    header, body = md_table(md, "Absolute trajectory error")
    rows = {(r[0], r[1]): dict(zip(header, r, strict=True)) for r in body}
    for label in ("a", "b"):
        m = json.loads((ev / label / "metrics.json").read_text())["sequences"]
        n = np.array([m[s]["frames"] for s in ("09", "10")], float)
        rmse = np.sqrt((n * np.array([m[s]["ate_m"] for s in ("09", "10")]) ** 2).sum() / n.sum())
        assert float(rows[("pooled (micro)", label)]["ATE RMSE (m)"].strip("*")) == pytest.approx(rmse, abs=5e-4)
        assert rows[("pooled (micro)", label)]["median (m)"] == "—"  # a median does not pool


def test_every_table_has_latex_with_aligned_numbers(tmp_path, orb_sptam):
    report(tmp_path / "r", orb_sptam)
    tables = tmp_path / "r" / "tables"
    csvs = {p.stem for p in tables.glob("*.csv")}
    texs = {p.stem for p in tables.glob("*.tex")}
    assert {"drift", "intervals", "paired", "ate", "errors"} <= texs and texs <= csvs
    drift = (tables / "drift.tex").read_text()
    assert r"\toprule" in drift and r"\midrule" in drift and r"\bottomrule" in drift
    assert drift.count("{t\\_rel (\\%)}") == 3 and drift.count("{r\\_rel (deg/100 m)}") == 3  # own columns
    assert "S[table-format=" in drift and r"\bfseries 0.70" in drift
    assert r"\multicolumn{2}{c}{orb-slam2}" in drift
    intervals = (tables / "intervals.tex").read_text()
    assert re.search(r"0\.70 & \[\d\.\d\d, \d\.\d\d\]", intervals)  # estimate aligned, interval beside it


def test_holm_adjustment():
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5]) == [0.5]
    assert holm([0.9, 0.8]) == pytest.approx([1.0, 1.0])


def test_benchmark_rows_record_packages_parameters_and_runtime(tmp_path):
    """evaluate with several estimators writes benchmark.csv: per estimator the package it runs on and its
    version, the parameters given, the figures and ms/frame; the report shows the same rows."""
    from importlib.metadata import version

    out = tmp_path / "ev"
    assert main(["evaluate", "--dataset", str(DATA / "kitti"), "--sequences", "00", "--frames", "94:96",
                 "--estimator", "icp", "--param", "max_correspondence_distance=0.5",
                 "--estimator", "constant-velocity", "--out", str(out), "--quiet", "--no-plots"]) == 0
    bench = pd.read_csv(out / "benchmark.csv")
    rows = {r.estimator: r for r in bench.itertuples()}
    assert rows["icp"].packages == f"open3d {version('open3d')}"
    assert rows["icp"].parameters == "max_correspondence_distance=0.5"
    assert pd.isna(rows["constant-velocity"].packages) and rows["constant-velocity"].parameters == "defaults"
    for label in ("icp", "constant-velocity"):
        m = json.loads((out / label / "metrics.json").read_text())
        assert rows[label].runtime_ms_per_frame == pytest.approx(m["mean"]["runtime_ms_per_frame"], rel=1e-9)
        assert rows[label].rte_m == pytest.approx(m["mean"]["rte_m"], rel=1e-9)
        assert rows[label].runtime_ms_per_frame > 0
    md = report(tmp_path / "r", out, extra=["--intervals", "none"])
    header, body = md_table(md, "Benchmark")
    shown = {r[0]: dict(zip(header, r, strict=True)) for r in body}
    assert shown["icp"]["packages"] == f"open3d {version('open3d')}"
    assert float(shown["icp"]["runtime (ms/frame)"]) == pytest.approx(rows["icp"].runtime_ms_per_frame, abs=0.05)


def test_the_committed_simkitti_runs_are_reported_as_runs(tmp_path):
    """The three FPS draws of the shipped model on SimKITTI 09–10 committed in reports/evaluations
    (reports/simkitti-runs is their report) form one group of 3 runs whose mean is the runs' mean."""
    root = Path(__file__).resolve().parents[1] / "reports" / "evaluations"
    folders = [root / f"simkitti-deep-seed{k}" for k in range(3)]
    md = report(tmp_path / "r", *folders, extra=["--intervals", "none"])
    _, body = md_table(md, "Several runs")
    rows = {r[1]: r for r in body if r[0] == "deep-pretrained"}
    assert set(rows) == {"09", "10", "mean (macro)", "pooled (micro)"} and all(r[2] == "3" for r in rows.values())
    seeds = [json.loads((f / "run.json").read_text())["estimator"]["params"]["seed"] for f in folders]
    assert sorted(int(x) for x in seeds) == [0, 1, 2]  # three FPS draws of one model
    for seq in ("09", "10"):
        values = [json.loads((f / "metrics.json").read_text())["sequences"][seq]["t_rel_pct"] for f in folders]
        assert float(rows[seq][3].split(" ± ")[0]) == pytest.approx(np.mean(values), abs=0.005)
        assert len(set(values)) == 3  # the draws differ
