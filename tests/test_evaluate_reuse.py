"""``kittiodom evaluate --reuse``: a finished evaluation in ``--out`` gives its estimates to the
rows that did not change (estimator, parameters, scans), every other row runs; without the flag
every row runs as before."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from kittiodom.app.cli import main


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    """A simulated KITTI root with sequences 00 and 01 of 6 frames each."""
    root = tmp_path_factory.mktemp("reuse") / "sim"
    for seq, seed in (("00", 0), ("01", 1)):
        assert main(["simulate", "--out", str(root), "--sequence-id", seq, "--frames", "0:6", "--azimuth-steps",
                     "300", "--workers", "1", "--no-progress", "--seed", str(seed)]) == 0
    return root


@pytest.fixture
def data(sim, tmp_path) -> Path:
    """A copy of ``sim`` that a test may change."""
    shutil.copytree(sim, tmp_path / "data")
    return tmp_path / "data"


ICP = ["--estimator", "icp"]
CV = ["--estimator", "constant-velocity"]


def evaluate(sim: Path, out: Path, *estimators: str, extra: tuple[str, ...] = ()) -> int:
    return main(["evaluate", *estimators, "--dataset", str(sim), "--sequences", "00", "01", "--out", str(out),
                 "--quiet", "--no-plots", *extra])


def files(folder: Path) -> dict[str, bytes]:
    """The estimate and timing files of one estimator's results, by name."""
    return {p.name: p.read_bytes() for p in sorted(folder.glob("0?*")) if p.suffix in (".txt", ".csv")}


def reused(capsys) -> int:
    lines = [line for line in capsys.readouterr().err.splitlines() if "(--reuse)" in line]
    assert len(lines) == 1, lines
    return int(lines[0].split("reusing ")[1].split()[0])


def test_reuse_takes_the_unchanged_rows_estimates_and_runs_the_new_ones(sim, tmp_path, capsys):
    out = tmp_path / "ev"
    assert evaluate(sim, out, *ICP, *CV) == 0
    icp_before, cv_before = files(out / "icp"), files(out / "constant-velocity")
    assert {"00.txt", "01.txt", "00_timings.csv", "01_timings.csv"} <= set(icp_before)
    capsys.readouterr()

    # a relabelled row is the same row; kiss-icp is new
    assert evaluate(sim, out, *ICP, "--label", "icp-again", *CV, "--estimator", "kiss-icp", extra=("--reuse",)) == 0
    assert reused(capsys) == 4  # icp and constant velocity on 00 and 01
    # the same estimates and the timings of the run that made them: nothing ran again
    assert files(out / "icp-again") == icp_before
    assert files(out / "constant-velocity") == cv_before
    assert set(files(out / "kiss-icp")) == set(icp_before)
    comparison = json.loads((out / "comparison.json").read_text())
    assert comparison["estimators"] == ["icp-again", "constant-velocity", "kiss-icp"]
    # scored afresh, as the first run scored them
    first = json.loads((out / "icp-again" / "metrics.json").read_text())["sequences"]["00"]
    assert first["failed_frames"] == 0 and first["frames"] == 6
    assert len(list((out / ".estimates").iterdir())) == 3  # one folder per row, none left of rows gone

    # scoring options are not in the key: the same estimates scored after an SE(3) alignment
    aligned = ["--align", "se3", "--reuse"]
    assert evaluate(sim, out, *ICP, "--label", "icp-again", *CV, "--estimator", "kiss-icp", extra=tuple(aligned)) == 0
    assert reused(capsys) == 6
    assert files(out / "icp-again")["00_timings.csv"] == icp_before["00_timings.csv"]
    assert json.loads((out / "icp-again" / "metrics.json").read_text())["align"] == "se3"

    # without --reuse every row runs: the timings are measured again
    assert evaluate(sim, out, *ICP, *CV) == 0
    assert "(--reuse)" not in capsys.readouterr().err
    assert files(out / "icp")["00_timings.csv"] != icp_before["00_timings.csv"]


def test_reuse_runs_again_a_row_whose_parameters_or_scans_changed(data, tmp_path, capsys):
    out = tmp_path / "ev"
    assert evaluate(data, out, *ICP, *CV) == 0
    before = files(out / "icp")
    capsys.readouterr()

    assert evaluate(data, out, *ICP, "--param", "max_correspondence_distance=0.5", *CV, extra=("--reuse",)) == 0
    assert reused(capsys) == 2  # constant velocity only
    assert files(out / "icp")["00_timings.csv"] != before["00_timings.csv"]
    assert len(list((out / ".estimates").iterdir())) == 2

    # a scan of 01 replaced by another (same size): 01 runs again for every row, 00 is reused
    scan = data / "sequences" / "01" / "velodyne" / "000003.bin"
    scan.write_bytes((data / "sequences" / "01" / "velodyne" / "000004.bin").read_bytes())
    cv_before = files(out / "constant-velocity")
    assert evaluate(data, out, *ICP, "--param", "max_correspondence_distance=0.5", *CV, extra=("--reuse",)) == 0
    assert reused(capsys) == 2  # icp and constant velocity on 00
    after = files(out / "constant-velocity")
    assert after["00_timings.csv"] == cv_before["00_timings.csv"]
    assert after["01_timings.csv"] != cv_before["01_timings.csv"]


def test_reuse_with_worker_processes_runs_only_the_new_rows(sim, tmp_path, capsys):
    out = tmp_path / "ev"
    assert evaluate(sim, out, *ICP) == 0
    before = files(out)  # one estimator: its results are the folder itself
    capsys.readouterr()
    assert evaluate(sim, out, *ICP, *CV, extra=("--reuse", "--workers", "2")) == 0
    assert reused(capsys) == 2
    assert files(out / "icp") == before
    assert json.loads((out / "constant-velocity" / "metrics.json").read_text())["sequences"]["01"]["frames"] == 6


def test_reuse_of_a_folder_without_results_reuses_nothing(sim, tmp_path, capsys):
    out = tmp_path / "ev"
    assert evaluate(sim, out, *CV, extra=("--reuse",)) == 0
    assert reused(capsys) == 0
    assert (out / "metrics.json").is_file()


def test_the_estimates_folder_is_not_a_label(sim, tmp_path, capsys):
    assert evaluate(sim, tmp_path / "ev", *CV, "--label", ".estimates", *ICP) == 2
    err = capsys.readouterr().err
    assert "--label '.estimates'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "ev").exists()


def _break(scan: Path) -> bytes:
    good = scan.read_bytes()
    scan.write_bytes(b"")  # an unreadable scan: the run stops there, keeping what it finished
    return good


def test_estimates_reused_by_a_failed_run_are_not_resumed_by_a_run_without_reuse(data, tmp_path, capsys):
    out = tmp_path / "ev"
    assert evaluate(data, out, *ICP, *CV) == 0
    before = files(out / "icp")
    scan = data / "sequences" / "01" / "velodyne" / "000003.bin"
    good = _break(scan)
    assert evaluate(data, out, *ICP, *CV, extra=("--reuse",)) == 2  # 00 reused, 01 fails
    assert list(tmp_path.glob(".ev.partial-*"))
    scan.write_bytes(good)
    capsys.readouterr()
    assert evaluate(data, out, *ICP, *CV) == 0  # resumes the failed run, but runs what it reused
    assert files(out / "icp")["00_timings.csv"] != before["00_timings.csv"]


def test_a_resumed_run_with_the_labels_swapped_gives_each_estimator_its_own_estimate(data, tmp_path):
    scan = data / "sequences" / "01" / "velodyne" / "000003.bin"
    good = _break(scan)
    out = tmp_path / "ev"
    assert evaluate(data, out, *ICP, "--label", "A", *CV, "--label", "B") == 2  # 00 of both finished, 01 fails
    scan.write_bytes(good)
    assert evaluate(data, out, *ICP, "--label", "B", *CV, "--label", "A") == 0
    fresh = tmp_path / "fresh"
    assert evaluate(data, fresh, *ICP, *CV) == 0
    for label, alone in (("B", "icp"), ("A", "constant-velocity")):
        got = json.loads((out / label / "metrics.json").read_text())["sequences"]["00"]["ate_m"]
        want = json.loads((fresh / alone / "metrics.json").read_text())["sequences"]["00"]["ate_m"]
        assert got == pytest.approx(want, rel=1e-6), label


def test_an_estimate_with_failed_frames_is_run_again(sim, tmp_path, capsys):
    out = tmp_path / "ev"
    kiss = ["--estimator", "kiss-icp", "--param", "max_range=1"]  # no point left: every frame after the first fails
    assert evaluate(sim, out, *kiss, *CV, extra=("--keep-going",)) == 0
    assert json.loads((out / "kiss-icp" / "metrics.json").read_text())["sequences"]["00"]["failed_frames"] > 0
    capsys.readouterr()
    assert evaluate(sim, out, *kiss, *CV, extra=("--keep-going", "--reuse")) == 0
    assert reused(capsys) == 2  # constant velocity's; kiss-icp's failed frames may pass on a rerun


def test_the_key_holds_the_versions_of_the_packages_an_estimator_wraps():
    from importlib.metadata import version

    from kittiodom.app.evaluation import producer_state
    from kittiodom.estimators import registry

    assert producer_state(registry.create("icp", {}))["packages"] == f"open3d {version('open3d')}"
    assert producer_state(registry.create("kiss-icp", {}))["packages"] == f"kiss-icp {version('kiss-icp')}"
