"""scripts/learning_curve.py: the test-error curve against training pairs seen, from evaluate folders."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = "sequence,t_rel_pct,r_rel_deg_per_100m,ate_m,rte_m,rte_rmse_m,rre_deg"


def _folder(path: Path, rows: dict[str, tuple[float, float]]) -> Path:
    path.mkdir(parents=True)
    lines = [COLUMNS] + [f"{seq},{t},5,100,0.2,0.3,{r}" for seq, (t, r) in rows.items()]
    t_mean = sum(t for t, _ in rows.values()) / len(rows)
    (path / "metrics.csv").write_text("\n".join(lines + [f"mean,{t_mean},5,100,0.2,0.3,0.4"]) + "\n")
    return path


def test_curve_joins_points_per_series_and_writes_csv_and_png(tmp_path):
    base = _folder(tmp_path / "cv", {"09": (60.0, 0.7), "10": (57.0, 0.6)})
    early = _folder(tmp_path / "e1", {"09": (50.0, 0.6), "10": (55.0, 0.65)})
    late = _folder(tmp_path / "e2", {"09": (20.0, 0.38), "10": (18.0, 0.40)})
    other = _folder(tmp_path / "b", {"09": (19.0, 0.35), "10": (14.0, 0.35)})
    out = tmp_path / "plots" / "curve"
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "learning_curve.py"), "--baseline", str(base),
                          "--point", f"28986={late}:it1 e2:stage 1", "--point", f"14493={early}:it1 e1:stage 1",
                          "--point", f"57972={other}:it1 e4:stage 2", "--out", str(out)],
                         capture_output=True, text=True, env={"MPLBACKEND": "Agg", "PATH": ""})
    assert run.returncode == 0, run.stderr
    curve = pd.read_csv(out.with_suffix(".csv"), dtype={"sequence": str})
    assert list(curve["pairs_seen"]) == [14493, 14493, 28986, 28986, 57972, 57972]  # sorted, mean row left out
    assert list(curve["series"]) == ["stage 1"] * 4 + ["stage 2"] * 2
    assert curve.loc[(curve.pairs_seen == 28986) & (curve.sequence == "10"), "t_rel_pct"].item() == 18.0
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_folder_without_metrics_is_one_line(tmp_path):
    base = _folder(tmp_path / "cv", {"09": (60.0, 0.7)})
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "learning_curve.py"), "--baseline", str(base),
                          "--point", f"10={tmp_path / 'missing'}", "--out", str(tmp_path / "c")],
                         capture_output=True, text=True)
    assert run.returncode != 0 and "no metrics.csv" in run.stderr and len(run.stderr.splitlines()) == 1
    assert not (tmp_path / "c.csv").exists()
