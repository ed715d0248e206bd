"""``kittiodom evaluate --estimator file:DIR``: output contract, agreement with the metrics and
the devkit port, bad input (exit 2, one line naming the file, nothing in OUT_DIR), start-up cost.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import devkit_port as dp
import numpy as np
import pandas as pd
import pytest
from conftest import KITTI, TRAJECTORIES

from kittiodom import kitti
from kittiodom.app.cli import main
from kittiodom.eval.metrics import evaluate_sequence

ROOT = Path(__file__).resolve().parent.parent
CONTRACT_KEYS = {
    "t_rel_pct",
    "r_rel_deg_per_100m",
    "ate_m",
    "rte_m",
    "rte_rmse_m",
    "rre_deg",
    "rre_rmse_deg",
    "frames",
    "segments",
    "path_length_m",
    "runtime_ms_per_frame",
    "fps",
    "failed_frames",
}
METRICS = ("t_rel_pct", "r_rel_deg_per_100m", "ate_m", "rte_m", "rte_rmse_m", "rre_deg", "rre_rmse_deg")


def _evaluate(results, out, *extra, sequences=("09", "10"), align="none", dataset=KITTI) -> int:
    argv = ["evaluate", "--estimator", f"file:{results}", "--dataset", str(dataset), "--sequences", *sequences]
    return main([*argv, "--align", align, "--out", str(out), "--quiet", *extra])


def _empty_or_absent(path: Path) -> bool:
    return not path.exists() or not any(path.iterdir())


@pytest.fixture(scope="module")
def example_1_out(tmp_path_factory):
    """One full evaluation of example_1 on 09 and 10, with plots (shared by the contract tests)."""
    out = tmp_path_factory.mktemp("eval") / "out"
    assert _evaluate(TRAJECTORIES / "example_1", out) == 0
    return out


def test_metrics_json_contract_and_values(example_1_out):
    doc = json.loads((example_1_out / "metrics.json").read_text())
    assert doc["estimator"] == "file-example_1" and doc["align"] == "none"
    assert list(doc["sequences"]) == ["09", "10"]
    for seq, values in doc["sequences"].items():
        assert CONTRACT_KEYS <= set(values), CONTRACT_KEYS - set(values)
        gt = kitti.read_poses(KITTI / "poses" / f"{seq}.txt")
        m = evaluate_sequence(gt, kitti.read_poses(TRAJECTORIES / "example_1" / f"{seq}.txt"), "none")
        for key in METRICS + ("path_length_m",):
            np.testing.assert_allclose(values[key], m.values[key], rtol=1e-12, err_msg=key)
        assert values["frames"] == len(gt) and values["segments"] == m.values["segments"]
        assert values["runtime_ms_per_frame"] is None and values["fps"] is None and values["failed_frames"] == 0
        # and against the plain devkit port, independently
        port = dp.evaluate(
            dp.load_poses(KITTI / "poses" / f"{seq}.txt"), dp.load_poses(TRAJECTORIES / "example_1" / f"{seq}.txt")
        )
        for key in METRICS:
            np.testing.assert_allclose(values[key], port[key], rtol=1e-9, err_msg=key)
    for key in METRICS:
        np.testing.assert_allclose(doc["mean"][key], np.mean([v[key] for v in doc["sequences"].values()]), rtol=1e-12)
    # pooled: the devkit's mean over all segments of all sequences
    errs = [e for seq in ("09", "10") for e in _port_errors("example_1", seq)]
    np.testing.assert_allclose(doc["pooled"]["t_rel_pct"], 100 * np.mean([e[2] for e in errs]), rtol=1e-9)
    np.testing.assert_allclose(doc["pooled"]["r_rel_deg_per_100m"], 100 * np.degrees(np.mean([e[1] for e in errs])), rtol=1e-9)


def _port_errors(name: str, seq: str):
    return dp.evaluate(dp.load_poses(KITTI / "poses" / f"{seq}.txt"), dp.load_poses(TRAJECTORIES / name / f"{seq}.txt"))["errors"]


def test_metrics_csv_and_sequence_tables(example_1_out):
    doc = json.loads((example_1_out / "metrics.json").read_text())
    table = pd.read_csv(example_1_out / "metrics.csv", dtype={"sequence": str})
    assert table["sequence"].tolist() == ["09", "10", "mean"]
    assert CONTRACT_KEYS <= set(table.columns)
    for _, row in table.iterrows():
        values = doc["mean"] if row["sequence"] == "mean" else doc["sequences"][row["sequence"]]
        for key in METRICS:
            np.testing.assert_allclose(row[key], values[key], rtol=1e-8)
    port = dp.evaluate(dp.load_poses(KITTI / "poses" / "09.txt"), dp.load_poses(TRAJECTORIES / "example_1" / "09.txt"))
    drift = pd.read_csv(example_1_out / "09_drift.csv")
    assert list(drift.columns) == ["first_frame", "length_m", "speed_mps", "t_err_pct", "r_err_deg_per_100m"]
    assert len(drift) == port["segments"]
    np.testing.assert_allclose(drift["t_err_pct"], [100 * e[2] for e in port["errors"]], rtol=1e-8)
    by_length = pd.read_csv(example_1_out / "09_drift_length.csv")
    assert list(by_length.columns) == ["length_m", "t_rel_pct", "r_rel_deg_per_100m", "segments"]
    np.testing.assert_allclose(by_length.to_numpy(), np.array(port["by_length"]), rtol=1e-8)
    by_speed = pd.read_csv(example_1_out / "09_drift_speed.csv")
    np.testing.assert_allclose(by_speed.to_numpy(), np.array(port["by_speed"]), rtol=1e-8)
    errors = pd.read_csv(example_1_out / "09_errors.csv")
    assert list(errors.columns) == ["frame", "rte_m", "rre_deg"] and len(errors) == 1590
    np.testing.assert_allclose(errors["rte_m"], port["rte"], rtol=1e-8, atol=1e-12)


def test_trajectories_run_json_and_plots(example_1_out):
    for seq in ("09", "10"):
        est = kitti.read_poses(example_1_out / f"{seq}.txt")
        np.testing.assert_allclose(est.poses, kitti.read_poses(TRAJECTORIES / "example_1" / f"{seq}.txt").poses, atol=1e-12)
        gt = kitti.read_poses(example_1_out / "gt" / f"{seq}.txt")
        np.testing.assert_allclose(gt.poses, kitti.read_poses(KITTI / "poses" / f"{seq}.txt").poses, atol=1e-15)
        for kind in ("trajectory", "drift_length", "drift_speed"):
            png = example_1_out / "plots" / f"{seq}_{kind}.png"
            data = png.read_bytes()
            assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, png
    run = json.loads((example_1_out / "run.json").read_text())
    assert run["kind"] == "kittiodom-evaluate" and run["align"] == "none"
    assert run["provenance"]["kind"] == "kittiodom-evaluate" and not {"version", "created", "versions"} & set(run)
    assert run["estimator"]["name"] == "file" and run["estimator"]["label"] == "file-example_1"
    seqs = run["dataset"]["sequences"]
    assert seqs["09"]["frames"] == 1591 and seqs["10"]["frames"] == 1201
    assert seqs["09"]["ground_truth_sha256"] == hashlib.sha256((KITTI / "poses" / "09.txt").read_bytes()).hexdigest()
    assert not list(example_1_out.parent.glob(".*"))  # no staging left after success


def test_prints_a_table(tmp_path, capsys):
    assert _evaluate(TRAJECTORIES / "example_1", tmp_path / "out", "--no-plots", sequences=("09-10",)) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert any(line.startswith("09") and "2.607" in line for line in lines), out
    assert any(line.startswith("10") and "2.293" in line for line in lines), out
    assert any(line.startswith("mean") for line in lines), out
    doc = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert list(doc["sequences"]) == ["09", "10"]


@pytest.mark.parametrize("align", ["sim3", "scale"])
def test_sparse_monocular_estimate_with_alignment(tmp_path, align):
    """example_0: 13-column files starting at frame 2 / 4, no metric scale."""
    out = tmp_path / "out"
    assert _evaluate(TRAJECTORIES / "example_0", out, "--no-plots", align=align) == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["align"] == align
    for seq in ("09", "10"):
        port = dp.evaluate(
            dp.load_poses(KITTI / "poses" / f"{seq}.txt"), dp.load_poses(TRAJECTORIES / "example_0" / f"{seq}.txt"), align
        )
        for key in METRICS:
            np.testing.assert_allclose(doc["sequences"][seq][key], port[key], rtol=1e-9, err_msg=key)
        assert doc["sequences"][seq]["frames"] == port["frames"] < {"09": 1591, "10": 1201}[seq]
        written = kitti.read_poses(out / f"{seq}.txt")  # frame indices survive (13 columns)
        np.testing.assert_array_equal(written.frames, sorted(dp.load_poses(TRAJECTORIES / "example_0" / f"{seq}.txt")))


def test_sequence_without_ground_truth(tmp_path, tiny_kitti_root):
    root = tiny_kitti_root({"09": None})
    (root / "sequences" / "11").mkdir()
    shutil.copy(KITTI / "sequences" / "09" / "calib.txt", root / "sequences" / "11" / "calib.txt")
    results = tmp_path / "res"
    results.mkdir()
    shutil.copy(TRAJECTORIES / "example_1" / "09.txt", results / "09.txt")
    shutil.copy(TRAJECTORIES / "example_1" / "10.txt", results / "11.txt")
    out = tmp_path / "out"
    assert _evaluate(results, out, "--no-plots", sequences=("09", "11"), dataset=root) == 0
    doc = json.loads((out / "metrics.json").read_text())
    no_gt = doc["sequences"]["11"]
    assert no_gt["ground_truth"] is False and doc["sequences"]["09"]["ground_truth"] is True
    # the contract: such sequences appear with null metrics
    assert CONTRACT_KEYS <= set(no_gt), CONTRACT_KEYS - set(no_gt)
    assert all(no_gt[key] is None for key in METRICS)
    assert doc["sequences"]["11"]["frames"] == 1201
    np.testing.assert_allclose(doc["mean"]["t_rel_pct"], doc["sequences"]["09"]["t_rel_pct"])


def test_out_dir_is_the_current_folder(tmp_path, monkeypatch):
    here = tmp_path / "results_here"
    here.mkdir()
    monkeypatch.chdir(here)
    assert _evaluate(TRAJECTORIES / "example_1", ".", "--no-plots", sequences=("10",)) == 0
    assert json.loads((tmp_path / "results_here" / "metrics.json").read_text())["sequences"]["10"]["frames"] == 1201


def test_several_estimators_compare(tmp_path):
    out = tmp_path / "out"
    argv = ["evaluate", "--estimator", f"file:{TRAJECTORIES / 'example_0'}", "--estimator"]
    argv += [f"file:{TRAJECTORIES / 'example_1'}", "--dataset", str(KITTI), "--sequences", "09", "--align", "sim3"]
    assert main([*argv, "--out", str(out), "--no-plots", "--quiet"]) == 0
    comparison = json.loads((out / "comparison.json").read_text())
    assert comparison["kind"] == "kittiodom-comparison"
    assert comparison["estimators"] == ["file-example_0", "file-example_1"]
    for label in comparison["estimators"]:
        assert (out / label / "metrics.json").is_file() and (out / label / "09.txt").is_file()
    assert (out / "comparison.csv").is_file()


def test_labels_name_estimators(tmp_path, capsys):
    """--label names the --estimator before it: the same spec twice with other parameters, side by side."""
    out = tmp_path / "out"
    spec = f"file:{TRAJECTORIES / 'example_1'}"
    argv = ["evaluate", "--estimator", spec, "--label", "ex1-none", "--estimator", spec, "--label", "ex1.b",
            "--dataset", str(KITTI), "--sequences", "09", "--no-plots", "--quiet"]
    assert main([*argv, "--out", str(out)]) == 0
    assert json.loads((out / "comparison.json").read_text())["estimators"] == ["ex1-none", "ex1.b"]
    assert json.loads((out / "ex1.b" / "metrics.json").read_text())["estimator"] == "ex1.b"
    bad = ["evaluate", "--estimator", spec, "--label", "a/b", "--dataset", str(KITTI), "--sequences", "09"]
    assert main([*bad, "--out", str(tmp_path / "o2")]) == 2
    assert "--label 'a/b'" in capsys.readouterr().err
    same = ["evaluate", "--estimator", spec, "--label", "x", "--estimator", spec, "--label", "x"]
    assert main([*same, "--dataset", str(KITTI), "--sequences", "09", "--out", str(tmp_path / "o3")]) == 2
    assert "two estimators are called the same" in capsys.readouterr().err
    assert not (tmp_path / "o2").exists() and not (tmp_path / "o3").exists()


# ----------------------------------------------------------------------------------------------
# bad input


def _results_with(tmp_path: Path, edit) -> Path:
    """A copy of example_1 (09, 10) with 09.txt's lines changed by ``edit(lines) -> lines``."""
    results = tmp_path / "res"
    shutil.copytree(TRAJECTORIES / "example_1", results)
    lines = (results / "09.txt").read_text().splitlines()
    (results / "09.txt").write_text("\n".join(edit(lines)) + "\n")
    return results


def _replace(n: int, fn):
    def edit(lines):
        lines = list(lines)
        lines[n - 1] = fn(lines[n - 1].split())
        return lines

    return edit


BAD = {
    "wrong_columns": (_replace(5, lambda v: " ".join(v[:11])), 5),
    "non_numeric": (_replace(7, lambda v: " ".join([*v[:3], "x1.5", *v[4:]])), 7),
    "nan": (_replace(9, lambda v: " ".join([*v[:3], "nan", *v[4:]])), 9),
    "non_rigid": (_replace(11, lambda v: " ".join(["1.5", *v[1:]])), 11),
    "too_short": (lambda lines: lines[:-3], None),
    "too_long": (lambda lines: [*lines, lines[-1]], None),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_estimate_file(tmp_path, capsys, case):
    edit, line = BAD[case]
    results = _results_with(tmp_path, edit)
    out = tmp_path / "out"
    assert _evaluate(results, out, "--no-plots") == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    where = f"{results / '09.txt'}:{line}:" if line else f"{results / '09.txt'}:"
    assert where in err, err
    if line is None:
        assert "1591" in err  # says what the ground truth holds
    assert _empty_or_absent(out)


def test_missing_trajectory_file(tmp_path, capsys):
    results = _results_with(tmp_path, lambda lines: lines)
    (results / "10.txt").unlink()
    out = tmp_path / "out"
    assert _evaluate(results, out, "--no-plots") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(results / "10.txt") in err, err
    assert _empty_or_absent(out)


def test_missing_results_folder_and_dataset(tmp_path, capsys):
    assert _evaluate(tmp_path / "nowhere", tmp_path / "out", "--no-plots") == 2
    assert str(tmp_path / "nowhere") in capsys.readouterr().err
    assert _evaluate(TRAJECTORIES / "example_1", tmp_path / "out", dataset=tmp_path / "no_kitti") == 2
    assert str(tmp_path / "no_kitti") in capsys.readouterr().err
    assert _empty_or_absent(tmp_path / "out")


def test_missing_sequence(tmp_path, capsys):
    out = tmp_path / "out"
    assert _evaluate(TRAJECTORIES / "example_1", out, "--no-plots", sequences=("09", "12")) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "12" in err and str(KITTI) in err, err
    assert _empty_or_absent(out)
    assert _evaluate(TRAJECTORIES / "example_1", out, "--no-plots", sequences=("10-09",)) == 2
    assert _empty_or_absent(out)


def test_bad_ground_truth_names_the_ground_truth(tmp_path, capsys, tiny_kitti_root):
    root = tiny_kitti_root({"09": None})
    lines = (root / "poses" / "09.txt").read_text().splitlines()
    lines[41] = "1 0 0 0 0 1 0 0 0 0 1"
    (root / "poses" / "09.txt").write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    assert _evaluate(TRAJECTORIES / "example_1", out, sequences=("09",), dataset=root) == 2
    assert f"{root / 'poses' / '09.txt'}:42:" in capsys.readouterr().err
    assert _empty_or_absent(out)


def test_failed_run_keeps_earlier_results(tmp_path, capsys):
    out = tmp_path / "out"
    assert _evaluate(TRAJECTORIES / "example_1", out, "--no-plots") == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    results = _results_with(tmp_path, _replace(3, lambda v: " ".join(v[:11])))
    assert _evaluate(results, out, "--no-plots") == 2
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_rerun_replaces_earlier_results(tmp_path):
    out = tmp_path / "out"
    assert _evaluate(TRAJECTORIES / "example_0", out, "--no-plots", sequences=("10",), align="sim3") == 0
    assert _evaluate(TRAJECTORIES / "example_1", out, "--no-plots", sequences=("09",)) == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["estimator"] == "file-example_1" and list(doc["sequences"]) == ["09"]
    assert not (out / "10.txt").exists()  # nothing left over from the first run


def test_one_bad_estimator_among_several_leaves_nothing(tmp_path, capsys):
    results = _results_with(tmp_path, _replace(3, lambda v: " ".join([*v[:3], "nan", *v[4:]])))
    out = tmp_path / "out"
    argv = ["evaluate", "--estimator", f"file:{TRAJECTORIES / 'example_1'}", "--estimator", f"file:{results}"]
    argv += ["--dataset", str(KITTI), "--sequences", "09", "--out", str(out), "--no-plots", "--quiet"]
    assert main(argv) == 2
    assert f"{results / '09.txt'}:3:" in capsys.readouterr().err
    assert _empty_or_absent(out)


def test_refuses_to_replace_a_foreign_folder(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    assert _evaluate(TRAJECTORIES / "example_1", out, "--no-plots") == 2
    assert str(out) in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["thesis.tex"]


def test_fixed_file_is_read_again_after_a_failed_run(tmp_path, capsys):
    """After an error the user fixes the file and reruns: the new file must be scored."""
    results = _results_with(tmp_path, lambda lines: lines[:-3])
    out = tmp_path / "out"
    assert _evaluate(results, out, "--no-plots") == 2
    shutil.copy(TRAJECTORIES / "example_1" / "09.txt", results / "09.txt")
    assert _evaluate(results, out, "--no-plots") == 0, capsys.readouterr().err
    assert json.loads((out / "metrics.json").read_text())["sequences"]["09"]["frames"] == 1591


# ----------------------------------------------------------------------------------------------
# a real process


WRAPPER = """
import json, runpy, sys
sys.argv = ["kittiodom", *sys.argv[1:]]
code = 0
try:
    runpy.run_module("kittiodom", run_name="__main__")
except SystemExit as exc:
    code = exc.code
heavy = sorted(m for m in ("open3d", "torch", "kiss_icp", "pypatchworkpp") if m in sys.modules)
print("WRAPPER " + json.dumps({"code": code, "heavy": heavy}), file=sys.stderr)
"""


def test_python_m_kittiodom_evaluate_sequence_00_stays_light(tmp_path):
    results = tmp_path / "orb_slam2"
    results.mkdir()
    shutil.copy(TRAJECTORIES / "kitti00_orb_slam2.txt", results / "00.txt")
    (tmp_path / "wrap.py").write_text(WRAPPER)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # the installed kittiodom only
    cmd = [sys.executable, str(tmp_path / "wrap.py"), "evaluate", "--estimator", f"file:{results}"]
    cmd += ["--dataset", str(KITTI), "--sequences", "00", "--out", str(tmp_path / "out")]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    report = json.loads(proc.stderr.split("WRAPPER ", 1)[1])
    assert report == {"code": 0, "heavy": []}, proc.stderr
    doc = json.loads((tmp_path / "out" / "metrics.json").read_text())
    port = dp.evaluate(dp.load_poses(KITTI / "poses" / "00.txt"), dp.load_poses(TRAJECTORIES / "kitti00_orb_slam2.txt"))
    np.testing.assert_allclose(doc["sequences"]["00"]["t_rel_pct"], port["t_rel_pct"], rtol=1e-9)
    np.testing.assert_allclose(doc["sequences"]["00"]["t_rel_pct"], 0.6997, atol=1e-4)
    assert (tmp_path / "out" / "plots" / "00_trajectory.png").is_file()
    # the plain module entry point too (no wrapper), exit code 0
    proc = subprocess.run(
        [sys.executable, "-m", "kittiodom", *cmd[2:-1], str(tmp_path / "out2"), "--no-plots"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "0.700" in proc.stdout


def test_workers_are_bounded_like_the_other_commands(tmp_path, capsys):
    """``--workers`` ≤ 256 for evaluate as for prepare and simulate: the same one-line error."""
    errors = []
    for argv in (["evaluate", "--estimator", f"file:{TRAJECTORIES / 'example_1'}", "--dataset", str(KITTI),
                  "--sequences", "09", "--out", str(tmp_path / "e"), "--quiet"],
                 ["prepare", "--dataset", str(KITTI), "--sequences", "09", "--out", str(tmp_path / "p")],
                 ["simulate", "--out", str(tmp_path / "s"), "--frames", "0:3", "--no-progress"]):
        assert main([*argv, "--workers", "1000"]) == 2
        errors.append(capsys.readouterr().err.strip())
    assert errors == ["error: --workers must be an integer >= 1 and <= 256, not 1000"] * 3, errors
    assert not any((tmp_path / name).exists() for name in "eps")
