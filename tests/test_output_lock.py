"""One writer per output folder: a second run into a folder being written is refused, not mixed in."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from conftest import DATA

from kittiodom.app.cli import main
from kittiodom.atomic import output_lock
from kittiodom.errors import InputError


def _evaluate(out, results):
    return main(["evaluate", "--estimator", f"file:{results}", "--dataset", str(DATA / "kitti"), "--sequences", "00",
                 "--out", str(out), "--no-plots", "--quiet"])


@pytest.fixture
def results(tmp_path):
    folder = tmp_path / "results"
    folder.mkdir()
    (folder / "00.txt").write_bytes((DATA / "trajectories" / "kitti00_orb_slam2.txt").read_bytes())
    return folder


def test_a_second_evaluate_into_a_folder_being_written_is_refused(tmp_path, results, capsys):
    out = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time\nfrom kittiodom.atomic import output_lock\n"
        f"with output_lock({str(out)!r}):\n    print('locked', flush=True)\n    time.sleep(60)\n")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert _evaluate(out, results) == 2
        err = capsys.readouterr().err
        assert "another kittiodom run is writing this folder" in err and len(err.strip().splitlines()) == 1
        assert not out.exists()
    finally:
        holder.kill()
        holder.wait()
    assert _evaluate(out, results) == 0  # the lock dies with its process
    assert (out / "metrics.json").is_file()


def test_the_lock_is_released_after_a_run_and_after_an_error(tmp_path):
    out = tmp_path / "o"
    with output_lock(out):
        with pytest.raises(InputError, match="another kittiodom run"):
            with output_lock(out):
                pass
    with pytest.raises(RuntimeError):
        with output_lock(out):
            raise RuntimeError("boom")
    start = time.perf_counter()
    with output_lock(out):
        pass
    assert time.perf_counter() - start < 5


def test_a_lock_file_kittiodom_did_not_make_is_kept_and_a_killed_runs_is_removed(tmp_path):
    out = tmp_path / "o"
    lock = tmp_path / ".o.lock"
    lock.write_text("my notes\n")  # a user's file that happens to have the lock's name
    with output_lock(out):
        with pytest.raises(InputError, match="another kittiodom run"):
            with output_lock(out):
                pass
    assert lock.read_text() == "my notes\n"
    lock.unlink()
    holder = subprocess.Popen([sys.executable, "-c", (
        "import time\nfrom kittiodom.atomic import output_lock\n"
        f"with output_lock({str(out)!r}):\n    print('locked', flush=True)\n    time.sleep(60)\n")],
        stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    holder.kill()  # as kill -9: its lock file stays behind
    holder.wait()
    assert lock.is_file()
    with output_lock(out):
        pass
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # the killed run's lock file, proved kittiodom's, is gone
