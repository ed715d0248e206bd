"""Test error of the deep model against the training pairs it has seen (issue #11's learning curve).

Each ``--point PAIRS=EVAL_DIR[:LABEL[:SERIES]]`` is one checkpoint's ``kittiodom evaluate`` output folder (the one of
a single estimator, holding ``metrics.csv``) and the number of training pairs seen (summed over
iterations, those of the weights it started from included) when that checkpoint was written; points
of one SERIES (a training schedule) are joined by a line. ``--baseline`` is constant velocity's folder: the
plot draws the bars of the issue (t_rel and RRE a third and a half of constant velocity's) per
sequence. Writes ``OUT.csv`` and ``OUT.png``.

    python scripts/learning_curve.py --baseline EVAL/baselines/constant-velocity \\
        --point 14493=EVAL/ablation/aug-e1 --point 28986=EVAL/deep-it1 ... --out reports/simkitti/learning_curve
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd


def read_metrics(folder: Path) -> pd.DataFrame:
    """Per-sequence rows of an estimator's ``metrics.csv`` (``sequence`` as a string)."""
    path = folder / "metrics.csv"
    if not path.is_file():
        raise SystemExit(f"learning_curve: {path}: no metrics.csv (not a kittiodom evaluate estimator folder)")
    frame = pd.read_csv(path, dtype={"sequence": str})
    return frame[frame["sequence"] != "mean"]


def parse_point(text: str) -> tuple[int, Path, str, str]:
    pairs, sep, rest = text.partition("=")
    if not sep or not pairs.isdigit():
        raise SystemExit(f"learning_curve: --point {text!r}: expected PAIRS=EVAL_DIR[:LABEL[:SERIES]]")
    folder, _, rest = rest.partition(":")
    label, _, series = rest.partition(":")
    return int(pairs), Path(folder), label or Path(folder).name, series or "deep"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--point", action="append", required=True, metavar="PAIRS=EVAL_DIR[:LABEL[:SERIES]]")
    parser.add_argument("--baseline", required=True, type=Path, metavar="EVAL_DIR",
                        help="constant velocity's estimator folder (the bars are drawn from it)")
    parser.add_argument("--out", required=True, type=Path, metavar="PREFIX", help="writes PREFIX.csv and PREFIX.png")
    args = parser.parse_args(argv)

    rows = []
    for pairs, folder, label, series in sorted(parse_point(p) for p in args.point):
        for _, r in read_metrics(folder).iterrows():
            rows.append({"series": series, "pairs_seen": pairs, "checkpoint": label, "sequence": r["sequence"],
                         "t_rel_pct": r["t_rel_pct"], "r_rel_deg_per_100m": r["r_rel_deg_per_100m"],
                         "rte_m": r["rte_m"], "rre_deg": r["rre_deg"]})
    curve = pd.DataFrame(rows)
    base = read_metrics(args.baseline).set_index("sequence")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".csv.tmp")
    curve.to_csv(tmp, index=False, float_format="%.6g")
    tmp.replace(args.out.with_suffix(".csv"))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    panels = (("t_rel_pct", "t_rel (%)", 3), ("rre_deg", "RRE mean (°)", 2))
    for ax, (column, title, factor) in zip(axes, panels, strict=True):
        for i, (seq, by_seq) in enumerate(curve.groupby("sequence")):
            colour = f"C{i}"
            for j, (series, part) in enumerate(by_seq.groupby("series", sort=False)):
                ax.plot(part["pairs_seen"], part[column], "os^v"[j % 4] + "-:"[j % 2], color=colour,
                        label=f"{series}, {seq}")
                if i == 0:
                    for x, y, name in zip(part["pairs_seen"], part[column], part["checkpoint"], strict=True):
                        ax.annotate(name, (x, y), textcoords="offset points", xytext=(3, 4), fontsize=6)
            if seq in base.index:
                ax.axhline(base.loc[seq, column] / factor, color=colour, ls="--", lw=1,
                           label=f"bar: constant velocity / {factor}, {seq}")
        ax.set_xlabel("training pairs seen (all iterations)")
        ax.set_ylabel(title)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Test error against training pairs seen")
    fig.tight_layout()
    tmp = args.out.with_suffix(".png.tmp")
    fig.savefig(tmp, dpi=110, format="png")
    tmp.replace(args.out.with_suffix(".png"))
    print(curve.to_string(index=False))
    print(f"wrote {args.out.with_suffix('.csv')} and {args.out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
