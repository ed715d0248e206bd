"""Render a top view of one simulated scan beside a real KITTI scan: ``reports/sim_vs_real.png``.

    PYTHONPATH=. python bench/plot_sim_vs_real.py [--frame 70] [--seed 0] [--out reports/sim_vs_real.png]

Top row: bird's-eye views (velodyne frame, x forward = up, ±40 m) coloured by reflectance, the
real scan (tests/data, KITTI 00 frame 94) and a simulated one of the default procedural drive;
the simulated scan again coloured by its SemanticKITTI label. Bottom row: range, elevation and
reflectance histograms of both, with the statistics the realism test compares.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from kittiodom import kitti  # noqa: E402
from kittiodom.sim import SimConfig, prepare_world  # noqa: E402
from kittiodom.sim import classes as C  # noqa: E402
from kittiodom.sim.scanner import Scanner  # noqa: E402
from kittiodom.sim.stats import scan_statistics  # noqa: E402

LABEL_COLOURS = {
    C.ROAD: "#ff00ff", C.LANE_MARKING: "#ffffff", C.SIDEWALK: "#4b004b", C.TERRAIN: "#96f050",
    C.BUILDING: "#ffc800", C.FENCE: "#ff7814", C.VEGETATION: "#00af00", C.TRUNK: "#873c00",
    C.POLE: "#fff096", C.TRAFFIC_SIGN: "#ff0000", C.CAR: "#6496f5", C.MOVING_CAR: "#ff2020",
}


def top_view(ax, points: np.ndarray, colour, title: str, extent: float, cmap: str | None = "viridis") -> None:
    keep = (np.abs(points[:, 0]) < extent) & (np.abs(points[:, 1]) < extent)
    p = points[keep]
    style = {"cmap": cmap, "vmin": 0.0, "vmax": 0.7} if cmap else {}
    # x forward drawn upwards, y left drawn to the left
    ax.scatter(-p[:, 1], p[:, 0], c=colour[keep], s=0.4, linewidths=0, rasterized=True, **style)
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_facecolor("black")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("−y (m)")
    ax.set_ylabel("x (m)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frame", type=int, default=70, help="frame of the procedural drive (default 70)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--real", type=Path, default=ROOT / "tests/data/kitti/sequences/00/velodyne/000094.bin")
    parser.add_argument("--out", type=Path, default=ROOT / "reports/sim_vs_real.png")
    parser.add_argument("--extent", type=float, default=40.0, help="half width of the top views (m)")
    args = parser.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgb

    from kittiodom.atomic import atomic_path

    real = kitti.read_scan(args.real)
    config = SimConfig(frames=(0, max(300, args.frame + 1)), seed=args.seed)
    Q, _, world = prepare_world(config)
    sim, labels = Scanner(world, config.sensor, args.seed).scan(args.frame, Q[args.frame], args.frame * 0.1)
    sr, ss = scan_statistics(real), scan_statistics(sim)

    fig = plt.figure(figsize=(18, 11.5))
    grid = fig.add_gridspec(2, 3, height_ratios=[3, 1.25])
    top_view(fig.add_subplot(grid[0, 0]), real, real[:, 3], f"real KITTI 00 ({args.real.name}), reflectance", args.extent)
    top_view(fig.add_subplot(grid[0, 1]), sim, sim[:, 3],
             f"simulated (procedural drive, seed {args.seed}, frame {args.frame}), reflectance", args.extent)
    lab = labels & 0xFFFF
    colours = np.array([to_rgb(LABEL_COLOURS.get(int(v), "#808080")) for v in lab])
    top_view(fig.add_subplot(grid[0, 2]), sim, colours, "simulated, SemanticKITTI labels", args.extent, cmap=None)

    def hist(ax, f, bins, xlabel, log=False):
        for pts, name in ((real, "real"), (sim, "simulated")):
            ax.hist(f(pts), bins=bins, histtype="step", density=True, label=name, log=log, linewidth=1.3)
        ax.set_xlabel(xlabel)
        ax.legend(fontsize=8)

    rng = lambda p: np.linalg.norm(p[:, :3], axis=1)  # noqa: E731
    hist(fig.add_subplot(grid[1, 0]), rng, np.linspace(0, 80, 81), "range (m)", log=True)
    hist(fig.add_subplot(grid[1, 1]), lambda p: np.degrees(np.arcsin(p[:, 2] / rng(p))), np.linspace(-26, 5, 125),
         "elevation (deg)")
    ax = fig.add_subplot(grid[1, 2])
    hist(ax, lambda p: p[:, 3], np.linspace(0, 1, 51), "reflectance")
    rows = [f"{'':17s}{'real':>9s}{'sim':>9s}"] + [
        f"{k:17s}{sr[k]:9.3g}{ss[k]:9.3g}" for k in sr
    ]
    ax.text(1.02, 0.98, "\n".join(rows), transform=ax.transAxes, va="top", family="monospace", fontsize=8)
    fig.suptitle("kittiodom simulate: a simulated HDL-64E scan beside a real KITTI scan", fontsize=13)
    fig.tight_layout()
    with atomic_path(args.out) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    print(f"wrote {args.out}")
    for k in sr:
        print(f"  {k:17s} real {sr[k]:9.4g}   sim {ss[k]:9.4g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
