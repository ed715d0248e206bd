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
    code,
    table_to_latex,
    to_html,
    to_markdown,
)
from kittiodom.app.report.figures import add_plot_sections
from kittiodom.app.report.groups import find_groups, group_frame
from kittiodom.app.report.literature import Literature, load_literature
from kittiodom.app.report.provenance import display_path, provenance_blocks
from kittiodom.app.report.runs import (
    MACRO_ROW,
    MICRO_ROW,
    EstimatorResult,
    load_results,
    mean_sequences,
    summary_rows,
    summary_value,
)
from kittiodom.app.report.statistics import (
    MAX_ALL_PAIRS,
    Scored,
    StatisticsSettings,
    comparison_pairs,
    figure_intervals,
    load_all,
    paired_comparisons,
)
from kittiodom.app.report.tables import (
    DAGGER_KEYS,
    QUOTED_SUFFIX,
    benchmark_table,
    drift_table,
    errors_table,
    fmt,
    frame_errors_table,
    interval_table,
    paired_table,
    runs_table,
)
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
    statistics: StatisticsSettings = field(default_factory=StatisticsSettings)
    groups: list[str] = field(default_factory=list)
    """``NAME=LABEL,LABEL,…`` groups of runs (default: results of different folders sharing a label)."""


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
        write_report(tmp, results, sequences, literature, request.title, header("kittiodom-report", request.command),
                     request.statistics, request.groups or None)
        mark_output_dir(tmp, OUTPUT_KIND)
    return out / "report.html"


def _csv(folder: Path, name: str, frame) -> str:
    path = folder / "tables" / name
    write_text(path, frame.to_csv(index=False, float_format="%.10g"))
    return f"tables/{name}"


def _tex(folder: Path, table: Table, caption: str) -> str:
    """``tables/NAME.tex`` of ``table`` (booktabs + siunitx)."""
    write_text(folder / "tables" / f"{table.name}.tex", table_to_latex(table, caption))
    return f"tables/{table.name}.tex"


def _files(csv: str, tex: str) -> Paragraph:
    return Paragraph(f"Table: {code(csv)}; LaTeX (booktabs, siunitx): {code(tex)}.")


def _summary_note(sequences: list[str]) -> str:
    if len(sequences) < 2:
        return ""
    over, title = mean_sequences(sequences)
    note = ""
    if title != MACRO_ROW:
        note += f" Row *{title}* is the unweighted mean of sequences {', '.join(over)} (the test sequences)."
    return note + (f" Row *{MACRO_ROW}* is the unweighted mean of each sequence's figure over all {len(sequences)} "
                   f"sequences (how e.g. KISS-ICP reports its 0.50 % on KITTI); row *{MICRO_ROW}* pools every item "
                   "of every sequence (for the drift the official devkit's overall figure, as on the leaderboard; "
                   "longer sequences weigh more).")


def _drift_section(doc, root, results, sequences, literature: Literature | None) -> None:
    table, frame, latex = drift_table(results, sequences, literature)
    csv = _csv(root, "drift.csv", frame)
    arithmetic = sorted({str((r.metrics.get("pooled") or {}).get("devkit", "float64")) for r in results})
    tex = _tex(root, latex, "KITTI drift: t_rel (%) and r_rel (deg/100 m) over segments of 100--800 m; best measured "
               "value in bold" + ("; columns marked [quoted] are quoted from the literature, not measured."
                                  if literature else "."))
    doc.add(Heading("Drift per sequence (KITTI devkit, segments of 100–800 m)"))
    notes = (
        "Cells are `t_rel (%) / r_rel (deg/100 m)`: the devkit's mean over all segments of a sequence "
        f"(drift arithmetic {' / '.join(arithmetic)}). The best measured value of each row is **bold**."
        + _summary_note(sequences)
    )
    no_gt = [s for s in sequences if not all(r.has_ground_truth(s) for r in results)]
    if no_gt:
        notes += f" Sequence{'s' if len(no_gt) > 1 else ''} {', '.join(no_gt)} ha{'ve' if len(no_gt) > 1 else 's'} " \
                 "no ground truth: trajectories only, no figures."
    doc.add(Paragraph(notes))
    doc.add(table)
    if literature:
        doc.add(Paragraph(
            f"Columns marked *{QUOTED_SUFFIX.strip()}* are **quoted, not measured**: {literature.title}. "
            f"Source: {literature.citation} {literature.note} They refer to the real KITTI sequences; "
            "beside results on other data (e.g. simulated drives) they are context only. Quoted figures have no "
            "pooled row (they are per-sequence means)."
        ))
        doc.add(Bullets([f"{m.label}: {m.source}" for m in literature.methods]))
    doc.add(_files(csv, tex))


def _settings_text(settings: StatisticsSettings) -> str:
    c = settings.bootstrap
    return (f"{c.level:.0%} intervals, {c.resamples} resamples, circular blocks of {c.block_frames} frames, "
            f"seed {c.seed}")


def _intervals_section(doc, root, results, sequences, scored: Scored, settings: StatisticsSettings,
                       colours) -> pd.DataFrame:
    frame = figure_intervals(scored, settings)
    table = interval_table(frame, results, sequences, settings.scheme)
    if table is None:
        return frame
    csv = _csv(root, "intervals.csv", frame)
    scheme = settings.scheme
    drift_how = ("the **trajectory bootstrap**: the estimate's per-frame error motions resampled in blocks, "
                 "replayed on the ground truth and the devkit segments and ATE recomputed; basic interval" if
                 scheme == "trajectory" else
                 "the **item bootstrap** of the scored segments (and ATE frames) in blocks of their start frame; "
                 "percentile interval, conditional on this run (narrower than the spread over repeated runs)")
    doc.add(Heading("Confidence intervals"))
    doc.add(Paragraph(
        f"Each figure with its {settings.bootstrap.level:.0%} interval, `estimate [low, high]` "
        f"({_settings_text(settings)}; each sequence resampled on its own). t_rel, r_rel and ATE: {drift_how}. "
        "RTE and RRE: the item bootstrap of the frame pairs in blocks of their frame (percentile interval)."
        + (" † the trajectory bootstrap does not apply (gaps, or frames missing from the estimate): item bootstrap."
           if scheme == "trajectory" and (frame["statistic"].isin(DAGGER_KEYS) & (frame["scheme"] == "item")).any()
           else "")
        + (" The trajectory bootstrap assumes errors that do not depend on where they occur: for loop-closing SLAM "
           "use `--intervals item` (docs/report.md)." if scheme == "trajectory" else "")
        + " The ATE of the pooled row is the RMSE over all frames."
    ))
    doc.add(table)
    rel = "plots/intervals.png"
    if plots.interval_plot(frame, colours, root / rel):
        doc.add(Image(rel, "figures with their intervals", "Each figure with its interval (error bars), per row "
                      "and estimator."))
    doc.add(_files(csv, _tex(root, table, f"Figures with {_settings_text(settings)}.")))
    return frame


def _paired_section(doc, root, results, sequences, scored: Scored, settings: StatisticsSettings) -> None:
    if len(results) < 2:
        return
    pairs = comparison_pairs(results, settings)
    frame = paired_comparisons(scored, pairs, settings)
    table = paired_table(frame, sequences)
    if table is None:
        return
    csv = _csv(root, "paired.csv", frame)
    where = sequences[0] if len(sequences) == 1 else f"{MICRO_ROW}, all {len(sequences)} sequences"
    chosen = (f"each method against {code(settings.baseline)}" if settings.baseline else
              "every pair of methods" if len(results) <= MAX_ALL_PAIRS else
              "each method against the one with the lowest pooled t_rel")
    doc.add(Heading("Paired comparisons"))
    doc.add(Paragraph(
        f"Method A minus method B on the same items ({chosen}; {where}): drift on the devkit segments both have "
        "(matched by start frame and length), RTE / RRE on the frame pairs both have. Negative: A has the lower "
        f"error. Interval: item bootstrap of the matched differences ({_settings_text(settings)}); p: two-sided "
        "block sign-flip test of \"no difference\" (smallest possible "
        f"{1 / (settings.bootstrap.resamples + 1):.1e}); p (Holm): adjusted over the comparisons of this table. "
        f"A difference **holds** when its interval excludes 0. The test is conditional on these runs: "
        "for run-to-run spread give several runs (below). Per-sequence rows are in the CSV."
    ))
    doc.add(table)
    doc.add(_files(csv, _tex(root, table, f"Paired differences A - B, {_settings_text(settings)}.")))


def _runs_section(doc, root, results, sequences, scored: Scored, group_specs: list[str] | None,
                  level: float) -> None:
    groups = find_groups(results, group_specs)
    if not groups:
        return
    frame = group_frame(groups, summary_rows(sequences), level, scored)
    table = runs_table(frame, sequences)
    if table is None:
        return
    csv = _csv(root, "runs.csv", frame)
    doc.add(Heading("Several runs"))
    doc.add(Paragraph(
        "Runs of one method (" + "; ".join(f"*{g.name}*: " + ", ".join(f"{code(r.label)}" for r in g.members)
                                           for g in groups)
        + f"), summarised over the runs: `mean ± std [interval]`, std with ddof 1, the {level:.0%} Student-t "
        "interval of the mean over runs (the spread from run to run: training seeds, FPS draws). Each run's own "
        "figures are in the tables above."
    ))
    doc.add(table)
    doc.add(_files(csv, _tex(root, table, f"Several runs: mean, standard deviation and {level:.0%} interval of the "
                                          "mean over runs.")))


def _errors_section(doc, root, results, sequences, scored: Scored) -> None:
    align = results[0].align
    table, frame = errors_table(results, sequences, scored)
    csv = _csv(root, "ate.csv", frame)
    doc.add(Heading("Absolute trajectory error"))
    doc.add(Paragraph(
        f"ATE: distances between the estimated and ground-truth positions after alignment {code(align)} (RMSE, mean, "
        "median, population std, max, m); rotational ATE: the angle of `G_i⁻¹ Ĝ_i` (RMSE and max, degrees). "
        "Best per row group in **bold**." + _summary_note(sequences).replace(
            "for the drift the official devkit's overall figure, as on the leaderboard; longer sequences weigh more",
            "all frames; the median cannot be pooled from the sequences' figures")
    ))
    doc.add(table)
    doc.add(_files(csv, _tex(root, table, f"ATE after alignment {align}.")))
    table, frame = frame_errors_table(results, sequences, scored)
    csv = _csv(root, "errors.csv", frame)
    doc.add(Heading("Frame-to-frame errors"))
    doc.add(Paragraph(
        "RTE / RRE: the translation (m) and rotation (degrees) error of each frame-to-frame motion: mean, RMSE, "
        "median, population std, max. Best per row group in **bold**." + _summary_note(sequences).replace(
            "for the drift the official devkit's overall figure, as on the leaderboard; longer sequences weigh more",
            "all frame pairs")
    ))
    doc.add(table)
    doc.add(_files(csv, _tex(root, table, "Frame-to-frame errors RTE (m) and RRE (deg).")))
    table, frame = benchmark_table(results, sequences)
    csv = _csv(root, "benchmark.csv", frame)
    doc.add(Heading("Benchmark: what ran, how well, how fast"))
    doc.add(Paragraph(
        "One row per estimator: the method, the packages whose code computed the estimates and their versions as "
        "recorded when `kittiodom evaluate` ran, the `--param` settings given (the rest are the defaults; the whole "
        "configuration is under Provenance), the drift and frame-to-frame errors (mean over the sequences) and the "
        "wall-clock time per frame on the machine that ran `evaluate` (trajectories read from files have none). "
        "The CSV adds frames/s, the devkit pooled t_rel and the failed frames."))
    doc.add(table)
    doc.add(_files(csv, _tex(root, table, "Benchmark: method, package versions, parameters, mean drift and errors, "
                                          "runtime per frame.")))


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
        table = Table(header=["iteration", "epochs", "final training loss", "best val RTE (m)", "best val RRE (°)"],
                      rows=rows, caption=f"Training run {code(name)}.", name=f"training_{i}")
        _tex(root, table, f"Training run {name}: final loss and best validation errors per iteration.")
        blocks.append(table)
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
        doc.add(Paragraph(f"{code(ab.name)} variants differing in {', '.join(f'{code(k)}' for k in ab.headers)}; figures: "
                          f"{title}."))
        table = Table(header=header, rows=rows, align=["l"] * (1 + len(ab.keys)) + ["r"] * 4, name=f"ablation_{i}")
        doc.add(table)
        _csv(root, f"ablation_{i}.csv", pd.DataFrame.from_records(records))
        _tex(root, table, f"Ablation of {ab.name} over {', '.join(ab.headers)} ({title}).")
        rel = f"plots/ablation_{i}.png"
        variants = [(r.label, ab.value(v)) for r, v in ab.variants]
        if plots.ablation_plot(variants, values, ab.setting, colours, root / rel):
            doc.add(Image(rel, f"ablation over {ab.setting}", f"RTE and RRE per {code(ab.setting)} ({title})."))


def _temporal_section(doc, root, results, sequences, runs) -> None:
    table = temporal_table(results, runs, sequences)
    if table is None:
        return
    header, rows, records = table
    digits = (2, 2, 4, 4, 1)
    shown = [row[:3] + [fmt(v, d) for v, d in zip(row[3:], digits, strict=True)] for row in rows]
    table = Table(header=header, rows=shown, align=["l", "l", "l"] + ["r"] * 5, name="temporal")
    doc.add(Heading("Temporal model"),
            Paragraph("The paper's temporal ablation (Section 4.3): the temporal model over each feature level of "
                      "the frozen registration network (iteration 1), beside the registration network after each "
                      "iteration."),
            table)
    _csv(root, "temporal.csv", pd.DataFrame.from_records(records))
    _tex(root, table, "The temporal model beside the registration network.")


def write_report(
    root: Path,
    results: list[EstimatorResult],
    sequences: list[str],
    literature: Literature | None,
    title: str | None,
    provenance: dict,
    settings: StatisticsSettings | None = None,
    groups: list[str] | None = None,
) -> None:
    """Write report.md, report.html, plots/ and tables/ into ``root``; ``provenance`` is the report's
    header (:func:`kittiodom.provenance.header`)."""
    created = provenance["created"]
    settings = settings or StatisticsSettings()
    colours = plots.line_styles([r.label for r in results])
    doc = Document(title or "Odometry report")
    doc.add(Paragraph(
        f"{len(results)} estimator{'s' if len(results) != 1 else ''} "
        f"({', '.join(f'{code(r.label)}' for r in results)}) on sequence{'s' if len(sequences) != 1 else ''} "
        f"{', '.join(sequences)}; written {created}."
    ))
    simulated = []
    for s in sequences:
        sim = results[0].simulation(s)
        if sim:
            frames = sim.get("frames") or ["?", "?"]
            drive = (f"along {code(display_path(sim['trajectory']))}" if sim.get("trajectory")
                     else "of the built-in procedural drive")
            simulated.append(f"{s} (seed {sim.get('seed')}, frames {frames[0]}:{frames[1]} {drive})")
    if simulated:
        doc.add(Paragraph("Simulated by `kittiodom simulate`, not recorded: sequence " + "; ".join(simulated)
                          + ". Figures on simulated drives do not compare with KITTI results."))
    scored = load_all(results, sequences, settings)
    _drift_section(doc, root, results, sequences, literature)
    if settings.scheme != "none":
        _intervals_section(doc, root, results, sequences, scored, settings, colours)
        _paired_section(doc, root, results, sequences, scored, settings)
    _runs_section(doc, root, results, sequences, scored, groups, settings.bootstrap.level)
    _errors_section(doc, root, results, sequences, scored)
    add_plot_sections(doc, root, results, sequences, colours)
    runs = find_training_runs(results)
    _training_section(doc, root, runs)
    _ablation_section(doc, root, results, sequences, runs, colours)
    _temporal_section(doc, root, results, sequences, runs)
    doc.add(*provenance_blocks(results, sequences, runs, provenance))
    write_text(root / "report.md", to_markdown(doc))
    write_text(root / "report.html", to_html(doc, root))
    hexes = {label: matplotlib.colors.to_hex(c["color"]) for label, c in colours.items()}
    write_text(root / "tables" / "colours.json", json.dumps(hexes, indent=1) + "\n")


__all__ = ["ReportRequest", "build_report", "write_report", "Table"]
