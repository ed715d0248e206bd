"""The two means over several sequences are labelled wherever both could be meant: the
per-sequence (unweighted) mean and the devkit's pooled mean over all segments."""

from __future__ import annotations

import json

import numpy as np
from conftest import KITTI, TRAJECTORIES

from kittiodom.app.cli import main


def test_table_and_report_label_both_means(tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["evaluate", "--estimator", f"file:{TRAJECTORIES / 'example_1'}", "--dataset", str(KITTI),
                 "--sequences", "09", "10", "--out", str(out), "--no-plots", "--quiet", "--devkit", "float32"]) == 0
    printed = capsys.readouterr().out.splitlines()
    doc = json.loads((out / "metrics.json").read_text())
    pooled = next(line.split() for line in printed if line.startswith("pooled "))
    mean = next(line.split() for line in printed if line.startswith("mean "))
    assert float(pooled[2]) == round(doc["pooled"]["t_rel_pct"], 3)
    assert float(mean[2]) == round(doc["mean"]["t_rel_pct"], 3)
    assert float(pooled[2]) != float(mean[2])  # 2.504 vs 2.450 here: 09 has more segments than 10
    assert any("mean: per-sequence mean" in line and "pooled: the devkit's mean over all segments" in line
               for line in printed)
    assert doc["pooled"]["segments"] == 958 + 464 and doc["pooled"]["devkit"] == "float32"
    seg = {s: doc["sequences"][s]["segments"] for s in ("09", "10")}
    weighted = sum(doc["sequences"][s]["t_rel_pct"] * seg[s] for s in seg) / sum(seg.values())
    np.testing.assert_allclose(doc["pooled"]["t_rel_pct"], weighted, rtol=1e-6)  # float32 sums

    rep = tmp_path / "report"
    assert main(["report", str(out), "--out", str(rep)]) == 0
    md = (rep / "report.md").read_text()
    assert "Row *mean (macro)* is the unweighted mean of each sequence's figure" in md and "KISS-ICP" in md
    assert "row *pooled (micro)* pools every item of every sequence" in md and "drift arithmetic float32" in md
    rows: dict[str, str] = {}
    for line in md.splitlines():  # the first table is the drift table
        if line.startswith("| "):
            rows.setdefault(line.split(" | ")[0].lstrip("| "), line)
    assert f"{doc['pooled']['t_rel_pct']:.2f} / {doc['pooled']['r_rel_deg_per_100m']:.2f}" in rows["pooled (micro)"]
    assert f"{doc['mean']['t_rel_pct']:.2f} / {doc['mean']['r_rel_deg_per_100m']:.2f}" in rows["mean (macro)"]
