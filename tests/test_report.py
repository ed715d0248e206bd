"""``kittiodom report``: figures equal the metrics.json they come from, quoted figures stay in
quoted columns, optional sections appear only with their inputs, bad input fails cleanly.

The inputs are real ``kittiodom evaluate`` outputs (the kitti-odom-eval example trajectories of
09 and 10 scored against the real ground truth); a few tests edit copies of them to build cases
evaluate cannot produce quickly (a deep model's run.json, differing ground truth).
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
from kittiodom.app.report.runs import mean_sequences
from kittiodom.errors import InputError

DATA = Path(__file__).resolve().parent / "data"
LITERATURE = Path(__file__).resolve().parents[1] / "kittiodom" / "data" / "literature.json"
LABELS = ["file-example_1", "file-example_0"]


def evaluate_examples(out: Path, sequences=("09", "10"), examples=("example_1", "example_0")) -> Path:
    """Run the real ``kittiodom evaluate`` on the example trajectories; returns its OUT_DIR."""
    argv = ["evaluate"]
    for e in examples:
        argv += ["--estimator", f"file:{DATA / 'trajectories' / e}"]
    argv += ["--dataset", str(DATA / "kitti"), "--sequences", *sequences, "--out", str(out), "--quiet", "--no-plots"]
    assert main(argv) == 0
    return out


def md_table(md: str, heading: str) -> tuple[list[str], list[list[str]]]:
    """Header and body rows of the first Markdown table after the ``## heading…`` line."""
    lines = md.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith("## ") and line[3:].startswith(heading))
    j = next(k for k in range(i + 1, len(lines)) if lines[k].startswith("|"))
    rows = []
    while j < len(lines) and lines[j].startswith("|"):
        rows.append([c.strip() for c in lines[j].strip()[1:-1].split(" | ")])
        j += 1
    header, _separator, *body = rows
    return header, body


def num(cell: str) -> float | None:
    cell = cell.replace("**", "").strip()
    return None if cell == "—" else float(cell)


def pair(cell: str) -> tuple[float | None, float | None]:
    t, r = cell.split(" / ")
    return num(t), num(r)


def close(parsed: float | None, value: float | None, decimals: int) -> bool:
    if value is None:
        return parsed is None
    return parsed is not None and abs(parsed - value) <= 0.5 * 10**-decimals + 1e-12


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory) -> Path:
    return evaluate_examples(tmp_path_factory.mktemp("eval") / "both")


def metrics_of(results: Path, label: str) -> dict:
    return json.loads((results / label / "metrics.json").read_text())


def report(tmp_path: Path, *inputs: Path, literature: bool = False, name: str = "report") -> tuple[Path, str]:
    out = tmp_path / name
    argv = ["report", *map(str, inputs), "--out", str(out), "--resamples", "100"]
    if literature:
        argv += ["--literature", "paper"]
    assert main(argv) == 0
    return out, (out / "report.md").read_text()


def test_drift_table_equals_metrics_and_quoted_columns_stay_quoted(tmp_path, evaluated):
    out, md = report(tmp_path, evaluated, literature=True)
    header, body = md_table(md, "Drift per sequence")
    lit = json.loads(LITERATURE.read_text())
    quoted = [m["label"] + " [quoted]" for m in lit["methods"]]
    # measured columns first, exactly the estimators; quoted ones after them, all marked
    assert header == ["Sequence", *LABELS, *quoted]
    assert not any("quoted" in h for h in header[1:3])
    rows = {r[0]: r for r in body}
    assert list(rows) == ["09", "10", "mean (macro)", "pooled (micro)"]
    for col, label in enumerate(LABELS, start=1):
        m = metrics_of(evaluated, label)
        for seq in ("09", "10"):
            t, r = pair(rows[seq][col])
            assert close(t, m["sequences"][seq]["t_rel_pct"], 2)
            assert close(r, m["sequences"][seq]["r_rel_deg_per_100m"], 2)
        t, r = pair(rows["mean (macro)"][col])
        assert close(t, m["mean"]["t_rel_pct"], 2) and close(r, m["mean"]["r_rel_deg_per_100m"], 2)
        t, r = pair(rows["pooled (micro)"][col])
        assert close(t, m["pooled"]["t_rel_pct"], 2) and close(r, m["pooled"]["r_rel_deg_per_100m"], 2)
    for col, method in enumerate(lit["methods"], start=3):
        for seq in ("09", "10"):
            assert pair(rows[seq][col]) == tuple(method["values"][seq])
    # the transcription of the paper's Table 3 itself
    deeplo = dict(zip(header, rows["09"], strict=True))["DeepLO [quoted]"]
    ours_icp = dict(zip(header, rows["10"], strict=True))["Ours+ICP (paper) [quoted]"]
    assert deeplo == "13.35 / 4.45" and ours_icp == "6.22 / 2.33"
    # best measured value bold, per row and per figure; quoted cells never bold
    for seq in ("09", "10"):
        ts = [metrics_of(evaluated, lab)["sequences"][seq]["t_rel_pct"] for lab in LABELS]
        rs = [metrics_of(evaluated, lab)["sequences"][seq]["r_rel_deg_per_100m"] for lab in LABELS]
        for col in (1, 2):
            t_cell, r_cell = rows[seq][col].split(" / ")
            assert t_cell.startswith("**") == (col - 1 == int(np.argmin(ts)))
            assert r_cell.startswith("**") == (col - 1 == int(np.argmin(rs)))
        assert not any("**" in c for c in rows[seq][3:])


def test_csv_tables_keep_full_precision(tmp_path, evaluated):
    out, md = report(tmp_path, evaluated, literature=True)
    # the LaTeX table holds the same figures as the Markdown one, t_rel and r_rel in columns of their own
    tex = (out / "tables" / "drift.tex").read_text()
    for row in md_table(md, "Drift per sequence")[1]:
        cells = [row[0].replace("–", "--")] + [half for cell in row[1:] for half in cell.split(" / ")]
        cells = [re.sub(r"^\*\*(.+?)\*\*$", r"\\bfseries \1", c).replace("—", "{--}") for c in cells]
        assert " & ".join(cells) + r" \\" in tex, cells
    drift = pd.read_csv(out / "tables" / "drift.csv", dtype={"sequence": str})
    for label in LABELS:
        m = metrics_of(evaluated, label)
        for seq in ("09", "10"):
            row = drift[(drift.sequence == seq) & (drift.method == label)].iloc[0]
            assert row.kind == "measured"
            assert math.isclose(row.t_rel_pct, m["sequences"][seq]["t_rel_pct"], rel_tol=1e-9)
    assert set(drift[drift.kind == "quoted"].method) == {m["label"] for m in json.loads(LITERATURE.read_text())["methods"]}
    assert not set(drift[drift.kind == "measured"].method) & set(drift[drift.kind == "quoted"].method)
    errors = pd.read_csv(out / "tables" / "errors.csv", dtype={"sequence": str})
    row = errors[(errors.sequence == "10") & (errors.estimator == LABELS[0])].iloc[0]
    assert math.isclose(row.rte_m, metrics_of(evaluated, LABELS[0])["sequences"]["10"]["rte_m"], rel_tol=1e-9)


def test_error_table_equals_metrics(tmp_path, evaluated):
    _, md = report(tmp_path, evaluated)
    for heading, keys in (("Absolute trajectory error", {"ATE RMSE (m)": ("ate_m", 3), "median (m)": ("ate_median_m", 3),
                                                          "rotational ATE RMSE (°)": ("ate_rot_deg", 3)}),
                          ("Frame-to-frame errors", {"RTE mean (m)": ("rte_m", 4), "RMSE (m)": ("rte_rmse_m", 4),
                                                     "RRE mean (°)": ("rre_deg", 4), "RMSE (°)": ("rre_rmse_deg", 4)})):
        header, body = md_table(md, heading)
        assert len(body) == 8  # 2 estimators × (09, 10, mean, pooled)
        for row in body:
            cells = dict(zip(header, row, strict=True))
            if cells["Sequence"].startswith("pooled"):
                continue  # tests/test_report_statistics.py
            m = metrics_of(evaluated, cells["Estimator"])
            src = m["mean"] if cells["Sequence"].startswith("mean") else m["sequences"][cells["Sequence"]]
            for col, (key, decimals) in keys.items():
                assert close(num(cells[col]), src[key], decimals), (cells, key)
            if "frames" in cells:
                assert int(cells["frames"]) == src["frames"]
    header, body = md_table(md, "Benchmark")
    assert [r[header.index("runtime (ms/frame)")] for r in body] == ["—", "—"]  # files have no runtime
    assert "## Training" not in md and "## Ablation" not in md  # no training logs, no variants


def test_runtime_table_when_timed(tmp_path, evaluated):
    copy = tmp_path / "timed"
    shutil.copytree(evaluated, copy)
    for label, ms in zip(LABELS, (12.5, 40.0), strict=True):
        path = copy / label / "metrics.json"
        m = json.loads(path.read_text())
        for v in [*m["sequences"].values(), m["mean"]]:
            v["runtime_ms_per_frame"], v["fps"] = ms, 1000.0 / ms
        path.write_text(json.dumps(m))
    out, md = report(tmp_path, copy)
    header, body = md_table(md, "Benchmark")
    assert header[:4] == ["Estimator", "method", "packages", "parameters"]
    assert [(r[0], r[1], r[3], r[header.index("runtime (ms/frame)")]) for r in body] == [
        (LABELS[0], "file", "defaults", "12.5"), (LABELS[1], "file", "defaults", "40.0")]
    bench = pd.read_csv(out / "tables" / "benchmark.csv")
    assert bench["fps"].tolist() == [80.0, 25.0]


def test_single_estimator_folders_with_the_same_label_are_told_apart(tmp_path):
    a = evaluate_examples(tmp_path / "run_a", examples=("example_1",))
    b = evaluate_examples(tmp_path / "run_b", examples=("example_1",))
    assert (a / "metrics.json").is_file()  # single-estimator layout
    _, md = report(tmp_path, a, b)
    header, _ = md_table(md, "Drift per sequence")
    assert header[1:] == ["file-example_1 (run_a)", "file-example_1 (run_b)"]


def test_sequence_without_ground_truth(tmp_path):
    """A sequence evaluate scored without ground truth shows no figures and stays out of the mean."""
    root = tmp_path / "kitti"
    for seq in ("09", "11"):
        (root / "sequences" / seq).mkdir(parents=True)
        shutil.copy(DATA / "kitti" / "sequences" / "09" / "calib.txt", root / "sequences" / seq / "calib.txt")
    (root / "poses").mkdir()
    shutil.copy(DATA / "kitti" / "poses" / "09.txt", root / "poses" / "09.txt")
    traj = tmp_path / "traj"
    traj.mkdir()
    shutil.copy(DATA / "trajectories" / "example_1" / "09.txt", traj / "09.txt")
    shutil.copy(DATA / "trajectories" / "example_1" / "10.txt", traj / "11.txt")
    argv = ["evaluate", "--estimator", f"file:{traj}", "--dataset", str(root), "--sequences", "09", "11",
            "--out", str(tmp_path / "eval"), "--quiet", "--no-plots"]
    assert main(argv) == 0
    out, md = report(tmp_path, tmp_path / "eval")
    m = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    _, body = md_table(md, "Drift per sequence")
    rows = {r[0]: r[1] for r in body}
    assert rows["11"] == "— / —" and "11 has no ground truth" in md
    assert pair(rows["mean (macro)"]) == pair(rows["09"]) == pair(rows["pooled (micro)"])
    assert close(pair(rows["09"])[0], m["sequences"]["09"]["t_rel_pct"], 2)
    assert (out / "plots" / "11_trajectory.png").is_file()  # the estimate alone


def test_mean_row_prefers_test_sequences():
    assert mean_sequences(["00", "09", "10"]) == (["09", "10"], "mean 09–10 (macro)")
    assert mean_sequences(["00", "09"]) == (["09"], "mean 09 (macro)")
    assert mean_sequences(["00", "01"]) == (["00", "01"], "mean (macro)")
    assert mean_sequences(["09", "10"]) == (["09", "10"], "mean (macro)")


def _colour_pixels(png: Path, hex_colour: str) -> int:
    import matplotlib.image

    img = matplotlib.image.imread(png)[..., :3]
    target = np.array([int(hex_colour[i:i + 2], 16) for i in (1, 3, 5)]) / 255.0
    return int((np.abs(img - target).max(axis=-1) < 0.02).sum())


def test_plots_use_one_colour_per_estimator(tmp_path, evaluated):
    out, md = report(tmp_path, evaluated)
    colours = json.loads((out / "tables" / "colours.json").read_text())
    assert list(colours) == LABELS and len(set(colours.values())) == len(LABELS)
    pngs = sorted((out / "plots").glob("*.png"))
    assert {p.name for p in pngs} == {f"{s}_{k}.png" for s in ("09", "10") for k in (
        "trajectory", "elevation", "error_map", "drift", "errors_hist")} | {"drift_pooled.png", "errors_box.png",
                                                                           "intervals.png"}
    for png in pngs:
        assert f"(plots/{png.name})" in md
        for label, colour in colours.items():
            assert _colour_pixels(png, colour) > 10, (png.name, label)  # at least its legend entry


def test_report_folder_ownership(tmp_path, evaluated, capsys):
    """The report folder is marked as a report's and replaced only while its marker says so: a
    folder without the marker (even one holding report.md), another command's output or a foreign
    folder is not."""
    from kittiodom.atomic import OUTPUT_MARKER, mark_output_dir, output_kind

    out, _ = report(tmp_path, evaluated, name="owned")
    assert output_kind(out) == "report"
    (out / "stale.txt").write_text("old")
    report(tmp_path, evaluated, name="owned")
    assert output_kind(out) == "report" and not (out / "stale.txt").exists()
    (out / OUTPUT_MARKER).unlink()
    _fails(["report", str(evaluated), "--out", str(out)], capsys, "not a kittiodom report")
    assert (out / "report.md").is_file()
    shards = tmp_path / "shards"
    shards.mkdir()
    (shards / "index.h5").write_bytes(b"shards")
    mark_output_dir(shards, "prepare")
    _fails(["report", str(evaluated), "--out", str(shards)], capsys, "kittiodom prepare")
    assert (shards / "index.h5").read_bytes() == b"shards"
    nested = tmp_path / "nested"
    (nested / "plots").mkdir(parents=True)
    (nested / "plots" / "mine.png").write_bytes(b"png")
    _fails(["report", str(evaluated), "--out", str(nested)], capsys, "not a kittiodom report")
    assert (nested / "plots" / "mine.png").read_bytes() == b"png"


def _deep_copy(src: Path, dst: Path, label: str, params: dict, checkpoint: str | None) -> Path:
    """An evaluate folder re-labelled as a ``deep`` run (run.json edited; metrics kept)."""
    shutil.copytree(src, dst)
    run = json.loads((dst / "run.json").read_text())
    config = {"iterations": int(params.get("iterations", 3))}
    if checkpoint:
        config["checkpoint"] = checkpoint
    run["estimator"] = {"name": "deep", "label": label, "spec": f"deep:{checkpoint}", "params": params,
                        "config": config}
    (dst / "run.json").write_text(json.dumps(run))
    m = json.loads((dst / "metrics.json").read_text())
    m["estimator"] = label
    (dst / "metrics.json").write_text(json.dumps(m))
    return dst


def _training_run(folder: Path, iterations: int = 2, epochs: int = 4) -> Path:
    """A training RUN_DIR with ``iter_K/metrics.csv`` in the columns ``kittiodom train`` writes."""
    for k in range(1, iterations + 1):
        (folder / f"iter_{k}").mkdir(parents=True)
        rows = [{"epoch": e, "train_loss": 2.0 / (e * k), "train_error": 1.0, "val_error": 1.0,
                 "val_rte_mean": 0.1 / (e * k), "val_rte_rmse": 0.2, "val_rre_mean": 0.05 / (e * k),
                 "val_rre_rmse": 0.1, "lr": 1e-3, "ohem_fraction": 1.0, "w": "[0.1, 0.2]", "seconds": 1.0}
                for e in range(1, epochs + 1)]
        pd.DataFrame(rows).to_csv(folder / f"iter_{k}" / "metrics.csv", index=False)
    (folder / "run.json").write_text(json.dumps({
        "format": "kittiodom-deep-run/1", "train_config": {"preset": "tiny", "iterations": iterations,
                                                           "loss": "comp", "labels": "euler", "seed": 0},
        "model_config": {"name": "tiny"}, "sampling": {"name": "8k4k", "nonground": 8000, "ground": 4000},
    }))
    return folder


def test_training_curves_and_iteration_ablation(tmp_path, evaluated):
    run_dir = _training_run(tmp_path / "train_run")
    one = _deep_copy(evaluated / LABELS[0], tmp_path / "deep_k1", "deep", {"iterations": "1"}, str(run_dir))
    two = _deep_copy(evaluated / LABELS[1], tmp_path / "deep_k2", "deep", {"iterations": "2"}, str(run_dir))
    out, md = report(tmp_path, one, two)
    assert "## Training" in md and (out / "plots" / "training_1.png").is_file()
    header, body = md_table(md, "Training")
    assert header[:2] == ["iteration", "epochs"] and [r[:2] for r in body] == [["1", "4"], ["2", "4"]]
    assert close(num(body[1][3]), 0.1 / 8, 4)  # best validation RTE of iteration 2 (epoch 4)
    header, body = md_table(md, "Ablation")
    assert header[:2] == ["Estimator", "iterations"]
    assert [r[:2] for r in body] == [["deep (deep_k1)", "1"], ["deep (deep_k2)", "2"]]
    assert close(num(body[0][4]), metrics_of(evaluated, LABELS[0])["mean"]["rte_m"], 4)
    assert close(num(body[1][5]), metrics_of(evaluated, LABELS[1])["mean"]["rre_deg"], 4)
    assert (out / "plots" / "ablation_1.png").is_file() and (out / "tables" / "ablation_1.csv").is_file()
    for name in ("training_1", "ablation_1"):  # every table also as LaTeX
        tex = (out / "tables" / f"{name}.tex").read_text()
        assert r"\toprule" in tex and r"\bottomrule" in tex and "S[table-format=" in tex


def test_sampling_ablation_reads_the_training_runs(tmp_path, evaluated):
    runs = []
    for name, counts in (("8k4k", (8000, 4000)), ("4k2k", (4000, 2000))):
        d = _training_run(tmp_path / f"train_{name}", iterations=1)
        summary = json.loads((d / "run.json").read_text())
        summary["sampling"] = {"name": name, "nonground": counts[0], "ground": counts[1]}
        (d / "run.json").write_text(json.dumps(summary))
        runs.append(d)
    a = _deep_copy(evaluated / LABELS[0], tmp_path / "e8k4k", "deep", {}, str(runs[0]))
    b = _deep_copy(evaluated / LABELS[1], tmp_path / "e4k2k", "deep", {}, str(runs[1]))
    _, md = report(tmp_path, a, b)
    header, body = md_table(md, "Ablation")
    assert header[:2] == ["Estimator", "sampling"]  # the point counts vary with it: one setting
    assert sorted(r[1] for r in body) == ["4k2k", "8k4k"]


# --- bad input ---------------------------------------------------------------------------------


def _fails(argv: list[str], capsys, *fragments: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
    for f in fragments:
        assert f in err, err


def test_not_an_evaluate_output(tmp_path, capsys):
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("hello")
    out = tmp_path / "out"
    _fails(["report", str(junk), "--out", str(out)], capsys, str(junk), "not a `kittiodom evaluate` output")
    _fails(["report", str(tmp_path / "missing"), "--out", str(out)], capsys, "no such result folder")
    assert not out.exists()


def test_corrupt_metrics_names_file_and_line(tmp_path, evaluated, capsys):
    copy = tmp_path / "corrupt"
    shutil.copytree(evaluated, copy)
    (copy / LABELS[1] / "metrics.json").write_text('{\n  "sequences": {\n    "09": ,\n')
    _fails(["report", str(copy), "--out", str(tmp_path / "out")], capsys, f"{LABELS[1]}/metrics.json:3:", "JSON")
    assert not (tmp_path / "out").exists()


def test_different_sequences(tmp_path, evaluated, capsys):
    only09 = evaluate_examples(tmp_path / "only09", sequences=("09",), examples=("example_1",))
    _fails(["report", str(evaluated), str(only09), "--out", str(tmp_path / "out")], capsys, "different sequences")
    assert not (tmp_path / "out").exists()


def _other_ground_truth(run: dict) -> None:
    run["dataset"]["sequences"]["10"]["ground_truth_sha256"] = "0" * 64


@pytest.mark.parametrize(("edit", "fragments"), [
    (_other_ground_truth, ("sequence 10", "different ground truth")),
    (lambda run: run.update(frames="0:100"), ("different frame ranges",)),
    (lambda run: run.update(align="se3"), ("aligned differently",)),
    (lambda run: run.update(devkit="float32"), ("different devkit arithmetic", "--devkit")),
], ids=["ground-truth", "frames", "align", "devkit"])
def test_results_scored_differently_are_refused(tmp_path, evaluated, capsys, edit, fragments):
    """One folder's run record edited: another ground truth, frame range, alignment or drift arithmetic."""
    other = tmp_path / "other"
    shutil.copytree(evaluated / LABELS[0], other)
    run = json.loads((other / "run.json").read_text())
    edit(run)
    (other / "run.json").write_text(json.dumps(run))
    _fails(["report", str(evaluated), str(other), "--out", str(tmp_path / "out")], capsys, *fragments)
    assert not (tmp_path / "out").exists()


def test_own_literature_file_and_unknown_set(tmp_path, evaluated, capsys):
    mine = tmp_path / "mine.json"
    mine.write_text(json.dumps({"title": "my lab's numbers", "source": {"citation": "lab notes"},
                                "methods": [{"label": "LabNet", "source": "us", "values": {"09": [1.5, 0.5]}}]}))
    out = tmp_path / "own"
    assert main(["report", str(evaluated), "--out", str(out), "--literature", str(mine)]) == 0
    header, body = md_table((out / "report.md").read_text(), "Drift per sequence")
    assert header[-1] == "LabNet [quoted]" and [r[-1] for r in body] == ["1.50 / 0.50", "— / —", "— / —", "— / —"]
    _fails(["report", str(evaluated), "--out", str(tmp_path / "x"), "--literature", "nope"], capsys,
           "unknown literature set")
    mine.write_text('{"methods": [{"label": "x"}]}')
    _fails(["report", str(evaluated), "--out", str(tmp_path / "x"), "--literature", str(mine)], capsys,
           "malformed literature file")


def test_empty_set(tmp_path, capsys):
    from kittiodom.app.report import ReportRequest, build_report

    with pytest.raises(InputError, match="no result folders"):
        build_report(ReportRequest(inputs=[], out=str(tmp_path / "out")))
    with pytest.raises(SystemExit) as exc:
        main(["report", "--out", str(tmp_path / "out")])
    assert exc.value.code != 0
    assert not (tmp_path / "out").exists()


def test_refuses_to_replace_a_folder_that_is_not_a_report(tmp_path, evaluated, capsys):
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "thesis.tex").write_text("keep me")
    _fails(["report", str(evaluated), "--out", str(precious)], capsys, "not a kittiodom report")
    assert (precious / "thesis.tex").read_text() == "keep me"
    # an earlier report is replaced as a whole
    out, _ = report(tmp_path, evaluated, name="again")
    (out / "stale.txt").write_text("old")
    report(tmp_path, evaluated, name="again")
    assert not (out / "stale.txt").exists() and (out / "report.html").is_file()


def test_paths_are_written_as_given(tmp_path, evaluated, monkeypatch):
    """Inputs appear as the user typed them and a model folder as the estimator named it: a report
    written from relative paths holds no absolute path of the machine that wrote it."""
    monkeypatch.chdir(tmp_path)
    _training_run(tmp_path / "runs" / "train_run")
    _deep_copy(evaluated / LABELS[0], tmp_path / "results" / "deep", "deep", {}, "runs/train_run")
    assert main(["report", "results/deep", "--out", "reports/mine"]) == 0
    md = (tmp_path / "reports" / "mine" / "report.md").read_text()
    assert "Evaluation `results/deep`" in md and "### Training run runs/train_run" in md
    assert "Full record: `runs/train_run/run.json`" in md
    assert "`kittiodom report results/deep --out reports/mine --intervals" in md
    assert str(tmp_path) not in md and str(tmp_path.resolve()) not in md


def test_the_run_folder_reader_agrees_with_the_trainers():
    """The reader's layout is the trainers' (they write the names estimators/deep/runfolder.py defines)."""
    pytest.importorskip("torch")
    from kittiodom.estimators.deep import checkpoint, runfolder, train
    from kittiodom.estimators.deep.temporal import train as temporal

    assert train.METRIC_FIELDS == runfolder.METRIC_FIELDS
    assert (temporal.METRIC_FIELDS, temporal.SUMMARY) == (runfolder.TEMPORAL_METRIC_FIELDS, runfolder.TEMPORAL_SUMMARY)
    assert (checkpoint.RUN_FILE, checkpoint.RUN_FORMAT) == (runfolder.RUN_FILE, runfolder.RUN_FORMAT)
    assert checkpoint.iteration_dir("r", 3) == runfolder.iteration_dir("r", 3)
    from kittiodom.estimators.deep.estimator import DeepEstimator, DeepICPEstimator
    from kittiodom.estimators.deep.temporal.estimator import DeepTemporalEstimator

    assert (DeepEstimator.name, DeepICPEstimator.name) == runfolder.REGISTRATION_ESTIMATORS
    assert DeepTemporalEstimator.name == runfolder.TEMPORAL_ESTIMATOR
    assert {DeepEstimator.spec_param, DeepTemporalEstimator.spec_param} == {runfolder.CHECKPOINT_PARAM}


def test_user_text_cannot_inject_markdown(tmp_path, evaluated):
    """A title with line breaks, a link and HTML, and a result folder whose name holds a backtick, are
    shown as written: no extra heading, table row or link, and the code span of the folder holds."""
    folder = tmp_path / "we`ird [x](y)"
    shutil.copytree(evaluated, folder)
    title = "My run\n# injected heading\n| a | b |\n[click](http://example.com) <b>x</b>"
    out = tmp_path / "rep"
    assert main(["report", str(folder), "--out", str(out), "--title", title, "--intervals", "none"]) == 0
    md = (out / "report.md").read_text()
    first = md.splitlines()[0]
    assert first.startswith("# My run # injected heading")
    assert not any(line.startswith("# injected") for line in md.splitlines())
    assert "[click\\](http://example.com)" in md and "&lt;b&gt;" in md
    outside_code = re.sub(r"`` .*? ``|`[^`]*`", "", md)
    assert "](http://example.com)" not in outside_code.replace("\\](http://example.com)", "")
    assert "`` " + str(folder) in md or "`` " + folder.name in md  # the backtick stays inside the code span
    html_text = (out / "report.html").read_text()
    assert "<a " not in html_text and "<b>x</b>" not in html_text
