"""Hostile runs: a resumed evaluation after the model changed, a Ctrl-C at awkward moments, parameters
that make an estimator fit nothing, huge thread counts, missing packages and raw library messages.

Each test runs the command line as a user would (a subprocess where the process's own fate is the
point: an exit code, a crash, a signal) and fails on the code before these checks existed.
A missing package is simulated by a folder on ``PYTHONPATH`` whose module of that name raises
``ModuleNotFoundError``; a Ctrl-C while a compiled module initializes, by one that raises what
pybind11 turns it into (``ImportError("initialization failed")`` from the ``KeyboardInterrupt``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import KITTI
from test_hostile import _as_from_a_terminal

from kittiodom.app.cli import main

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SCANS = KITTI / "sequences" / "00" / "velodyne"
PAIR = [str(SCANS / "000094.bin"), str(SCANS / "000095.bin")]
ENV = {**os.environ, "KITTIODOM_NO_PROGRESS": "1", "MPLBACKEND": "Agg"}


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """``sim`` (frames 0:6, 300 columns), ``shards`` of it, ``run`` (tiny, 1 iteration of 1 epoch)."""
    import torch

    threads = torch.get_num_threads()
    root = tmp_path_factory.mktemp("hostile_runs")
    for argv in (
        ["simulate", "--out", str(root / "sim"), "--frames", "0:6", "--azimuth-steps", "300", "--workers", "1",
         "--no-progress"],
        ["prepare", "--dataset", str(root / "sim"), "--sequences", "00", "--sampling", "256+128", "--out",
         str(root / "shards")],
        ["train", "--shards", str(root / "shards"), "--out", str(root / "run"), "--preset", "tiny", "--epochs", "1",
         "--iterations", "1"],
    ):
        assert main(argv) == 0, argv
    torch.set_num_threads(threads)
    return root


def kittiodom(*argv: str, cwd: Path | None = None, pythonpath: Path | None = None,
              timeout: float = 300) -> subprocess.CompletedProcess:
    """The ``kittiodom`` command in a fresh process (``pythonpath`` first on its import path)."""
    env = dict(ENV)
    if pythonpath is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(pythonpath), *filter(None, [env.get("PYTHONPATH")])])
    return subprocess.run([sys.executable, "-m", "kittiodom", *argv], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=timeout)


def one_line(result: subprocess.CompletedProcess) -> str:
    """The one line a failed command printed on stderr (and no traceback)."""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr[-3000:]
    return lines[0]


def shim(folder: Path, module: str, body: str) -> Path:
    """``folder/MODULE/__init__.py`` holding ``body``: a package that shadows the installed one."""
    (folder / module).mkdir(parents=True, exist_ok=True)
    (folder / module / "__init__.py").write_text(body)
    return folder


def missing(folder: Path, module: str) -> Path:
    return shim(folder, module, f"raise ModuleNotFoundError(\"No module named '{module}'\", name={module!r})\n")


def interrupted_import(folder: Path, module: str) -> Path:
    return shim(folder, module, 'raise ImportError("initialization failed") from KeyboardInterrupt()\n')


def evaluate_args(base: Path, out: Path, *estimator: str) -> list[str]:
    return ["evaluate", *estimator, "--dataset", str(base / "sim"), "--sequences", "00", "--out", str(out),
            "--quiet", "--no-plots"]


# --- a resumed evaluation covers the model's content and every setting ------------------------


def test_a_resumed_evaluation_does_not_reuse_estimates_of_a_model_trained_further(base, tmp_path):
    """Run 1 estimates deep:RUN, then fails on a missing trajectory file, keeping its cache; the run
    is trained on (``--resume --iterations 2``); run 2 must estimate with the new model, exactly as a
    fresh evaluation does, not reuse run 1's estimate."""
    run = tmp_path / "run"
    shutil.copytree(base / "run", run)
    files = tmp_path / "E"
    files.mkdir()
    out = tmp_path / "ev"
    both = ["--estimator", f"deep:{run}", "--estimator", f"file:{files}"]
    assert main(evaluate_args(base, out, *both)) == 2  # E/00.txt missing: fails after deep's estimate
    assert list(tmp_path.glob(".ev.partial-*")), "the failed run kept its finished estimate"
    assert main(["train", "--shards", str(base / "shards"), "--out", str(run), "--preset", "tiny", "--epochs", "1",
                 "--iterations", "2", "--resume"]) == 0
    shutil.copy(base / "sim" / "poses" / "00.txt", files / "00.txt")
    assert main(evaluate_args(base, out, *both)) == 0
    fresh = tmp_path / "fresh"
    assert main(evaluate_args(base, fresh, "--estimator", f"deep:{run}")) == 0
    label = f"deep-{run.name}"
    assert (out / label / "00.txt").read_text() == (fresh / "00.txt").read_text()
    assert json.loads((out / label / "run.json").read_text())["estimator"]["config"]["iterations"] == 2


def test_the_resume_key_covers_checkpoint_content_and_files_that_parameters_name(base, tmp_path):
    """The same path and the same size but other bytes (a retrained iteration, a replaced file
    named by a parameter) give another key, for the request and for the row (``--reuse``); an
    untouched input gives the same."""
    from kittiodom.app.evaluation import EvaluateRequest, plan
    from kittiodom.estimators.base import Estimator, configuration

    run = tmp_path / "run"
    shutil.copytree(base / "run", run)
    request = EvaluateRequest([(f"deep:{run}", {})], str(base / "sim"), ["00"], str(tmp_path / "ev"))

    def row_key() -> str:
        planned = plan(request)
        return planned.row_key(planned.methods[0])

    first, first_row = plan(request).state_key(), row_key()
    assert plan(request).state_key() == first and row_key() == first_row
    best = run / "iter_1" / "best.pt"
    stat = best.stat()
    other = tmp_path / "other"
    assert main(["train", "--shards", str(base / "shards"), "--out", str(other), "--preset", "tiny", "--epochs", "1",
                 "--iterations", "1", "--seed", "7"]) == 0
    shutil.copy(other / "iter_1" / "best.pt", best)
    os.utime(best, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # a copy that keeps the old time stamp
    assert plan(request).state_key() != first
    assert row_key() != first_row  # --reuse runs it again too

    @configuration
    class WithInit:
        init: str = ""

    class Guess(Estimator):
        name = "guess"
        Config = WithInit

        def register(self, source, target, init=None):  # pragma: no cover (never run here)
            raise NotImplementedError

    guess = tmp_path / "init.txt"
    guess.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    from kittiodom.app.evaluation import producer_state

    before = producer_state(Guess({"init": str(guess)}))
    guess.write_text("1 0 0 5 0 1 0 0 0 0 1 0\n")
    assert producer_state(Guess({"init": str(guess)})) != before


# --- Ctrl-C ---------------------------------------------------------------------------------


def test_ctrl_c_while_open3d_imports_stops_a_keep_going_evaluation(base, tmp_path):
    """pybind11 reports a Ctrl-C during Open3D's import as ImportError("initialization failed"): not
    a failed frame (every frame would fail, exit 0, the folder written as complete) but an interrupt."""
    shims = interrupted_import(tmp_path / "shims", "open3d")
    result = kittiodom(*evaluate_args(base, tmp_path / "ev", "--estimator", "icp"), "--keep-going", pythonpath=shims)
    assert result.returncode == 130 and one_line(result) == "interrupted"
    assert not (tmp_path / "ev").exists()
    result = kittiodom("register", "--estimator", "icp", *PAIR, pythonpath=shims)
    assert result.returncode == 130 and one_line(result) == "interrupted"


def test_ctrl_c_while_kiss_icp_imports_is_an_interrupt_not_an_estimator_error(base, tmp_path):
    shims = interrupted_import(tmp_path / "shims", "kiss_icp")
    result = kittiodom(*evaluate_args(base, tmp_path / "ev", "--estimator", "kiss-icp"), pythonpath=shims)
    assert result.returncode == 130 and one_line(result) == "interrupted"


def test_ctrl_c_in_the_first_milliseconds_is_one_line(tmp_path):
    """The Ctrl-C lands while the command line's module imports its first modules (argparse here)."""
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(
        "import os, signal, sys\n"
        "class Finder:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'argparse':\n"
        "            sys.meta_path.remove(self)\n"
        "            os.kill(os.getpid(), signal.SIGINT)\n"
        "        return None\n"
        "sys.meta_path.insert(0, Finder())\n")
    env = {**ENV, "PYTHONPATH": str(hook)}
    result = subprocess.run([sys.executable, "-c", "import sys; from kittiodom.app.cli import main; sys.exit(main())",
                             "estimators"], capture_output=True, text=True, env=env, timeout=120,
                            preexec_fn=_as_from_a_terminal)
    assert result.returncode == 130 and one_line(result) == "interrupted"


# --- parameters that fit nothing ----------------------------------------------------------------


@pytest.mark.parametrize(("estimator", "param", "words"), [
    ("kiss-icp", "initial_threshold=1e-9", "initial_threshold must be a finite number >= 0.5, <= 20"),
    ("kiss-icp", "voxel_size=1e-6", "voxel_size must be a finite number >= 0.25, <= 10 or none"),
    ("icp", "voxel_size=1e-9", "voxel_size must be a finite number >= 0.01, <= 10"),
    ("small-gicp", "downsampling_resolution=1e-9", "downsampling_resolution must be a finite number >= 0.01"),
])
def test_parameters_that_fit_nothing_are_refused_in_one_line(estimator, param, words):
    pytest.importorskip({"icp": "open3d"}.get(estimator, estimator.replace("-", "_")))
    result = kittiodom("register", "--estimator", estimator, "--param", param, *PAIR)
    assert result.returncode == 2 and words in one_line(result)


def test_point_to_plane_on_undefined_normals_is_a_failed_pair(base, tmp_path):
    """``normal_radius=0.01`` leaves every normal undefined: ICP slid to 1 cm of a 47 cm motion at
    fitness 0.92 and said nothing; now the pair fails (register) or the frame counts as failed."""
    result = kittiodom("register", "--estimator", "icp", "--param", "normal_radius=0.01", *PAIR)
    assert result.returncode == 2 and "point-to-plane ICP is degenerate" in one_line(result)
    out = tmp_path / "ev"
    assert main([*evaluate_args(base, out, "--estimator", "icp", "--param", "normal_radius=0.01"), "--keep-going"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["sequences"]["00"]["failed_frames"] == 5
    good = tmp_path / "good"
    assert main(evaluate_args(base, good, "--estimator", "icp")) == 0
    assert json.loads((good / "metrics.json").read_text())["sequences"]["00"]["failed_frames"] == 0


def test_kiss_icp_without_a_single_correspondence_is_a_failed_pair():
    """A target 50 m above the source: no point of it lies near the map, and kiss-icp used to return
    its motion model's guess (the identity) as the registration."""
    from kittiodom.estimators.registry import create

    source = np.fromfile(PAIR[0], np.float32).reshape(-1, 4)
    target = np.fromfile(PAIR[1], np.float32).reshape(-1, 4)
    lifted = target.copy()
    lifted[:, 2] += 50
    kiss = create("kiss-icp")
    T = kiss.register(kiss.preprocess(source), kiss.preprocess(target)).transformation
    assert 0.4 < np.linalg.norm(T[:3, 3]) < 0.6  # the real 47 cm
    with pytest.raises(ValueError, match="found no correspondence"):
        kiss.register(kiss.preprocess(source), kiss.preprocess(lifted))


def test_small_gicp_that_did_not_converge_is_a_failed_pair():
    pytest.importorskip("small_gicp")
    result = kittiodom("register", "--estimator", "small-gicp", "--param", "max_iterations=1", *PAIR)
    assert result.returncode == 2 and "did not converge" in one_line(result)


# --- thread counts ----------------------------------------------------------------------------


@pytest.mark.parametrize(("estimator", "param"), [
    ("small-gicp", "num_threads"), ("kiss-icp", "max_num_threads"), ("deep:pretrained", "threads"),
])
def test_a_huge_thread_count_is_one_line_not_a_crash(estimator, param):
    pytest.importorskip({"deep:pretrained": "torch"}.get(estimator, estimator.replace("-", "_")))
    result = kittiodom("register", "--estimator", estimator, "--param", f"{param}=100000", *PAIR)
    assert result.returncode == 2 and f"{param} must be an integer" in one_line(result) and "<= 1024" in result.stderr


@pytest.mark.parametrize("option", [["--threads", "-1"], ["--seed", "99999999999999999999"],
                                    ["--param", "hidden=100000000"]])
def test_train_temporal_refuses_out_of_range_numbers_in_one_line(base, tmp_path, option):
    result = kittiodom("train-temporal", "--from", str(base / "run"), "--features", "fclf", "--shards",
                       str(base / "shards"), "--out", str(tmp_path / "t"), "--epochs", "1", *option)
    assert result.returncode == 2 and one_line(result).startswith("error: ")
    assert not (tmp_path / "t").exists()


# --- missing packages -------------------------------------------------------------------------


@pytest.mark.parametrize(("module", "command", "install"), [
    ("open3d", "icp", "pip install 'open3d"),
    ("pypatchworkpp", "prepare", "pip install 'pypatchworkpp"),
    ("fpsample", "prepare", "pip install 'fpsample"),
    ("h5py", "prepare", "pip install 'h5py"),
    ("matplotlib", "plots", "pip install 'matplotlib"),
    ("pandas", "identity", "pip install 'pandas"),
    ("pydantic", "identity", "pip install 'pydantic"),
    ("torch", "deep", "pip install 'kittiodom[deep]'"),
])
def test_a_missing_package_is_one_line_naming_it_and_its_install_command(base, tmp_path, module, command, install):
    shims = missing(tmp_path / "shims", module)
    out = tmp_path / "out"
    argv = {
        "icp": evaluate_args(base, out, "--estimator", "icp"),
        "prepare": ["prepare", "--dataset", str(base / "sim"), "--sequences", "00", "--sampling", "256+128", "--out",
                    str(out)],
        "plots": evaluate_args(base, out, "--estimator", "identity")[:-1],
        "identity": evaluate_args(base, out, "--estimator", "identity"),
        "deep": evaluate_args(base, out, "--estimator", f"deep:{base / 'run'}"),
    }[command]
    result = kittiodom(*argv, pythonpath=shims)
    line = one_line(result)
    assert result.returncode in (1, 2) and module.replace("torch", "PyTorch") in line.replace("torch", "PyTorch")
    assert install in line
    assert not out.exists()


# --- messages ---------------------------------------------------------------------------------


def test_a_huge_iteration_count_is_a_range_error_not_a_pybind_dump():
    result = kittiodom("register", "--estimator", "icp", "--param", "max_iterations=99999999999", *PAIR)
    line = one_line(result)
    assert result.returncode == 2 and "max_iterations must be an integer >= 1, <= 100000" in line
    assert "incompatible" not in line and "supported" not in line


def test_library_text_reaches_the_user_without_colour_codes_or_overload_lists():
    from kittiodom.errors import clean_message

    open3d = ("\x1b[1;31m[Open3D Error] (std::shared_ptr<open3d::geometry::PointCloud> open3d::geometry::"
              "PointCloud::VoxelDownSample(double) const) /root/Open3D/cpp/open3d/geometry/PointCloud.cpp:379: "
              "voxel_size is too small. \x1b[0;m")
    assert clean_message(open3d) == "Open3D: voxel_size is too small."
    pybind = ("__init__(): incompatible constructor arguments. The following argument types are supported:\n"
              "    1. kiss_icp_pybind._Registration(max_num_iterations: typing.SupportsInt)\n\n"
              "Invoked with: kwargs: max_num_iterations=99999999999")
    cleaned = clean_message(pybind)
    assert "max_num_iterations=99999999999" in cleaned and "supported" not in cleaned and "\n" not in cleaned


def test_a_numpy_value_is_shown_as_a_number():
    from kittiodom.errors import InputError
    from kittiodom.estimators.icp import ICPConfig

    with pytest.raises(InputError) as info:
        ICPConfig(voxel_size=np.float64(-0.3))
    assert "voxel_size=-0.3" in str(info.value) and "np." not in str(info.value)


def test_an_error_writing_a_staging_file_names_the_file_the_user_asked_for(tmp_path):
    import errno

    from kittiodom.app.cli import os_error_text

    staged = tmp_path / ".ev.tmp-kittiodom-ab12" / "00.txt"
    text = os_error_text(OSError(errno.ENOSPC, "No space left on device", str(staged)))
    assert str(tmp_path / "ev" / "00.txt") in text and ".tmp-" not in text
    assert ".tmp-" not in os_error_text(OSError(errno.EROFS, "Read-only", str(tmp_path / ".best.pt.tmp-kittiodom-x")))


def test_simkitti_refuses_a_validation_folder_equal_to_its_output_before_simulating(tmp_path):
    out = tmp_path / "sk"
    result = kittiodom("simkitti", "--out", str(out), "--validation-out", str(out), "--no-progress")
    assert result.returncode == 2 and "--validation-out" in one_line(result) and "overlap" in result.stderr
    assert not out.exists()


def test_train_temporal_refuses_a_cache_folder_of_other_files(base, tmp_path):
    """``--cache`` at a dataset root would write feature files among the user's scans and poses."""
    before = sorted(p.relative_to(base / "sim") for p in (base / "sim").rglob("*"))
    result = kittiodom("train-temporal", "--from", str(base / "run"), "--features", "fclf", "--shards",
                       str(base / "shards"), "--out", str(tmp_path / "t"), "--epochs", "1", "--cache", str(base / "sim"))
    assert result.returncode == 2 and "--cache" in one_line(result) and "not a train-temporal feature cache" in result.stderr
    assert sorted(p.relative_to(base / "sim") for p in (base / "sim").rglob("*")) == before


class _Payload:
    """Unpickled, it would create the file it names."""

    def __init__(self, path: str):
        self.path = path

    def __reduce__(self):
        return (Path.touch, (Path(self.path),))


def test_a_malicious_checkpoint_is_refused_without_torchs_advice_to_trust_it(base, tmp_path):
    import torch

    run = tmp_path / "run"
    shutil.copytree(base / "run", run)
    marker = tmp_path / "executed"
    payload = torch.load(run / "iter_1" / "best.pt", weights_only=True)
    payload["model_config"] = _Payload(str(marker))
    torch.save(payload, run / "iter_1" / "best.pt")
    result = kittiodom("register", "--estimator", f"deep:{run}", *PAIR)
    line = one_line(result)
    assert result.returncode == 2 and "refused" in line and "best.pt" in line
    assert "weights_only=False" not in line and "Weights only load failed" not in line
    assert not marker.exists()
