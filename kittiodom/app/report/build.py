"""Assemble a report from ``kittiodom evaluate`` outputs: tables, plots, Markdown and HTML.

Layout of the report folder::

    report.md              GitHub-flavoured Markdown (images as relative links)
    report.html            the same, self-contained (images embedded, no network)
    plots/*.png            every figure
    tables/*.csv           every table, full precision
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib.colors
import pandas as pd

from kittiodom.app.report import plots
from kittiodom.app.report.ablation import find_ablations
from kittiodom.app.report.document import (
    Bullets,
    Document,
    Heading,
    Image,
    Paragraph,
    Table,
    table_to_latex,
    to_html,
    to_markdown,
)
from kittiodom.app.report.figures import add_plot_sections
from kittiodom.app.report.literature import Literature, load_literature
from kittiodom.app.report.provenance import display_path, provenance_blocks
from kittiodom.app.report.runs import EstimatorResult, load_results, mean_sequences, summary_value
from kittiodom.app.report.tables import QUOTED_SUFFIX, drift_table, errors_table, fmt, pooled_row, runtime_table
from kittiodom.app.report.temporal import temporal_table
from kittiodom.app.report.training import find_training_runs
from kittiodom.atomic import atomic_dir, claim_output_dir, mark_output_dir, output_lock, write_text
from kittiodom.errors import InputError
from kittiodom.estimators.deep.runfolder import RunFolder
from kittiodom.provenance import header

OUTPUT_KIND = "report"
"""The ``kind`` of a report folder (:func:`kittiodom.atomic.claim_output_dir`)."""


@dataclass
class ReportRequest:
    inputs: list[str]
    out: str
    title: str | None = None
    literature: str | None = None
    command: list[str] = field(default_factory=list)


def _check_out(out: Path, inputs: list[str]) -> None:
    """Refuse to replace a folder that is not an earlier report (or one that holds the inputs)."""
    claim_output_dir(out, OUTPUT_KIND, inputs=inputs)


def build_report(request: ReportRequest) -> Path:
    """Write the report (see :func:`_build_report`), one run at a time per ``--out``."""
    with output_lock(Path(request.out), "--out"):
        return _build_report(request)


def _build_report(request: ReportRequest) -> Path:
    """Write the report folder (atomically: complete or not at all); returns its ``report.html``."""
    results, sequences = load_results(request.inputs)
    aligns = {r.align for r in results}
    if len(aligns) > 1:
        raise InputError(f"results were aligned differently ({', '.join(sorted(aligns))}); "
                         "ATE figures would not compare — evaluate them with the same --align")
    modes = {r.devkit for r in results}
    if len(modes) > 1:
        raise InputError(f"results were scored with different devkit arithmetic ({', '.join(sorted(modes))}); "
                         "their drift would not compare to the last digit — evaluate them with the same --devkit")
    literature = load_literature(request.literature) if request.literature else None
    out = Path(request.out)
    _check_out(out, request.inputs)
    with atomic_dir(out, remove_stale=True) as tmp:  # under the output lock
        write_report(tmp, results, sequences, literature, request.title, header("kittiodom-report", request.command))
        mark_output_dir(tmp, OUTPUT_KIND)
    return out / "report.html"


def _csv(folder: Path, name: str, frame) -> str:
    path = folder / "tables" / name
    write_text(path, frame.to_csv(index=False, float_format="%.10g"))
    return f"tables/{name}"


def _drift_section(doc, root, results, sequences, literature: Literature | None) -> None:
    table, frame = drift_table(results, sequences, literature)
    csv = _csv(root, "drift.csv", frame)
    write_text(root / "tables" / "drift.tex", table_to_latex(
        table, "KITTI drift t_rel (%) / r_rel (deg/100 m) over segments of 100--800 m; best measured value in bold"
        + ("; columns marked [quoted] are quoted from the literature, not measured." if literature else ".")))
    doc.add(Heading("Drift per sequence (KITTI devkit, segments of 100–800 m)"))
    over, title = mean_sequences(sequences)
    notes = (
        "Cells are `t_rel (%) / r_rel (deg/100 m)`: the devkit's mean over all segments of a sequence. "
        "The best measured value of each row is **bold**."
    )
    if len(sequences) > 1:
        notes += (f" Row *{title}* is the **per-sequence mean**: the unweighted mean of the rows of sequences "
                  f"{', '.join(over)} (how e.g. KISS-ICP reports its 0.50 % on KITTI), not the devkit's pooled mean "
                  "below.")
    no_gt = [s for s in sequences if not all(r.has_ground_truth(s) for r in results)]
    if no_gt:
        notes += f" Sequence{'s' if len(no_gt) > 1 else ''} {', '.join(no_gt)} ha{'ve' if len(no_gt) > 1 else 's'} " \
                 "no ground truth: trajectories only, no figures."
    doc.add(Paragraph(notes))
    doc.add(table)
    if len(sequences) > 1:
        cells = pooled_row(results)
        arithmetic = sorted({str((r.metrics.get("pooled") or {}).get("devkit", "float64")) for r in results})
        doc.add(Paragraph("**Devkit pooled mean** over every segment of every sequence of the run (the official "
                          "devkit's overall figure, as on the leaderboard; longer sequences weigh more), "
                          f"`t_rel / r_rel`, drift arithmetic {' / '.join(arithmetic)}: "
                          + "; ".join(f"{r.label} {c}" for r, c in zip(results, cells, strict=True)) + "."))
    if literature:
        doc.add(Paragraph(
            f"Columns marked *{QUOTED_SUFFIX.strip()}* are **quoted, not measured**: {literature.title}. "
            f"Source: {literature.citation} {literature.note} They refer to the real KITTI sequences; "
            "beside results on other data (e.g. simulated drives) they are context only."
        ))
        doc.add(Bullets([f"{m.label}: {m.source}" for m in literature.methods]))
    doc.add(Paragraph(f"Table: `{csv}`; LaTeX (booktabs): `tables/drift.tex`."))


def _errors_section(doc, root, results, sequences) -> None:
    table, frame = errors_table(results, sequences)
    csv = _csv(root, "errors.csv", frame)
    doc.add(Heading("Absolute and frame-to-frame errors"))
    align = results[0].align
    doc.add(Paragraph(
        f"ATE: RMSE of positions after alignment `{align}`. RTE / RRE: error of each frame-to-frame motion "
        "(translation in m, rotation in degrees), mean and RMSE. Best per row group in **bold**."
    ))
    doc.add(table)
    doc.add(Paragraph(f"Table: `{csv}`."))
    timed = runtime_table(results, sequences)
    if timed:
        table, frame = timed
        csv = _csv(root, "runtime.csv", frame)
        doc.add(Heading("Runtime"))
        doc.add(Paragraph("Wall-clock time per frame of the estimator (mean over sequences; trajectories read "
                          "from files have none). Measured on the machine that ran `kittiodom evaluate`."))
        doc.add(table)
        doc.add(Paragraph(f"Table: `{csv}`."))


def _training_section(doc, root, runs: list[RunFolder]) -> None:
    blocks = []
    for i, run in enumerate(runs, start=1):
        rel = f"plots/training_{i}.png"
        name = run.folder.name
        if plots.training_plot(run.curves, f"Training run {name} (used by {', '.join(run.used_by)})", root / rel):
            blocks.append(Image(rel, f"training curves of {name}",
                                "Training loss and validation RTE / RRE per epoch, one line per hierarchical "
                                "iteration."))
        rows = []
        for k, df in sorted(run.curves.items()):
            last = df.iloc[-1]
            best_rte = df["val_rte_m"].min() if df["val_rte_m"].notna().any() else None
            best_rre = df["val_rre_deg"].min() if df["val_rre_deg"].notna().any() else None
            rows.append([str(k), str(int(last["epoch"])), fmt(float(last["train_loss"]), 4),
                         fmt(best_rte, 4), fmt(best_rre, 4)])
            csv_frame = df.assign(iteration=k)
            _csv(root, f"training_{i}_iter_{k}.csv", csv_frame)
        blocks.append(Table(header=["iteration", "epochs", "final training loss", "best val RTE (m)",
                                    "best val RRE (°)"], rows=rows, caption=f"Training run `{name}`."))
    if blocks:
        doc.add(Heading("Training"), *blocks)


def _ablation_section(doc, root, results, sequences, runs, colours) -> None:
    ablations = find_ablations(results, runs)
    if not ablations:
        return
    over, title = mean_sequences(sequences) if len(sequences) > 1 else (sequences, sequences[0])
    doc.add(Heading("Ablation"))
    for i, ab in enumerate(ablations, start=1):
        rows, values, records = [], {}, []
        keys = ("t_rel_pct", "r_rel_deg_per_100m", "rte_m", "rre_deg")
        for r, variant in ab.variants:
            v = {k: summary_value(r, k, over) if len(over) > 1 else r.value(over[0], k) for k in keys}
            values[r.label] = v
            rows.append([r.label] + [variant[k] for k in ab.keys]
                        + [fmt(v["t_rel_pct"], 2), fmt(v["r_rel_deg_per_100m"], 2), fmt(v["rte_m"], 4),
                           fmt(v["rre_deg"], 4)])
            records.append({"estimator": r.label, **dict(zip(ab.headers, variant.values(), strict=True)), **v})
        header = ["Estimator"] + ab.headers + ["t_rel (%)", "r_rel (deg/100 m)", "RTE mean (m)", "RRE mean (°)"]
        doc.add(Paragraph(f"`{ab.name}` variants differing in {', '.join(f'`{k}`' for k in ab.headers)}; figures: "
                          f"{title}."))
        doc.add(Table(header=header, rows=rows, align=["l"] * (1 + len(ab.keys)) + ["r"] * 4))
        _csv(root, f"ablation_{i}.csv", pd.DataFrame.from_records(records))
        rel = f"plots/ablation_{i}.png"
        variants = [(r.label, ab.value(v)) for r, v in ab.variants]
        if plots.ablation_plot(variants, values, ab.setting, colours, root / rel):
            doc.add(Image(rel, f"ablation over {ab.setting}", f"RTE and RRE per `{ab.setting}` ({title})."))


def _temporal_section(doc, root, results, sequences, runs) -> None:
    table = temporal_table(results, runs, sequences)
    if table is None:
        return
    header, rows, records = table
    digits = (2, 2, 4, 4, 1)
    shown = [row[:3] + [fmt(v, d) for v, d in zip(row[3:], digits, strict=True)] for row in rows]
    doc.add(Heading("Temporal model"),
            Paragraph("The paper's temporal ablation (Section 4.3): the temporal model over each feature level of "
                      "the frozen registration network (iteration 1), beside the registration network after each "
                      "iteration."),
            Table(header=header, rows=shown, align=["l", "l", "l"] + ["r"] * 5))
    _csv(root, "temporal.csv", pd.DataFrame.from_records(records))


def write_report(
    root: Path,
    results: list[EstimatorResult],
    sequences: list[str],
    literature: Literature | None,
    title: str | None,
    provenance: dict,
) -> None:
    """Write report.md, report.html, plots/ and tables/ into ``root``; ``provenance`` is the report's
    header (:func:`kittiodom.provenance.header`)."""
    created = provenance["created"]
    colours = plots.colour_map([r.label for r in results])
    doc = Document(title or "Odometry report")
    doc.add(Paragraph(
        f"{len(results)} estimator{'s' if len(results) != 1 else ''} "
        f"({', '.join(f'`{r.label}`' for r in results)}) on sequence{'s' if len(sequences) != 1 else ''} "
        f"{', '.join(sequences)}; written {created}."
    ))
    simulated = []
    for s in sequences:
        sim = results[0].simulation(s)
        if sim:
            frames = sim.get("frames") or ["?", "?"]
            drive = f"along `{display_path(sim['trajectory'])}`" if sim.get("trajectory") else "of the built-in procedural drive"
            simulated.append(f"{s} (seed {sim.get('seed')}, frames {frames[0]}:{frames[1]} {drive})")
    if simulated:
        doc.add(Paragraph("Simulated by `kittiodom simulate`, not recorded: sequence " + "; ".join(simulated)
                          + ". Figures on simulated drives do not compare with KITTI results."))
    _drift_section(doc, root, results, sequences, literature)
    _errors_section(doc, root, results, sequences)
    add_plot_sections(doc, root, results, sequences, colours)
    runs = find_training_runs(results)
    _training_section(doc, root, runs)
    _ablation_section(doc, root, results, sequences, runs, colours)
    _temporal_section(doc, root, results, sequences, runs)
    doc.add(*provenance_blocks(results, sequences, runs, provenance))
    write_text(root / "report.md", to_markdown(doc))
    write_text(root / "report.html", to_html(doc, root))
    hexes = {label: matplotlib.colors.to_hex(c) for label, c in colours.items()}
    write_text(root / "tables" / "colours.json", json.dumps(hexes, indent=1) + "\n")


__all__ = ["ReportRequest", "build_report", "write_report", "Table"]
