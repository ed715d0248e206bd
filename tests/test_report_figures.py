"""The report's figures as a paper needs them: PNG + PDF + SVG of each, the same bytes on rerun,
one distinct colour-blind-safe look per estimator (ground truth black, no grey), legends outside
the axes, drift axes from 0, and the new plots equal to what they show, computed here on their
own: the pooled drift curves (the devkit's bins of all segments), the error along the path
(``|p_est − p_gt|``), the box plots and the interval plot.

Inputs are real ``kittiodom evaluate`` outputs (the example trajectories of 09 and 10 against the
real ground truth), and one crafted drive whose position error is known.
"""

from __future__ import annotations

import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import matplotlib.colors
import numpy as np
import pandas as pd
import pytest
from test_report import DATA, evaluate_examples

from kittiodom.app.cli import main
from kittiodom.app.report import figures, plots
from kittiodom.app.report.runs import load_results
from kittiodom.eval import style
from kittiodom.eval.drift import LENGTHS, SPEEDS, Segments

PER_SEQUENCE = [stem for _, stem, _, _ in figures.SECTIONS]
SUMMARY = [stem for _, stem, _, _ in figures.SUMMARY_SECTIONS]


@pytest.fixture(autouse=True)
def _quiet(monkeypatch):
    monkeypatch.setenv("KITTIODOM_NO_PROGRESS", "1")


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory) -> Path:
    return evaluate_examples(tmp_path_factory.mktemp("eval") / "both")


@pytest.fixture(scope="module")
def reported(evaluated, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report") / "report"
    assert main(["report", str(evaluated), "--out", str(out)]) == 0
    return out


@pytest.fixture
def drawn(monkeypatch):
    """Figures the plot functions save, by file name (and still written)."""
    figs, save = {}, style.save_figure

    def keep(fig, path, formats=("png",)):
        figs[Path(path).name] = fig
        return save(fig, path, formats)

    monkeypatch.setattr(style, "save_figure", keep)
    return figs


def test_every_figure_is_png_pdf_and_svg(reported):
    plots_dir = reported / "plots"
    pngs = sorted(plots_dir.glob("*.png"))
    names = {p.stem for p in pngs}
    assert {f"{s}_{stem}" for s in ("09", "10") for stem in PER_SEQUENCE} | set(SUMMARY) <= names
    md = (reported / "report.md").read_text()
    html = (reported / "report.html").read_text()
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        pdf, svg = png.with_suffix(".pdf").read_bytes(), png.with_suffix(".svg")
        assert pdf.startswith(b"%PDF-") and pdf.rstrip().endswith(b"%%EOF"), png.name
        root = ET.parse(svg).getroot()
        assert root.tag == "{http://www.w3.org/2000/svg}svg", png.name
        assert f"(plots/{png.name})" in md  # the document shows the PNG
    assert {p.suffix for p in plots_dir.iterdir()} == {".png", ".pdf", ".svg"}
    assert "data:image/png;base64," in html and "application/pdf" not in html and "image/svg" not in html
    assert not list(plots_dir.glob(".*"))  # no staging file left


def test_vector_files_are_the_same_bytes_on_rerun(evaluated, tmp_path):
    results, sequences = load_results([evaluated])
    colours = plots.line_styles([r.label for r in results])
    for run in ("a", "b"):
        for _, stem, fn, _ in figures.SUMMARY_SECTIONS:
            assert fn(results, sequences, colours, tmp_path / run / f"{stem}.png")
        for _, stem, fn, _ in figures.SECTIONS:
            assert fn(results, "09", colours, tmp_path / run / f"09_{stem}.png")
    files = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert len(files) == 3 * (len(SUMMARY) + len(PER_SEQUENCE))
    for name in files:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    svg = (tmp_path / "a" / "09_drift.svg").read_text()
    assert "<dc:date>" not in svg and "CreationDate" not in (tmp_path / "a" / "09_drift.pdf").read_text("latin-1")


def test_twelve_estimators_look_distinct_none_grey_ground_truth_black():
    labels = [f"method-{i:02d}" for i in range(12)]
    looks = style.line_styles(labels)
    pairs = {(v["color"], v["linestyle"]) for v in looks.values()}
    assert len(pairs) == 12
    for look in looks.values():
        r, g, b = matplotlib.colors.to_rgb(look["color"])
        assert not (r == g == b), look  # no grey, no black, no white
    assert matplotlib.colors.to_rgb(style.GT_COLOUR) == (0.0, 0.0, 0.0)
    assert len({v["color"] for v in looks.values()}) == len(style.PALETTE)  # every colour used before a dash
    assert style.line_styles(labels[::-1]) == looks  # the set decides, not the order
    assert style.colour_map(labels) == {k: v["color"] for k, v in looks.items()}
    two = style.colour_map(["a", "b"])
    assert len(set(two.values())) == 2


def _legends(fig) -> list:
    return list(fig.legends) + [leg for ax in fig.axes if (leg := ax.get_legend()) is not None]


def test_legends_are_outside_every_axes(evaluated, drawn, tmp_path):
    results, sequences = load_results([evaluated])
    colours = plots.line_styles([r.label for r in results])
    for _, stem, fn, _ in figures.SUMMARY_SECTIONS:
        assert fn(results, sequences, colours, tmp_path / f"{stem}.png")
    for _, stem, fn, _ in figures.SECTIONS:
        assert fn(results, "10", colours, tmp_path / f"10_{stem}.png")
    assert set(drawn) == {f"{stem}.png" for stem in SUMMARY} | {f"10_{stem}.png" for stem in PER_SEQUENCE}
    for name, fig in drawn.items():
        fig.canvas.draw()
        legends = _legends(fig)
        if name != "10_error_map.png":  # one panel per estimator, titled: no legend
            assert legends, name
            texts = {t.get_text() for leg in legends for t in leg.get_texts()}
            assert {r.label for r in results} <= texts, name
        for leg in legends:
            box = leg.get_window_extent()
            for ax in fig.axes:
                assert not box.overlaps(ax.get_window_extent()), (name, ax.get_title())


def test_drift_axes_start_at_zero(evaluated, drawn, tmp_path):
    results, sequences = load_results([evaluated])
    one = [r for r in results if r.label == "file-example_1"]  # metric scale: a linear axis
    colours = plots.line_styles([r.label for r in one])
    assert plots.drift_plot(one, "09", colours, tmp_path / "09_drift.png")
    assert plots.pooled_drift_plot(one, sequences, colours, tmp_path / "drift_pooled.png")
    for name in ("09_drift.png", "drift_pooled.png"):
        axes = drawn[name].axes
        assert len(axes) == 4
        for ax in axes:
            assert ax.get_yscale() == "linear" and ax.get_ylim()[0] == 0.0, (name, ax.get_ylabel())
            assert ax.lines and max(np.max(line.get_ydata()) for line in ax.lines) < ax.get_ylim()[1]


def _devkit_bins(values: np.ndarray, t_pct: np.ndarray, r_deg: np.ndarray, centres, half: float):
    """The devkit's bins, written out: mean of the segments within ±half of each centre, ≥ 3 of them."""
    out = []
    for c in centres:
        m = np.abs(values - c) < half
        if m.sum() >= 3:
            out.append((c, t_pct[m].mean(), r_deg[m].mean(), int(m.sum())))
    return np.array(out)


def test_pooled_drift_is_the_devkit_binning_of_all_segments(evaluated, drawn, tmp_path):
    results, sequences = load_results([evaluated])
    colours = plots.line_styles([r.label for r in results])
    assert plots.pooled_drift_plot(results, sequences, colours, tmp_path / "drift_pooled.png")
    axes = drawn["drift_pooled.png"].axes
    for r in results:
        segs = pd.concat([pd.read_csv(r.folder / f"{s}_drift.csv") for s in sequences])
        by_length = _devkit_bins(segs.length_m.to_numpy(), segs.t_err_pct.to_numpy(),
                                 segs.r_err_deg_per_100m.to_numpy(), LENGTHS, 1.0)
        by_speed = _devkit_bins(segs.speed_mps.to_numpy(), segs.t_err_pct.to_numpy(),
                                segs.r_err_deg_per_100m.to_numpy(), SPEEDS, 2.0)
        # the devkit's own binning of the concatenated segments says the same
        devkit = Segments(segs.first_frame.to_numpy(), segs.length_m.to_numpy(), segs.speed_mps.to_numpy(),
                          segs.t_err_pct.to_numpy() / 100, np.radians(segs.r_err_deg_per_100m.to_numpy() / 100))
        assert np.allclose(np.array(devkit.by_length()), by_length, rtol=1e-12)
        # every segment of both sequences counted: the per-sequence counts add up
        per_sequence = sum(pd.read_csv(r.folder / f"{s}_drift_length.csv").segments.sum() for s in sequences)
        assert by_length[:, 3].sum() == per_sequence == len(segs)
        for ax, curve, col, x_scale in ((axes[0], by_length, 1, 1.0), (axes[1], by_length, 2, 1.0),
                                         (axes[2], by_speed, 1, style.MPS_TO_KMH), (axes[3], by_speed, 2, style.MPS_TO_KMH)):
            (line,) = [ln for ln in ax.lines if ln.get_label() == r.label]
            assert np.allclose(line.get_xdata(), curve[:, 0] * x_scale, rtol=1e-12)
            assert np.allclose(line.get_ydata(), curve[:, col], rtol=1e-12)
    assert not plots.pooled_drift_plot(results, sequences[:1], colours, tmp_path / "one.png")  # one sequence: no pool


def _crafted(tmp_path: Path, n: int = 60) -> Path:
    """A 60-frame drive (a bend, 1 m a frame) and an estimate off it by a known, growing offset;
    evaluated without alignment. Returns the evaluate OUT_DIR."""
    root = tmp_path / "kitti"
    (root / "sequences" / "00").mkdir(parents=True)
    (root / "poses").mkdir()
    shutil.copy(DATA / "kitti" / "sequences" / "09" / "calib.txt", root / "sequences" / "00" / "calib.txt")
    yaw = np.linspace(0.0, 1.2, n)
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 0, 0], gt[:, 0, 2], gt[:, 2, 0], gt[:, 2, 2] = np.cos(yaw), np.sin(yaw), -np.sin(yaw), np.cos(yaw)
    gt[:, 0, 3] = np.r_[0.0, np.cumsum(np.sin(yaw[:-1]))]  # from the origin
    gt[:, 2, 3] = np.r_[0.0, np.cumsum(np.cos(yaw[:-1]))]
    gt[:, 1, 3] = -0.02 * np.arange(n)  # climbing
    est = gt.copy()
    est[:, 0, 3] += 0.05 * np.arange(n)  # sideways, 0 at frame 0
    est[:, 1, 3] += 0.001 * np.arange(n) ** 2
    np.savetxt(root / "poses" / "00.txt", gt[:, :3].reshape(n, 12), fmt="%.12e")
    (tmp_path / "traj").mkdir()
    np.savetxt(tmp_path / "traj" / "00.txt", est[:, :3].reshape(n, 12), fmt="%.12e")
    out = tmp_path / "eval"
    assert main(["evaluate", "--estimator", f"file:{tmp_path / 'traj'}", "--dataset", str(root), "--sequences", "00",
                 "--align", "none", "--out", str(out), "--quiet", "--no-plots"]) == 0
    offsets = np.stack([0.05 * np.arange(n), 0.001 * np.arange(n) ** 2], axis=1)
    np.save(tmp_path / "errors.npy", np.linalg.norm(offsets, axis=1))
    return out


def test_error_along_the_path_is_the_position_error(tmp_path, drawn):
    results, _ = load_results([_crafted(tmp_path)])
    expected = np.load(tmp_path / "errors.npy")
    (r,) = results
    gt = plots._ground_truth(results, "00")
    frames, _, err = plots.position_errors(gt, r, r.trajectory_file("00"))
    assert np.array_equal(frames, np.arange(60)) and np.allclose(err, expected, atol=1e-9)
    assert plots.error_along_trajectory_plot(results, "00", plots.line_styles([r.label]), tmp_path / "00_error_map.png")
    fig = drawn["00_error_map.png"]
    ax = fig.axes[0]
    (pieces,) = ax.collections
    assert pieces.norm.vmin == 0.0 and np.isclose(pieces.norm.vmax, expected.max())
    # every piece between two frames has the colour of the mean error of its ends
    pieces.update_scalarmappable()
    run_colours = pieces.get_edgecolor()
    piece_colours = np.concatenate([np.repeat(c[None], len(seg) - 1, axis=0)
                                    for c, seg in zip(run_colours, pieces.get_segments(), strict=True)])
    wanted = pieces.cmap(pieces.norm(0.5 * (expected[:-1] + expected[1:])))
    assert piece_colours.shape == (59, 4) and np.allclose(piece_colours, wanted)
    assert len(set(map(tuple, wanted))) > 20  # a real gradient, not one colour
    # the runs, end to end, are the path (x against z of camera-0)
    path = np.concatenate([seg[:-1] for seg in pieces.get_segments()] + [pieces.get_segments()[-1][-1:]])
    est = np.loadtxt(tmp_path / "traj" / "00.txt").reshape(-1, 3, 4)
    assert np.allclose(path, est[:, [0, 2], 3])
    # the colour bar spans the same scale
    assert any(a.get_ylabel() == "position error after alignment (m)" for a in fig.axes)
    # elevation: −y of camera-0 against the distance along the ground truth
    assert plots.elevation_plot(results, "00", plots.line_styles([r.label]), tmp_path / "00_elevation.png")
    lines = {ln.get_label(): ln for ln in drawn["00_elevation.png"].axes[0].lines}
    assert np.allclose(lines["ground truth"].get_ydata(), 0.02 * np.arange(60))
    assert np.allclose(lines[r.label].get_ydata(), 0.02 * np.arange(60) - 0.001 * np.arange(60) ** 2)
    assert np.allclose(lines[r.label].get_xdata(), np.r_[0, np.cumsum(np.sqrt(1 + 0.02**2) * np.ones(59))])


def test_coloured_runs_keep_each_pieces_colour():
    from matplotlib import colormaps
    from matplotlib.colors import Normalize

    rng = np.random.default_rng(0)
    xy = np.cumsum(rng.normal(size=(5000, 2)), axis=0)
    values = np.abs(np.cumsum(rng.normal(0.01, 0.05, 4999))) + rng.uniform(0, 0.02, 4999)  # a drift, a little noise
    norm, cmap = Normalize(0.0, values.max()), colormaps["viridis"].resampled(64)
    runs, run_values = plots.coloured_runs(xy, values, norm, cmap)
    assert len(runs) < len(values) / 3
    per_piece = np.concatenate([np.repeat(v, len(run) - 1) for v, run in zip(run_values, runs, strict=True)])
    assert np.array_equal(cmap(norm(per_piece)), cmap(norm(values)))
    assert np.array_equal(np.concatenate([run[:-1] for run in runs] + [runs[-1][-1:]]), xy)


def test_box_plots_per_method_over_all_pairs_and_per_sequence(evaluated, drawn, tmp_path):
    results, sequences = load_results([evaluated])
    colours = plots.line_styles([r.label for r in results])
    assert plots.error_box_plot(results, sequences, colours, tmp_path / "errors_box.png")
    ax_rte = drawn["errors_box.png"].axes[0]
    assert [t.get_text() for t in ax_rte.get_xticklabels()] == ["all", *sequences]
    medians = [line for line in ax_rte.lines if line.get_color() == "black" and len(line.get_xdata()) == 2
               and line.get_ydata()[0] == line.get_ydata()[1] and line.get_linestyle() == "-"]
    for r in results:
        rte = pd.concat([pd.read_csv(r.folder / f"{s}_errors.csv") for s in sequences]).rte_m.to_numpy()
        assert any(np.isclose(m.get_ydata()[0], np.median(rte)) for m in medians), r.label


def _interval_frame(rows, estimators, statistics) -> pd.DataFrame:
    rng = np.random.default_rng(1)
    records = []
    for stat in statistics:
        for row in rows:
            for est in estimators:
                e = rng.uniform(1.0, 3.0)
                records.append({"row": row, "estimator": est, "statistic": stat, "estimate": e,
                                "low": e - rng.uniform(0.1, 0.5), "high": e + rng.uniform(0.1, 0.5), "level": 0.95})
    return pd.DataFrame.from_records(records)


def test_interval_plot_draws_one_error_bar_per_row_and_estimator(tmp_path, drawn):
    from matplotlib.container import ErrorbarContainer

    rows = ["09", "10", "mean (macro)", "pooled (micro)"]
    estimators = [f"method-{i}" for i in range(11)]
    frame = _interval_frame(rows, estimators, ["t_rel_pct", "rte_m", "not_a_statistic"])
    colours = plots.line_styles(estimators)
    assert plots.interval_plot(frame, colours, tmp_path / "intervals.png")
    for suffix in (".png", ".pdf", ".svg"):
        assert (tmp_path / f"intervals{suffix}").is_file()
    fig = drawn["intervals.png"]
    panels = [ax for ax in fig.axes if ax.containers]
    assert len(panels) == 2  # t_rel and RTE; the unknown statistic is not drawn
    assert "(%)" in panels[0].get_ylabel() and "(m)" in panels[1].get_ylabel()
    for ax, stat in zip(panels, ["t_rel_pct", "rte_m"], strict=True):
        assert ax.get_ylim()[0] == 0.0
        bars = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
        assert sorted(c.get_label() for c in bars) == sorted(estimators)
        assert sum(len(c.lines[2][0].get_segments()) for c in bars) == len(rows) * len(estimators)
        for c in bars:
            want = frame[(frame.statistic == stat) & (frame.estimator == c.get_label())]
            segments = c.lines[2][0].get_segments()
            assert [s[0][0] for s in segments] == sorted(s[0][0] for s in segments)  # rows left to right
            assert np.allclose([s[0][1] for s in segments], want.low) and np.allclose([s[1][1] for s in segments], want.high)
    assert [t.get_text() for t in panels[0].get_xticklabels()] == rows
    assert "95%" in fig.get_suptitle()
    assert not plots.interval_plot(frame[frame.statistic == "not_a_statistic"], colours, tmp_path / "none.png")
    with pytest.raises(ValueError, match="low"):
        plots.interval_plot(frame.drop(columns="low"), colours, tmp_path / "bad.png")


def test_evaluate_keeps_png_only(tmp_path):
    out = tmp_path / "eval"
    argv = ["evaluate", "--estimator", f"file:{DATA / 'trajectories' / 'example_1'}", "--dataset", str(DATA / "kitti"),
            "--sequences", "10", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    written = {p.suffix for p in (out / "plots").iterdir()}
    assert written == {".png"}
