"""Simulated scans look like the real KITTI scans of tests/data by the numbers.

Both sides are measured here with the same code (:func:`kittiodom.sim.stats.scan_statistics`);
the tolerances are the ones documented in docs/simulate.md.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kittiodom import kitti
from kittiodom.sim import SimConfig, prepare_world
from kittiodom.sim.scanner import Scanner
from kittiodom.sim.stats import mean_statistics

REAL = sorted((Path(__file__).parent / "data/kitti/sequences/00/velodyne").glob("*.bin"))

# statistic: (kind, tolerance): "rel" relative difference, "abs" absolute difference
TOLERANCES = {
    "points": ("rel", 0.25),
    "median_range": ("abs", 1.5),
    "p90_range": ("abs", 5.0),
    "beyond_50m": ("abs", 0.02),
    "elevation_min": ("abs", 0.6),
    "elevation_max": ("abs", 2.5),
    "mean_reflectance": ("abs", 0.04),
    "ground_fraction": ("abs", 0.12),
}


@pytest.fixture(scope="module")
def real_stats() -> dict[str, float]:
    assert len(REAL) == 4
    return mean_statistics([kitti.read_scan(p) for p in REAL])


@pytest.fixture(scope="module")
def sim_stats() -> dict[str, float]:
    scans = []
    for seed in (0, 1):
        config = SimConfig(frames=(0, 300), seed=seed)
        Q, _, world = prepare_world(config)
        scanner = Scanner(world, config.sensor, seed)
        for k in (20, 95, 170, 245):
            scans.append(scanner.scan(k, Q[k], k / config.sensor.rate_hz)[0])
    return mean_statistics(scans)


def test_real_scans_are_what_the_issue_says(real_stats):
    assert 115_000 < real_stats["points"] < 130_000
    assert 8.0 < real_stats["median_range"] < 9.5
    assert 19.0 < real_stats["p90_range"] < 23.0
    assert 0.3 < 100 * real_stats["beyond_50m"] < 2.0
    assert 0.26 < real_stats["mean_reflectance"] < 0.31


@pytest.mark.parametrize("name", list(TOLERANCES))
def test_simulated_statistic_within_tolerance(name, real_stats, sim_stats):
    kind, tol = TOLERANCES[name]
    real, sim = real_stats[name], sim_stats[name]
    diff = abs(sim - real) / abs(real) if kind == "rel" else abs(sim - real)
    assert diff <= tol, f"{name}: simulated {sim:.4g} vs real {real:.4g} (tolerance {kind} {tol})"


def test_beam_layout_spans_the_hdl64e_field_of_view(sim_stats):
    from kittiodom.sim.sensor import beam_elevations

    el = beam_elevations()
    assert len(el) == 64 and np.all(np.diff(el) < 0)
    assert el[0] == pytest.approx(2.0) and el[-1] == pytest.approx(-24.8)
    assert np.diff(el[:32]).mean() == pytest.approx(-1 / 3, abs=0.01)  # upper block
    assert np.diff(el[32:]).mean() == pytest.approx(-0.515, abs=0.01)  # lower block
    assert sim_stats["elevation_max"] == pytest.approx(2.0, abs=0.05)
