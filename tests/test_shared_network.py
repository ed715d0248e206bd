"""Rows of one evaluation that share a network predict each pair once (``DeepEstimator.network_key``)."""

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_deep_shards_fixture import make_shards  # noqa: E402
from test_prepare_cli import make_root  # noqa: E402

from kittiodom import kitti  # noqa: E402
from kittiodom.app.cli import main  # noqa: E402
from kittiodom.app.evaluation import tasks_of  # noqa: E402
from kittiodom.estimators.base import Estimator, Registration  # noqa: E402
from kittiodom.estimators.deep import inference  # noqa: E402
from kittiodom.estimators.deep.config import train_config  # noqa: E402
from kittiodom.estimators.deep.train import train  # noqa: E402
from kittiodom.estimators.registry import create  # noqa: E402
from kittiodom.estimators.runner import run_sequence  # noqa: E402

REAL = (94, 95, 198, 199)
EXACT = {"net": 0.0, "levelled": 0.0, "seed1": 0.0, "icp": 1e-9}
"""How far a row may differ between runs: Open3D's multithreaded voxel grid and normals differ in the
last bit from one estimator to the next (with or without sharing), the network rows not at all."""
FRAMES = list(range(6))

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(autouse=True)
def _quiet(monkeypatch):
    monkeypatch.setenv("KITTIODOM_NO_PROGRESS", "1")


@pytest.fixture(scope="module")
def model(tmp_path_factory, one_torch_thread_module):
    root = tmp_path_factory.mktemp("shared")
    shards = make_shards(root / "shards", frames=4, nonground=1024, ground=256)
    train(shards, root / "run", train_config("tiny", epochs=2, iterations=2), val_shards=shards, show_progress=False)
    data = make_root(root / "kitti", FRAMES, {f: REAL[f % 4] for f in FRAMES})
    return root / "run", data


ROWS = ("net", "levelled", "icp", "seed1")


def rows(run: Path) -> list[list[str]]:
    """Three rows of one network: alone, levelled by the road planes, refined by ICP; and one of another seed."""
    return [["--estimator", f"deep:{run}", "--label", "net"],
            ["--estimator", f"deep:{run}", "--param", "level=ground", "--label", "levelled"],
            ["--estimator", f"deep+icp:{run}", "--param", "icp_input=voxel", "--label", "icp"],
            ["--estimator", f"deep:{run}", "--param", "seed=1", "--label", "seed1"]]


def every(run: Path) -> list[str]:
    return [a for row in rows(run) for a in row]


def evaluate(data: Path, out: Path, *args: str) -> dict[str, np.ndarray]:
    assert main(["evaluate", *args, "--dataset", str(data), "--sequences", "00", "--out", str(out),
                 "--no-plots", "--quiet"]) == 0
    if (out / "00.txt").is_file():  # one estimator: its results are the folder itself
        return {"alone": kitti.read_poses(out / "00.txt").poses}
    return {p.parent.name: kitti.read_poses(p).poses for p in out.glob("*/00.txt")}


def test_rows_of_one_network_predict_each_pair_once_and_estimate_as_alone(model, tmp_path, monkeypatch):
    run, data = model
    calls = []
    real_predict = inference.predict

    def counted(chain, clouds, prior=None):
        calls.append(len(chain))
        return real_predict(chain, clouds, prior)

    monkeypatch.setattr(inference, "predict", counted)
    shared = evaluate(data, tmp_path / "shared", *every(run))
    pairs = len(FRAMES) - 1
    assert len(calls) == 2 * pairs  # once for the three rows of seed 0, once for seed 1
    for label, row in zip(ROWS, rows(run), strict=True):
        calls.clear()
        alone = evaluate(data, tmp_path / label, *row)
        assert len(calls) == pairs
        np.testing.assert_allclose(shared[label], alone["alone"], rtol=0, atol=EXACT[label], err_msg=label)
    assert not np.array_equal(shared["net"], shared["seed1"])  # another sampling: its own prediction


def test_parallel_tasks_share_the_network_and_estimate_as_a_serial_run(model, tmp_path):
    run, data = model
    serial = evaluate(data, tmp_path / "serial", *every(run))
    parallel = evaluate(data, tmp_path / "parallel", *every(run), "--workers", "2")
    assert serial.keys() == parallel.keys() == set(ROWS)
    for label in serial:
        np.testing.assert_allclose(serial[label], parallel[label], rtol=0, atol=EXACT[label], err_msg=label)


def test_rows_that_reuse_the_network_count_its_seconds(model):
    """A row handed the network's estimates still reports the time they took (runtime columns
    compare as if every row had predicted), and registrations outside a sequence run predict."""
    run, data = model
    from kittiodom.folder_dataset import open_dataset

    seq = open_dataset(str(data)).sequence("00")
    first, second = create(f"deep:{run}"), create(f"deep:{run}", {"level": "ground"})
    assert first.network_key() == second.network_key() != create(f"deep:{run}", {"seed": "1"}).network_key()
    assert first.network_key() != create(f"deep:{run}", {"iterations": "1"}).network_key()
    table: dict = {}
    first.shared_network = second.shared_network = table
    a = run_sequence(first, seq, show_progress=False)
    assert sorted(table) == [(f, f + 1) for f in FRAMES[:-1]]
    network_seconds = np.array([table[(f - 1, f)][1] for f in FRAMES[1:]])
    b = run_sequence(second, seq, show_progress=False)
    assert (b.step_seconds[1:] >= network_seconds).all()
    assert (a.step_seconds[1:] >= network_seconds).all()
    first.shared_network = None
    src, tgt = (first.preprocess(seq.scan(f)) for f in (0, 1))
    assert src.frame is None and first.register(src, tgt).reused_seconds == 0.0


class _Handed(Estimator):
    """Registers nothing itself: every pair says 2 s of its work were done elsewhere."""

    name = "handed"

    def register(self, source, target, init=None) -> Registration:
        return Registration(np.eye(4), reused_seconds=2.0)


def test_the_runner_adds_reused_seconds_to_the_step_time(tmp_path):
    root = make_root(tmp_path / "kitti", [0, 1, 2], {0: 94, 1: 95, 2: 198})
    from kittiodom.folder_dataset import open_dataset

    result = run_sequence(_Handed(), open_dataset(str(root)).sequence("00"), show_progress=False)
    assert result.step_seconds[0] < 2.0 and (result.step_seconds[1:] >= 2.0).all()
    with pytest.raises(ValueError, match="reused_seconds"):
        Registration(np.eye(4), reused_seconds=-1.0)


class _Seq:
    def __init__(self, sid: str, n: int):
        self.id, self.scan_frames = sid, np.arange(n)


def test_tasks_group_the_rows_of_a_network_per_sequence_longest_first():
    long, short = _Seq("09", 100), _Seq("10", 50)
    todo = [(0, "a", long, "k"), (0, "a", short, "k"), (1, "b", long, "k"), (1, "b", short, "k"),
            (2, "c", long, None), (2, "c", short, None), (3, "d", long, "k")]
    tasks = tasks_of(todo, workers=2)
    assert [(rows, seq.id) for rows, seq in tasks] == [
        ((("a", 0), ("b", 1), ("d", 3)), "09"), ((("a", 0), ("b", 1)), "10"), ((("c", 2),), "09"), ((("c", 2),), "10")]
    # fewer tasks than workers: a group is halved (each half predicts the network once)
    halves = tasks_of([(i, n, long, "k") for i, n in enumerate("abcd")], workers=3)
    assert sorted(len(rows) for rows, _ in halves) == [1, 1, 2]
    assert sorted(r for rows, _ in halves for r in rows) == [("a", 0), ("b", 1), ("c", 2), ("d", 3)]
