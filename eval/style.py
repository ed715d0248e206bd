"""The one look of every figure kittiodom draws (``evaluate``'s plots and the report's).

- one colour-blind-safe palette and a line style per estimator label (:func:`line_styles`,
  :func:`colour_map`): a label keeps its colour and dash across the figures of a run and of a
  report, whatever the order the labels come in;
- ground truth in black (:data:`GT_COLOUR`), no estimator in black or grey;
- legends outside the axes (:func:`legend_outside`, :func:`figure_legend`), so that many
  estimators never cover the curves;
- one resolution (:data:`DPI`), tight bounding box, written atomically as PNG and, on request,
  PDF and SVG from the same figure (:func:`save_figure`), byte-identical on rerun;
- axis labels with the unit in parentheses, ``name (unit)``: :func:`axis_label` and the labels
  below (``distance (m)``, ``t_rel (%)``).

Figures are :class:`matplotlib.figure.Figure` objects (no pyplot state, no display needed).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

DPI = 100
"""Resolution of every PNG, dots per inch."""
GT_COLOUR = "black"
"""Ground truth (and its start marker)."""
PALETTE = ("#332288", "#CC6677", "#44AA99", "#DDCC77", "#882255", "#88CCEE", "#999933", "#AA4499", "#117733")
"""The estimator colours: Paul Tol's qualitative "muted" scheme (personal.sron.nl/~pault) without
its pale grey (#DDDDDD, meant for missing data), ordered so that the first ones differ most
(indigo, rose, teal, sand, wine, cyan, olive, purple, green). Chosen over Okabe–Ito because it
keeps 9 colours once black is taken by the ground truth (Okabe–Ito keeps 7, one of them a yellow
that hardly shows on white), all told apart under the common colour-vision deficiencies and none
grey."""
LINE_STYLES = ("-", "--", "-.", ":")
"""Dashes of the estimator lines: the first :data:`PALETTE` labels are solid, the next ones reuse
the colours dashed, and so on, so that up to 36 estimators stay distinct as (colour, dash)."""
LEGEND_FONTSIZE = "small"
GRID_ALPHA = 0.3
MPS_TO_KMH = 3.6
FORMATS = ("png", "pdf", "svg")
"""Every format :func:`save_figure` writes: PNG (for HTML and screens), PDF and SVG (vector, for papers)."""
_SAVE_RC = {
    "svg.hashsalt": "kittiodom",  # fixed ids inside the SVG instead of random ones
    "svg.fonttype": "none",  # text stays text (editable, small), in the rcParams font family
}
_METADATA = {"png": {}, "pdf": {"CreationDate": None}, "svg": {"Date": None}}
_OPTIONS = {"png": {"pil_kwargs": {"compress_level": 3}}, "pdf": {}, "svg": {}}
"""No date in vector files, so that a rerun writes the same bytes."""


def axis_label(quantity: str, unit: str | None = None) -> str:
    """``"quantity (unit)"``, the style of every axis label (``quantity`` alone without a unit)."""
    return f"{quantity} ({unit})" if unit else quantity


PATH_LENGTH_M = axis_label("path length", "m")
SPEED_KMH = axis_label("speed", "km/h")
T_REL_PCT = axis_label("translation error", "%")
R_REL_DEG = axis_label("rotation error", "deg/100 m")
ATE_M = axis_label("ATE, position RMSE after alignment", "m")
RTE_M = axis_label("RTE, frame-to-frame translation error", "m")
RRE_DEG = axis_label("RRE, frame-to-frame rotation error", "deg")
DISTANCE_GT_M = axis_label("distance travelled along the ground truth", "m")
ELEVATION_M = axis_label("elevation", "m")
STATISTIC_LABELS = {
    "t_rel_pct": axis_label("t_rel", "%"),
    "r_rel_deg_per_100m": axis_label("r_rel", "deg/100 m"),
    "ate_m": axis_label("ATE", "m"),
    "rte_m": axis_label("RTE mean", "m"),
    "rre_deg": axis_label("RRE mean", "deg"),
}
"""Axis label (with unit) of each headline statistic, by its metrics key."""


def line_styles(labels: Iterable[str]) -> dict[str, dict[str, str]]:
    """A ``{"color": hex, "linestyle": dash}`` per estimator label, distinct within ``labels``
    (up to ``len(PALETTE) × len(LINE_STYLES)`` = 36 labels; beyond that pairs repeat).

    The labels, sorted, take the :data:`PALETTE` colours in order, solid; the tenth and later
    take them again dashed (:data:`LINE_STYLES`). So the look depends on the set of labels, not
    on their order: every figure of a report (and an evaluate run of the same estimators) draws
    an estimator alike. The dicts are keyword arguments of ``Axes.plot``.
    """
    labels = list(labels)
    n = len(PALETTE)
    out = {label: {"color": PALETTE[i % n], "linestyle": LINE_STYLES[(i // n) % len(LINE_STYLES)]}
           for i, label in enumerate(sorted(set(labels)))}
    return {label: out[label] for label in labels}


def colour_map(labels: Iterable[str]) -> dict[str, str]:
    """The colour (hex) of each estimator label, as in :func:`line_styles`: distinct for up to
    :data:`PALETTE` labels; beyond that a colour is shared, and the line style tells them apart."""
    return {label: s["color"] for label, s in line_styles(labels).items()}


def line_style(styles: dict, label: str) -> dict[str, str]:
    """The plot keywords of ``label`` from ``styles``: a :func:`line_styles` mapping or a
    :func:`colour_map` one (a bare colour is drawn solid)."""
    value = styles[label]
    return {"color": value, "linestyle": "-"} if isinstance(value, str) else dict(value)


POSE_FRAMES = {"camera-0": (0, 2), "scanner": (0, 1)}
"""The two frames poses come in, and the axes of their top view: KITTI's camera-0 (x right, z
forward; y points down) and a scanner's own (x forward, y left; z points up)."""
_UP = {"camera-0": (1, -1.0), "scanner": (2, 1.0)}


def top_view_axes(frame: str) -> tuple[int, int]:
    """The (horizontal, vertical) position axes of a top view of poses in ``frame`` (:data:`POSE_FRAMES`)."""
    if frame not in POSE_FRAMES:
        raise ValueError(f"unknown pose frame {frame!r}; one of {', '.join(POSE_FRAMES)}")
    return POSE_FRAMES[frame]


def up_axis(frame: str) -> tuple[int, float]:
    """The position axis that points up in ``frame`` and its sign: the elevation is
    ``sign · p[axis]`` (−y in camera-0, z in a scanner's frame), metres."""
    top_view_axes(frame)  # checks the name
    return _UP[frame]


def legend_outside(ax, **kwargs) -> None:
    """The legend of ``ax`` to the right of its axes (never over the curves)."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize=LEGEND_FONTSIZE, **kwargs)


def figure_legend(fig, below: bool = False) -> None:
    """One legend for all axes of ``fig`` (each label once), outside every axes: to the right of
    the figure, or below it for wide figures. Call it after the layout (``tight_layout``)."""
    handles: dict[str, object] = {}
    for ax in fig.axes:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(label, handle)
    if not handles:
        return
    if below:
        fig.legend(handles.values(), handles.keys(), loc="upper center", bbox_to_anchor=(0.5, 0.0),
                   ncols=min(len(handles), 4), fontsize=LEGEND_FONTSIZE)
    else:
        fig.legend(handles.values(), handles.keys(), loc="upper left", bbox_to_anchor=(1.0, 0.95),
                   fontsize=LEGEND_FONTSIZE)


def space_panels(fig, wgap: float = 1.0, hgap: float = 0.9) -> None:
    """Lay out the grid of panels of ``fig`` with fixed gaps (inches) that hold tick labels, axis
    labels and titles, and room above for the figure's title: no text measured (``tight_layout``
    measures every label, a tenth of the time of a figure), the saved file is cropped to what is
    drawn anyway (:func:`save_figure`)."""
    width, height = fig.get_size_inches()
    spec = next((ax.get_subplotspec() for ax in fig.axes if ax.get_subplotspec() is not None), None)
    nrows, ncols = spec.get_gridspec().get_geometry() if spec is not None else (1, 1)
    left, right, bottom, top = 0.8 / width, 1.0 - 0.15 / width, 0.75 / height, 1.0 - 0.6 / height
    panel_w = ((right - left) * width - (ncols - 1) * wgap) / ncols
    panel_h = ((top - bottom) * height - (nrows - 1) * hgap) / nrows
    fig.subplots_adjust(left=left, right=right, bottom=bottom, top=top, wspace=wgap / panel_w, hspace=hgap / panel_h)
    if fig.get_suptitle():
        fig.suptitle(fig.get_suptitle(), y=1.0 - 0.2 / height)


def finish_top_view(ax, title: str, frame: str = "camera-0") -> None:
    """Axes of a top view of poses in ``frame`` (metres): labels, ``title``, equal scales, grid,
    legend outside the axes."""
    h, v = top_view_axes(frame)
    ax.set_xlabel(axis_label("xyz"[h], "m"))
    ax.set_ylabel(axis_label("xyz"[v], "m"))
    ax.set_title(title)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=GRID_ALPHA)
    legend_outside(ax)


def new_figure(figsize: tuple[float, float]):
    """A :class:`~matplotlib.figure.Figure` of ``figsize`` inches (Agg canvas, no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig, path: str | os.PathLike, formats: Iterable[str] = ("png",)) -> list[Path]:
    """Write ``fig`` in each of ``formats`` (:data:`FORMATS`) beside ``path`` (its suffix replaced:
    ``NN_drift.png``, ``NN_drift.pdf``, ``NN_drift.svg``), each atomically; returns the paths.

    The figure is laid out once: its tight bounding box is measured once (from the layout, without
    a draw), and every format is cropped to it (PNG at :data:`DPI`). Vector files carry no date
    (the same bytes on rerun); SVG text stays text; PDF fonts are embedded (matplotlib's Type 3
    subsets: TrueType embedding would triple the time of a PDF).
    """
    import matplotlib

    from kittiodom.atomic import atomic_path

    path = Path(path)
    formats = list(formats)
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise ValueError(f"figure formats must be among {', '.join(FORMATS)}, not {formats!r}")
    written = []
    with matplotlib.rc_context(_SAVE_RC):
        fig.set_layout_engine(None)  # laid out by the caller: no layout pass again in every format
        bbox = fig.get_tightbbox().padded(matplotlib.rcParams["savefig.pad_inches"])
        for fmt in formats:
            target = path.with_suffix(f".{fmt}")
            with atomic_path(target) as tmp:
                fig.savefig(tmp, format=fmt, dpi=DPI, bbox_inches=bbox, metadata=_METADATA[fmt], **_OPTIONS[fmt])
            written.append(target)
    return written
