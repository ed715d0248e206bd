"""Agreement of kittiodom's drift with the official KITTI devkit binary, per trajectory.

Reads ``../shared/data/trajectories/official_devkit_figures.csv`` (what the binary printed) and
scores every trajectory listed there against the official ground truth, in float64 (default) and
float32 (``--devkit float32``) arithmetic; prints a Markdown table of the relative deviations and
the largest of each column. Usage: ``python scripts/devkit_agreement.py [SHARED_DATA_DIR]``.
"""

from __future__ import annotations

import csv
import sys
import time
from pathlib import Path

from kittiodom.eval.drift import segment_errors
from kittiodom.eval.metrics import evaluate_sequence
from kittiodom.kitti import read_poses


def main(argv: list[str]) -> int:
    data = Path(argv[0]) if argv else Path(__file__).resolve().parents[1].parent / "shared" / "data"
    figures = data / "trajectories" / "official_devkit_figures.csv"
    with open(figures) as f:
        rows = list(csv.DictReader(f))
    print("| trajectory | seq | binary t_rel % | binary r_rel °/100m | float64 Δt | float64 Δr | float32 Δt | float32 Δr |"
          " moved ends |")
    print("|---|---|---|---|---|---|---|---|---|")
    worst = [0.0] * 4
    seconds = {"float64": 0.0, "float32": 0.0}
    for row in rows:
        gt = read_poses(data / "kitti" / "poses" / f"{row['sequence']}.txt")
        est = read_poses(data / "trajectories" / row["trajectory"])
        devs = []
        moved = 0
        for mode in ("float64", "float32"):
            t0 = time.perf_counter()
            m = evaluate_sequence(gt, est, devkit=mode)
            seconds[mode] += time.perf_counter() - t0
            if m.values["segments"] != int(row["segments"]):
                print(f"{row['trajectory']}: {m.values['segments']} segments, the binary {row['segments']}")
                return 1
            devs += [abs(m.values["t_rel_pct"] / float(row["t_rel_pct"]) - 1),
                     abs(m.values["r_rel_deg_per_100m"] / float(row["r_rel_deg_per_100m"]) - 1)]
            if mode == "float32":
                s64 = segment_errors(gt.poses, est.poses)
                moved = int((m.segments.speed != s64.speed.astype("float32")).sum())
        worst = [max(a, b) for a, b in zip(worst, devs, strict=True)]
        print(f"| {row['trajectory']} | {row['sequence']} | {row['t_rel_pct']} | {row['r_rel_deg_per_100m']} | "
              + " | ".join(f"{d:.1e}" for d in devs) + f" | {moved} |")
    print(f"| **max over {len(rows)}** | | | | " + " | ".join(f"**{d:.1e}**" for d in worst) + " | |")
    print(f"\nscoring time float32 / float64: {seconds['float32'] / seconds['float64']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
