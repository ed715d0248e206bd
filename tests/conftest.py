"""Shared fixtures: paths of the real test data and a factory for small KITTI roots."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parent / "data"
KITTI = DATA / "kitti"
TRAJECTORIES = DATA / "trajectories"


@pytest.fixture
def kitti_root() -> Path:
    """The real (read-only) KITTI sample: poses 00–10, calib per sequence, 4 scans of 00."""
    return KITTI


@pytest.fixture
def tiny_kitti_root(tmp_path):
    """Factory ``make(sequences={"09": n_frames_or_None}, scans=False) -> root``.

    Builds a KITTI root under ``tmp_path`` with the first ``n_frames`` lines of the real
    ground truth of each sequence (all with ``None``) and its real ``calib.txt``; with
    ``scans`` the four real scans of sequence 00 are copied too (frames 94, 95, 198, 199).
    """

    def make(sequences: dict[str, int | None] | None = None, scans: bool = False, name: str = "kitti") -> Path:
        root = tmp_path / name
        (root / "poses").mkdir(parents=True)
        for seq, n in (sequences or {"09": None}).items():
            lines = (KITTI / "poses" / f"{seq}.txt").read_text().splitlines(keepends=True)
            (root / "poses" / f"{seq}.txt").write_text("".join(lines if n is None else lines[:n]))
            (root / "sequences" / seq).mkdir(parents=True)
            shutil.copy(KITTI / "sequences" / seq / "calib.txt", root / "sequences" / seq / "calib.txt")
        if scans:
            shutil.copytree(KITTI / "sequences" / "00" / "velodyne", root / "sequences" / "00" / "velodyne")
        return root

    return make


@pytest.fixture
def one_torch_thread():
    """One torch thread for the test: small tensors run as fast on one, and far faster when the
    machine's cores are shared (test modules use it with ``pytestmark``)."""
    torch = pytest.importorskip("torch")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def one_torch_thread_module():
    """``one_torch_thread`` for a module fixture that trains: a module fixture is set up before
    any function fixture, so it requests this one to train on one thread whatever the run's count."""
    torch = pytest.importorskip("torch")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def cli_refuses(capsys):
    """``cli_refuses(argv, message, out)``: ``kittiodom ARGV`` exits 2 with one line of error that
    contains ``message``, and writes nothing at ``out``."""
    from kittiodom.app.cli import main

    def check(argv: list[str], message: str, out: Path) -> None:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
        assert not out.exists(), out

    return check
