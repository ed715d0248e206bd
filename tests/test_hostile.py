"""Hostile input through every command: each bad input gives exit != 0 and one line on
stderr without a traceback, deletes or changes nothing it did not write, and leaves nothing partial.

The inputs are a tiny simulated sequence, its shards, a trained tiny run and an evaluation, built
once per module; each case copies what it damages into its own folder.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from kittiodom.app.cli import main

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SAMPLING = "256+128"
BASE: dict[str, Path] = {}
"""``root``: the folder of the module's inputs (:func:`base`), for damage functions that copy from it."""


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """``sim`` (frames 0:5, 300 columns), ``shards`` of it, ``run`` (tiny, 2 iterations of 1 epoch),
    ``other`` (the same with seed 5), ``ev`` (constant-velocity evaluation)."""
    import torch

    threads = torch.get_num_threads()
    root = tmp_path_factory.mktemp("hostile")
    quiet = ["--quiet", "--no-plots"]
    steps = [
        ["simulate", "--out", str(root / "sim"), "--frames", "0:5", "--azimuth-steps", "300", "--workers", "1",
         "--no-progress"],
        ["prepare", "--dataset", str(root / "sim"), "--sequences", "00", "--sampling", SAMPLING, "--out",
         str(root / "shards")],
        ["train", "--shards", str(root / "shards"), "--out", str(root / "run"), "--preset", "tiny", "--epochs", "1",
         "--iterations", "2"],
        ["train", "--shards", str(root / "shards"), "--out", str(root / "other"), "--preset", "tiny", "--epochs", "1",
         "--iterations", "1", "--seed", "5"],
        ["evaluate", "--estimator", "constant-velocity", "--dataset", str(root / "sim"), "--sequences", "00",
         "--out", str(root / "ev"), *quiet],
    ]
    for argv in steps:
        assert main(argv) == 0, argv
    torch.set_num_threads(threads)
    BASE["root"] = root
    return root


def _snapshot(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _h5_edit(path: Path, fn) -> None:
    import h5py

    with h5py.File(path, "r+") as f:
        fn(f)


def _json_edit(path: Path, fn) -> None:
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc))


def _scan(case: Path, frame: int = 2) -> Path:
    return case / "sim" / "sequences" / "00" / "velodyne" / f"{frame:06d}.bin"


def _shard(case: Path, name: str = "shards") -> Path:
    return next((case / name / "frames").glob("*.h5"))


def _nan_scan(case):
    p = _scan(case)
    a = np.fromfile(p, "<f4").reshape(-1, 4)
    a[:-1, 0] = np.nan
    a.tofile(p)


def _nan_shard(case, value=np.nan):
    def fn(f):
        x = f["nonground"][2]
        x[:] = value
        f["nonground"][2] = x
    _h5_edit(_shard(case), fn)


def _overwrite_shard_bytes(case):
    p = _shard(case)
    data = bytearray(p.read_bytes())
    data[len(data) // 3:] = b"\xff" * (len(data) - len(data) // 3)
    p.write_bytes(bytes(data))


def _foreign_prepare_out(case):
    (case / "out" / "frames").mkdir(parents=True)
    (case / "out" / "frames" / "my_other_data.h5").write_text("mine")
    (case / "out" / "manifest.json").write_text('{"mine": 1}')


def _iter2_into_iter1(case):
    shutil.rmtree(case / "run" / "iter_2")
    for name in ("best.pt", "last.pt"):
        shutil.copy(BASE["root"] / "run" / "iter_2" / name, case / "run" / "iter_1" / name)
    _json_edit(case / "run" / "run.json", lambda d: d.update(complete=False, iterations=d["iterations"][:1]))


def _foreign_iter1(case):
    shutil.rmtree(case / "run" / "iter_2")
    shutil.rmtree(case / "run" / "iter_1")
    shutil.copytree(BASE["root"] / "other" / "iter_1", case / "run" / "iter_1")
    _json_edit(case / "run" / "run.json", lambda d: d.update(complete=False, iterations=d["iterations"][:1]))


def _escape_sequence(case):
    _json_edit(case / "ev" / "metrics.json",
               lambda d: d.update(sequences={"../../../escape/PWN": d["sequences"]["00"]}))


def _string_metric(case):
    _json_edit(case / "ev" / "metrics.json", lambda d: d["sequences"]["00"].update(ate_m="abc"))


def _escape_shard_name(case):
    (case / "outside").mkdir()
    shutil.copy(_shard(case), case / "outside" / "stolen.h5")
    _h5_edit(case / "shards" / "index.h5", lambda f: f.attrs.__setitem__("shards", json.dumps(["../../outside/stolen.h5"])))


def _no_tr(case):
    calib = case / "sim" / "sequences" / "00" / "calib.txt"
    calib.write_bytes(calib.read_bytes().replace(b"Tr:", b"Tx:"))


def _non_rigid_label(case):
    def fn(f):
        T = f["pairs"]["T"][...]
        T[1, :3, :3] *= 1.5  # a scaled rotation: finite, and no motion at all
        f["pairs"]["T"][...] = T
    _h5_edit(case / "shards" / "index.h5", fn)


def _negative_repeats(case):
    def fn(f):
        repeats = f["pairs"]["repeats"][...]
        repeats[0] = -3
        f["pairs"]["repeats"][...] = repeats
    _h5_edit(case / "shards" / "index.h5", fn)


def _times_swapped(case):
    times = case / "sim" / "sequences" / "00" / "times.txt"
    lines = times.read_text().splitlines(keepends=True)
    lines[2], lines[3] = lines[3], lines[2]
    times.write_text("".join(lines))


T = ["--preset", "tiny", "--epochs", "1", "--iterations", "1"]
S = ["--frames", "0:3", "--azimuth-steps", "300", "--workers", "1", "--no-progress"]
E = ["--dataset", "{sim}", "--sequences", "00", "--quiet", "--no-plots"]

CASES = [
    # (id, inputs copied into the case folder, damage(case) or None, argv with {names} of case paths, expected words)
    ("simulate-seed", [], None, ["simulate", "--out", "{out}", "--seed", "-1", *S], "--seed"),
    ("simulate-huge-frames", [], None, ["simulate", "--out", "{out}", "--frames", "0:99999999999999999999",
                                        "--azimuth-steps", "300", "--no-progress"], "at most"),
    ("simulate-huge-columns", [], None, ["simulate", "--out", "{out}", "--frames", "0:2", "--azimuth-steps",
                                         "99999999999", "--no-progress"], "--azimuth-steps"),
    ("simulate-workers", [], None, ["simulate", "--out", "{out}", *S[:4], "--workers", "-1"], "--workers"),
    ("simulate-into-run", ["run"], None, ["simulate", "--out", "{run}", *S], "holds something else"),
    ("prepare-huge-sampling", ["sim"], None, ["prepare", "--dataset", "{sim}", "--sequences", "00", "--sampling",
                                              "1000000000", "--out", "{out}"], "at most"),
    ("prepare-overflow-sampling", ["sim"], None, ["prepare", "--dataset", "{sim}", "--sequences", "00", "--sampling",
                                                  "99999999999999999999", "--out", "{out}"], "at most"),
    ("prepare-seed", ["sim"], None, ["prepare", "--dataset", "{sim}", "--sequences", "00", "--sampling", SAMPLING,
                                     "--seed", "-1", "--out", "{out}"], "--seed"),
    ("prepare-nan-scan", ["sim"], _nan_scan, ["prepare", "--dataset", "{sim}", "--sequences", "00", "--sampling",
                                              SAMPLING, "--out", "{out}"], "non-finite"),
    ("prepare-foreign-out", ["sim"], _foreign_prepare_out, ["prepare", "--dataset", "{sim}", "--sequences", "00",
                                                            "--sampling", SAMPLING, "--out", "{out}"], "refusing"),
    ("prepare-into-run", ["sim", "run"], None, ["prepare", "--dataset", "{sim}", "--sequences", "00", "--sampling",
                                                SAMPLING, "--out", "{run}"], "refusing"),
    ("train-lr-negative", ["shards"], None, ["train", "--shards", "{shards}", "--out", "{out}", *T, "--lr", "-1"], "lr"),
    ("train-lr-nan", ["shards"], None, ["train", "--shards", "{shards}", "--out", "{out}", *T, "--lr", "nan"], "lr"),
    ("train-lr-step", ["shards"], None, ["train", "--shards", "{shards}", "--out", "{out}", *T, "--lr-step", "0"],
     "lr_step"),
    ("train-workers", ["shards"], None, ["train", "--shards", "{shards}", "--out", "{out}", *T, "--workers", "-1"],
     "num_workers"),
    ("train-seed", ["shards"], None, ["train", "--shards", "{shards}", "--out", "{out}", *T, "--seed", "-1"], "seed"),
    ("train-huge-batch", ["shards"], None, ["train", "--shards", "{shards}", "--out", "{out}", *T, "--batch-size",
                                            "100000000000000000000"], "batch_size"),
    ("train-threads", ["shards"], None, ["train", "--shards", "{shards}", "--out", "{out}", *T, "--threads", "-2"],
     "--threads"),
    ("train-out-is-a-file", ["shards"], lambda c: (c / "out").write_text("a file"),
     ["train", "--shards", "{shards}", "--out", "{out}", *T], "not a folder"),
    ("train-nan-in-shard", ["shards"], _nan_shard, ["train", "--shards", "{shards}", "--out", "{out}", *T],
     "NaN or infinite"),
    ("train-nan-in-shard-worker", ["shards"], _nan_shard, ["train", "--shards", "{shards}", "--out", "{out}", *T,
                                                           "--workers", "1"], "NaN or infinite"),
    ("train-nan-loss", ["shards"], lambda c: _nan_shard(c, 3e38), ["train", "--shards", "{shards}", "--out", "{out}",
                                                                   *T], "00/00000"),
    ("train-shard-bytes", ["shards"], _overwrite_shard_bytes, ["train", "--shards", "{shards}", "--out", "{out}", *T],
     "shard"),
    ("train-no-label-stats", ["shards"], lambda c: _json_edit(c / "shards" / "manifest.json",
                                                              lambda d: d.pop("label_stats")),
     ["train", "--shards", "{shards}", "--out", "{out}", *T], "label_stats"),
    ("train-string-label-mean", ["shards"], lambda c: _json_edit(c / "shards" / "manifest.json",
                                                                 lambda d: d["label_stats"].update(mean="abc")),
     ["train", "--shards", "{shards}", "--out", "{out}", *T], "label_stats.mean"),
    ("train-edited-sampling", ["shards"], lambda c: _json_edit(
        c / "shards" / "manifest.json", lambda d: d["sampling"].update(name="4k4k", nonground=4000, ground=4000)),
     ["train", "--shards", "{shards}", "--out", "{out}", *T], "manifest says"),
    ("train-non-rigid-label", ["shards"], _non_rigid_label, ["train", "--shards", "{shards}", "--out", "{out}", *T],
     "not a rigid transform"),
    ("train-negative-repeats", ["shards"], _negative_repeats, ["train", "--shards", "{shards}", "--out", "{out}", *T],
     "-3 repeats"),
    ("train-shard-outside", ["shards"], _escape_shard_name, ["train", "--shards", "{shards}", "--out", "{out}", *T],
     "not a plain file name"),
    ("train-resume-iter2-in-iter1", ["shards", "run"], _iter2_into_iter1,
     ["train", "--shards", "{shards}", "--out", "{run}", *T[:4], "--iterations", "2", "--resume"], "iteration 2"),
    ("train-resume-foreign-iter1", ["shards", "run"], _foreign_iter1,
     ["train", "--shards", "{shards}", "--out", "{run}", *T[:4], "--iterations", "2", "--resume"], "another run"),
    ("evaluate-into-run", ["sim", "run"], None, ["evaluate", "--estimator", "deep:{run}", *E, "--out", "{run}"],
     "refusing"),
    ("evaluate-nan-scan", ["sim"], _nan_scan, ["evaluate", "--estimator", "icp", *E, "--out", "{out}"], "non-finite"),
    ("evaluate-empty-scan", ["sim"], lambda c: _scan(c).write_bytes(b""),
     ["evaluate", "--estimator", "kiss-icp", *E, "--out", "{out}"], "empty scan"),
    ("evaluate-kiss-max-range", ["sim"], None, ["evaluate", "--estimator", "kiss-icp", "--param", "max_range=1", *E,
                                                "--out", "{out}"], "too few points"),
    ("evaluate-voxel-inf", ["sim"], None, ["evaluate", "--estimator", "icp", "--param", "voxel_size=inf", *E,
                                           "--out", "{out}"], "voxel_size"),
    ("evaluate-times-not-increasing", ["sim"], _times_swapped, ["evaluate", "--estimator", "constant-velocity", *E,
                                                               "--save-format", "tum", "--out", "{out}"],
     "needs increasing times"),
    ("evaluate-no-tr", ["sim"], _no_tr, ["evaluate", "--estimator", "icp", *E, "--out", "{out}"], "Tr"),
    ("register-voxel-nan", ["sim"], None, ["register", "{scan0}", "{scan1}", "--param", "voxel_size=nan"], "voxel_size"),
    ("register-folder", ["sim"], None, ["register", "{sim}", "{scan1}"], "is a folder"),
    ("register-nan-scan", ["sim"], _nan_scan, ["register", "{scan2}", "{scan1}"], "non-finite"),
    ("report-escaping-sequence", ["ev"], _escape_sequence, ["report", "{ev}", "--out", "{out}"], "invalid sequence id"),
    ("report-string-metric", ["ev"], _string_metric, ["report", "{ev}", "--out", "{out}"], "ate_m"),
    ("report-into-run", ["ev", "run"], None, ["report", "{ev}", "--out", "{run}"], "refusing"),
]


@pytest.mark.parametrize("name, inputs, damage, argv, words", CASES, ids=[c[0] for c in CASES])
def test_hostile_input(base, tmp_path, capsys, name, inputs, damage, argv, words):
    case = tmp_path / "case"
    case.mkdir()
    for item in inputs:
        shutil.copytree(base / item, case / item)
    if damage is not None:
        damage(case)
    before = _snapshot(tmp_path)
    velo = case / "sim" / "sequences" / "00" / "velodyne"
    names = {"out": case / "out", "sim": case / "sim", "shards": case / "shards", "run": case / "run",
             "ev": case / "ev", **{f"scan{i}": velo / f"{i:06d}.bin" for i in range(3)}}
    args = [a.format(**{k: str(v) for k, v in names.items()}) for a in argv]
    capsys.readouterr()
    code = main(args)
    err = capsys.readouterr().err.strip()
    assert code != 0, f"{name}: exit 0"
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and "Traceback" not in err, err
    assert words in err, err
    after = _snapshot(tmp_path)
    changed = [p for p, digest in before.items() if after.get(p) != digest]
    assert not changed, f"changed or deleted: {changed}"
    new = sorted(set(after) - set(before))
    assert not new, f"left behind: {new}"
    assert not (tmp_path.parent / "escape").exists() and not list(tmp_path.rglob("PWN*"))


def test_a_byte_order_mark_is_not_data(base, tmp_path, capsys):
    sim = tmp_path / "sim"
    shutil.copytree(base / "sim", sim)
    calib = sim / "sequences" / "00" / "calib.txt"
    calib.write_bytes(b"\xef\xbb\xbf" + calib.read_bytes())
    assert main(["evaluate", "--estimator", "constant-velocity", "--dataset", str(sim), "--sequences", "00",
                 "--out", str(tmp_path / "ev"), "--quiet", "--no-plots"]) == 0


def test_report_markdown_escapes_html(base, tmp_path):
    assert main(["report", str(base / "ev"), "--out", str(tmp_path / "rep"), "--title", "<script>x</script> & co"]) == 0
    md = (tmp_path / "rep" / "report.md").read_text()
    assert md.startswith("# &lt;script&gt;x&lt;/script&gt; &amp; co\n")
    outside_code = [line for line in md.splitlines() if "`" not in line]
    assert not any("<script>" in line for line in outside_code)


def test_kiss_running_out_of_points_is_a_failed_frame(base, tmp_path):
    out = tmp_path / "ev"
    assert main(["evaluate", "--estimator", "kiss-icp", "--param", "max_range=1", "--dataset", str(base / "sim"),
                 "--sequences", "00", "--out", str(out), "--quiet", "--no-plots", "--keep-going"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["sequences"]["00"]["failed_frames"] == 5


def test_evaluate_resume_is_keyed_on_the_inputs(base, tmp_path, capsys):
    """An interrupted evaluation does not reuse the estimate of a sequence whose scans were replaced."""
    data = tmp_path / "data"
    shutil.copytree(base / "sim", data)
    assert main(["simulate", "--out", str(data), "--sequence-id", "01", "--frames", "0:5", "--azimuth-steps", "300",
                 "--workers", "1", "--no-progress", "--seed", "1"]) == 0
    broken = data / "sequences" / "01" / "velodyne" / "000002.bin"
    good = broken.read_bytes()
    broken.write_bytes(b"")
    args = ["evaluate", "--estimator", "icp", "--dataset", str(data), "--sequences", "00", "01", "--quiet", "--no-plots"]
    assert main([*args, "--out", str(tmp_path / "ev")]) == 2  # 00 is finished and cached, 01 fails
    assert list(tmp_path.glob(".ev.partial-*"))
    other = tmp_path / "other"
    assert main(["simulate", "--out", str(other), "--frames", "0:5", "--azimuth-steps", "300", "--workers", "1",
                 "--no-progress", "--seed", "7"]) == 0
    for scan in (other / "sequences" / "00" / "velodyne").glob("*.bin"):
        shutil.copy(scan, data / "sequences" / "00" / "velodyne" / scan.name)
    broken.write_bytes(good)
    assert main([*args, "--out", str(tmp_path / "ev")]) == 0
    assert main([*args, "--out", str(tmp_path / "fresh")]) == 0
    resumed = json.loads((tmp_path / "ev" / "metrics.json").read_text())["sequences"]["00"]
    fresh = json.loads((tmp_path / "fresh" / "metrics.json").read_text())["sequences"]["00"]
    assert resumed["ate_m"] == pytest.approx(fresh["ate_m"], rel=1e-9)  # Open3D's ICP differs in the last digits
    assert not list(tmp_path.glob(".*.partial-*"))


def test_simulate_holds_the_output_lock_and_removes_its_leftovers(tmp_path, capsys):
    from kittiodom.atomic import output_lock

    out = tmp_path / "sim"
    args = ["simulate", "--out", str(out), "--frames", "0:3", "--azimuth-steps", "300", "--workers", "1",
            "--no-progress"]
    with output_lock(out):
        assert main(args) == 2
    assert "another kittiodom run" in capsys.readouterr().err
    assert main(args) == 0
    velo = out / "sequences" / "00" / "velodyne"
    (velo / "000001.bin").unlink()  # as if killed while writing frame 1
    (velo / ".000001.bin.tmp-kittiodom-abc123").write_bytes(b"\0" * 100)
    (out / "sequences" / "00" / "labels" / ".000001.label.tmp-kittiodom-xyz").write_bytes(b"\0" * 8)
    assert main(args) == 0
    assert not list(out.rglob("*.tmp-*"))
    assert (velo / "000001.bin").is_file()


def _weights(run: Path) -> dict:
    import torch

    return torch.load(run / "iter_1" / "best.pt", weights_only=True)["model"]


def test_train_default_is_bit_reproducible_and_says_so(base, tmp_path, capsys):
    import torch

    args = ["train", "--shards", str(base / "shards"), "--preset", "tiny", "--epochs", "1", "--iterations", "1"]
    torch.set_num_threads(2)  # what a user's machine may default to: the command's default (1 thread) wins
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    a, b = _weights(tmp_path / "a"), _weights(tmp_path / "b")
    assert all(torch.equal(a[k], b[k]) for k in a)
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    assert "bit-identical" in capsys.readouterr().out


def test_a_failed_first_run_does_not_block_the_rerun(base, tmp_path, capsys):
    from kittiodom.estimators.deep.config import train_config
    from kittiodom.estimators.deep.train import train

    out = tmp_path / "run"
    train(base / "shards", out, train_config("tiny", epochs=1, iterations=1, lr=0.5), stop_after=0,
          show_progress=False)  # killed before its first epoch: run.json, no checkpoint
    assert (out / "run.json").is_file()
    assert main(["train", "--shards", str(base / "shards"), "--out", str(out), "--preset", "tiny", "--epochs", "1",
                 "--iterations", "1", "--lr", "0.001"]) == 0
    assert json.loads((out / "run.json").read_text())["train_config"]["lr"] == 0.001


def test_train_record_is_rebuilt_from_the_last_checkpoint(base, tmp_path):
    """A kill between ``last.pt`` and ``metrics.csv`` / ``run.json`` cannot leave them disagreeing."""
    from kittiodom.estimators.deep.config import train_config
    from kittiodom.estimators.deep.train import train

    cfg = train_config("tiny", epochs=2, iterations=1)
    out = tmp_path / "run"
    train(base / "shards", out, cfg, stop_after=2, show_progress=False)
    metrics = out / "iter_1" / "metrics.csv"
    full = metrics.read_text()
    metrics.write_text(full.splitlines()[0] + "\n" + full.splitlines()[1] + "\n")  # the record of epoch 1 only
    _json_edit(out / "run.json", lambda d: d.update(iterations=[], complete=False))
    summary = train(base / "shards", out, cfg, resume=True, show_progress=False)
    assert metrics.read_text() == full
    assert summary["complete"] and summary["iterations"][0]["epochs_done"] == 2
    assert json.loads((out / "run.json").read_text())["iterations"][0]["best_epoch"] == summary["iterations"][0][
        "best_epoch"]


def _mounted(tmp_path: Path, options: str) -> Path:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("needs root to mount a small tmpfs")
    target = tmp_path / f"mnt-{options.replace(',', '-').replace('=', '')}"
    target.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(target)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    return target


@pytest.fixture
def unwritable(tmp_path, request):
    """A folder that cannot be written: read-only (``ro``), immutable (``immutable``) or full (``full``)."""
    kind = request.param
    mounts = []
    if kind == "ro":
        if os.geteuid() != 0:
            folder = tmp_path / "ro"
            folder.mkdir()
            folder.chmod(0o555)
            yield folder
            folder.chmod(0o755)
            return
        folder = _mounted(tmp_path, "size=1m,ro")
        mounts.append(folder)
    elif kind == "immutable":
        folder = tmp_path / "imm"
        folder.mkdir()
        if os.geteuid() != 0 or subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode:
            pytest.skip("chattr +i needs root and a file system that supports it")
    else:
        folder = _mounted(tmp_path, "size=16k")
        mounts.append(folder)
    try:
        yield folder
    finally:
        if kind == "immutable":
            subprocess.run(["chattr", "-i", str(folder)], check=False)
        for m in mounts:
            subprocess.run(["umount", "--lazy", str(m)], check=False)


@pytest.mark.parametrize("unwritable", ["ro", "immutable", "full"], indirect=True)
@pytest.mark.parametrize("command", ["simulate", "prepare", "evaluate", "train", "report"])
def test_an_unwritable_output_is_one_line(base, unwritable, command, capsys):
    out = str(unwritable / "x")
    argv = {
        "simulate": ["simulate", "--out", out, "--frames", "0:3", "--azimuth-steps", "300", "--workers", "2",
                     "--no-progress"],
        "prepare": ["prepare", "--dataset", str(base / "sim"), "--sequences", "00", "--sampling", SAMPLING, "--out", out],
        "evaluate": ["evaluate", "--estimator", "constant-velocity", "--dataset", str(base / "sim"), "--sequences", "00",
                     "--out", out, "--quiet"],
        "train": ["train", "--shards", str(base / "shards"), "--out", out, "--preset", "tiny", "--epochs", "1",
                  "--iterations", "1"],
        "report": ["report", str(base / "ev"), "--out", out],
    }[command]
    capsys.readouterr()
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and "Traceback" not in err, err
    assert str(unwritable) in err
    # no half-written file, no temporary one; evaluate keeps its finished estimates to resume
    assert not [p for p in unwritable.rglob("*") if p.is_file() and ".x.partial-" not in str(p)]


def _as_from_a_terminal() -> None:
    """In the child before exec: SIGINT as a shell leaves it (default action, not blocked), whatever
    the test process inherited."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _long_job_with_workers(base: Path, tmp_path: Path, command: str, frames: int) -> list[str]:
    """Arguments of a ``simulate``, ``prepare`` or ``evaluate`` run on 2 workers long enough to
    interrupt: ``frames`` simulated frames, or ``frames`` frames to prepare or to estimate on (hard
    links to the five scans, without poses)."""
    out = tmp_path / "out"
    if command == "simulate":
        return ["simulate", "--out", str(out), "--frames", f"0:{frames}", "--azimuth-steps", "2000",
                "--workers", "2", "--no-progress"]
    velo = tmp_path / "many" / "sequences" / "00" / "velodyne"
    velo.mkdir(parents=True)
    shutil.copy(base / "sim" / "sequences" / "00" / "calib.txt", velo.parent / "calib.txt")
    for i in range(frames):
        os.link(base / "sim" / "sequences" / "00" / "velodyne" / f"{i % 5:06d}.bin", velo / f"{i:06d}.bin")
    if command == "evaluate":  # two long estimates, one a worker: the Ctrl-C ends them, not waits for them
        shutil.copytree(velo.parent, velo.parents[1] / "01", copy_function=os.link)
        return ["evaluate", "--estimator", "icp", "--dataset", str(tmp_path / "many"), "--sequences", "00", "01",
                "--workers", "2", "--quiet", "--no-plots", "--out", str(out)]
    return ["prepare", "--dataset", str(tmp_path / "many"), "--sequences", "00", "--sampling", "4000+2000",
            "--workers", "2", "--out", str(out)]


@pytest.mark.parametrize("command", ["simulate", "prepare", "evaluate"])
def test_ctrl_c_with_workers_prints_no_traceback(base, tmp_path, command):
    argv = _long_job_with_workers(base, tmp_path, command, {"simulate": 400, "prepare": 2000, "evaluate": 2000}[command])
    proc = subprocess.Popen([sys.executable, "-m", "kittiodom", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True, preexec_fn=_as_from_a_terminal,
                            env={**os.environ, "KITTIODOM_NO_PROGRESS": "1"})
    deadline = time.monotonic() + 60  # wait until the worker processes exist (slower on a loaded machine)
    while time.monotonic() < deadline and proc.poll() is None and not _children(proc.pid):
        time.sleep(0.1)
    time.sleep(0.2)  # while they start: the Ctrl-C is held back, then ends the run in one line
    os.killpg(proc.pid, signal.SIGINT)  # as the terminal does: the whole process group
    _, err = proc.communicate(timeout=60)
    if proc.returncode == 0:
        pytest.skip("finished before the interrupt")
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.strip() == "interrupted", err


_CTRL_C_AS_WORKERS_START = """
import concurrent.futures as cf, os, signal, sys
original = cf.ProcessPoolExecutor.submit
def submit_then_ctrl_c(self, *args, **kwargs):
    future = original(self, *args, **kwargs)  # the workers start as the tasks are queued
    if not getattr(self, "interrupted", False):
        self.interrupted = True
        os.kill(os.getpid(), signal.SIGINT)  # held back until they are registered with the pool
    return future
cf.ProcessPoolExecutor.submit = submit_then_ctrl_c
from kittiodom.app.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("command", ["simulate", "prepare", "evaluate"])
def test_ctrl_c_while_workers_start_ends_the_run_without_doing_the_queued_work(base, tmp_path, command):
    """The Ctrl-C lands while the workers start, every time (the test above hits that moment only
    sometimes): the run ends at once, not after its workers have done every queued frame (minutes)."""
    argv = _long_job_with_workers(base, tmp_path, command, {"simulate": 4000, "prepare": 20000, "evaluate": 20000}[command])
    proc = subprocess.Popen([sys.executable, "-c", _CTRL_C_AS_WORKERS_START, *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True, preexec_fn=_as_from_a_terminal,
                            env={**os.environ, "KITTIODOM_NO_PROGRESS": "1"})
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"{command}: still running 60 s after a Ctrl-C while its workers started")
    assert proc.returncode == 130, err
    assert err.strip() == "interrupted", err


def test_evaluate_and_report_remove_the_staging_folders_of_a_killed_run(base, tmp_path):
    from kittiodom.atomic import STAGING_KIND, mark_output_dir

    for name in (".ev.tmp-kittiodom-killed1", ".rep.tmp-kittiodom-killed2", ".ev.old-kittiodom-killed3"):
        (tmp_path / name / "plots").mkdir(parents=True)
        (tmp_path / name / "plots" / ".00_trajectory.png.tmp-kittiodom-x").write_bytes(b"half")
        mark_output_dir(tmp_path / name, STAGING_KIND)  # as atomic_dir marks a staging folder first
    assert main(["evaluate", "--estimator", "constant-velocity", "--dataset", str(base / "sim"), "--sequences", "00",
                 "--out", str(tmp_path / "ev"), "--quiet", "--no-plots"]) == 0
    assert main(["report", str(tmp_path / "ev"), "--out", str(tmp_path / "rep")]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ev", "rep"]


@pytest.mark.parametrize("command", ["evaluate dataset", "evaluate file:", "prepare", "train", "train-refine",
                                     "report"])
def test_an_input_inside_the_output_it_would_replace_is_refused(base, tmp_path, capsys, command):
    """Every command refuses an input lying inside its own earlier output (replacing the output
    would delete it): exit 2, one line naming the input, the input and the output intact."""
    quiet = ["--quiet", "--no-plots"]
    out = tmp_path / "out"
    if command.startswith("evaluate"):
        assert main(["evaluate", "--estimator", "constant-velocity", "--dataset", str(base / "sim"), "--sequences",
                     "00", "--out", str(out), *quiet]) == 0
        if command == "evaluate dataset":
            inner = out / "mydata"
            shutil.copytree(base / "sim", inner)
            argv = ["evaluate", "--estimator", "identity", "--dataset", str(inner), "--sequences", "00"]
        else:
            inner = out / "orb"
            inner.mkdir()
            shutil.copy(out / "00.txt", inner / "00.txt")
            argv = ["evaluate", "--estimator", f"file:{inner}", "--dataset", str(base / "sim"), "--sequences", "00"]
        argv += ["--out", str(out), *quiet]
    elif command == "prepare":
        shutil.copytree(base / "shards", out)
        inner = out / "mydata"
        shutil.copytree(base / "sim", inner)
        argv = ["prepare", "--dataset", str(inner), "--sequences", "00", "--sampling", SAMPLING, "--out", str(out)]
    elif command == "train":
        shutil.copytree(base / "other", out)
        inner = out / "myshards"
        shutil.copytree(base / "shards", inner)
        argv = ["train", "--shards", str(inner), "--out", str(out), "--preset", "tiny", "--epochs", "1", "--resume"]
    elif command == "train-refine":
        out.mkdir()
        inner = out / "myshards"
        shutil.copytree(base / "shards", inner)
        (out / ".kittiodom-output.json").write_text('{"kind": "train-refine"}')
        argv = ["train-refine", "--shards", str(inner), "--out", str(out), "--epochs", "1", "--no-progress"]
    else:
        assert main(["report", str(base / "ev"), "--out", str(out)]) == 0
        inner = out / "ev"
        shutil.copytree(base / "ev", inner)
        argv = ["report", str(inner), "--out", str(out)]
    before = _snapshot(out)
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {inner}: an input lies inside the output folder") and "\n" not in err, err
    assert _snapshot(out) == before


def _user_files(folder: Path, names: list[str]) -> None:
    """The user's own files and folders at ``names`` (relative to ``folder``), named like kittiodom's leftovers."""
    for name in names:
        path = folder / name
        if name.endswith("/"):
            path.mkdir(parents=True)
            (path / "notes.txt").write_text("mine\n")
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text("mine\n")


@pytest.mark.parametrize("command", ["simulate", "prepare", "train", "evaluate", "report"])
def test_only_leftovers_kittiodom_made_are_removed(base, tmp_path, command):
    """Beside and inside an output, the user's files named like temporary ones (``.OUT.tmp-*``,
    ``.OUT.old-*``, ``.OUT.lock``, ``.*.tmp-*`` among the scans or shards) survive a rerun, checksums
    intact; what a killed run left (the program's tag, a staging folder's marker) is removed."""
    from kittiodom.atomic import OUTPUT_MARKER

    out = tmp_path / "out"
    argv = {
        "simulate": ["simulate", "--out", str(out), *S],
        "prepare": ["prepare", "--dataset", str(base / "sim"), "--sequences", "00", "--sampling", SAMPLING,
                    "--out", str(out)],
        "evaluate": ["evaluate", "--estimator", "constant-velocity", "--dataset", str(base / "sim"), "--sequences",
                     "00", "--out", str(out), "--quiet", "--no-plots"],
        "train": ["train", "--shards", str(base / "shards"), "--out", str(out), *T],
        "report": ["report", str(base / "ev"), "--out", str(out)],
    }[command]
    assert main(argv) == 0
    argv += ["--resume"] if command == "train" else []
    inner = {"simulate": "out/sequences/00/velodyne/", "prepare": "out/frames/", "train": "out/iter_1/"}.get(command, "")
    mine = [".out.tmp-mine/", ".out.old-123/", ".out.tmp-kittiodom-unmarked/", ".out.lock", ".out.tmp-x",
            *([f"{inner}.notes.tmp-1", f"{inner}.000001.bin.tmp-abc"] if inner else [])]
    _user_files(tmp_path, mine)
    name = {"simulate": "000001.bin", "prepare": "00_000000.h5", "train": "metrics.csv"}.get(command)
    ours = [f"{inner}.{name}.tmp-kittiodom-a1b2"] if inner else []
    for name in ours:
        (tmp_path / name).write_bytes(b"half a file")
    if command in ("evaluate", "report"):
        for name in (".out.tmp-kittiodom-k1", ".out.old-kittiodom-k2"):
            (tmp_path / name / "plots").mkdir(parents=True)
            (tmp_path / name / OUTPUT_MARKER).write_text('{"kind": "staging"}')  # as atomic_dir marks one first
            ours.append(name)
    before = {k: v for k, v in _snapshot(tmp_path).items() if not k.startswith("out/") or k.startswith(inner or "-")}
    assert main(argv) == 0
    after = _snapshot(tmp_path)
    kept = {k: v for k, v in before.items() if not any(k.startswith(o) for o in ours)}
    changed = [k for k, v in kept.items() if after.get(k) != v]
    assert not changed, f"changed or deleted: {changed}"
    assert not [o for o in ours if (tmp_path / o).exists()], "a killed run's leftover was kept"


def _edit_numbers(path: Path, line: int, index: int, delta: float) -> None:
    lines = path.read_text().splitlines(keepends=True)
    head, _, rest = lines[line].rpartition(":") if ":" in lines[line] else ("", "", lines[line])
    values = rest.split()
    values[index] = repr(float(values[index]) + delta)
    lines[line] = (f"{head}: " if head else "") + " ".join(values) + "\n"
    path.write_text("".join(lines))


@pytest.mark.parametrize("state", ["interrupted", "complete"])
@pytest.mark.parametrize("edited", ["trajectory", "calib"])
def test_simulate_notices_an_edited_input_file(base, tmp_path, capsys, edited, state):
    """A simulation along ``--trajectory`` (with ``--calib``) is not resumed, nor taken as done, after
    the file was edited in place: one line naming it; the scans along the old path stay as they were."""
    traj, calib = tmp_path / "traj.txt", tmp_path / "calib.txt"
    shutil.copy(base / "sim" / "poses" / "00.txt", traj)
    shutil.copy(base / "sim" / "sequences" / "00" / "calib.txt", calib)
    out = tmp_path / "out"
    args = ["simulate", "--out", str(out), "--trajectory", str(traj), "--calib", str(calib), *S]
    assert main(args) == 0
    seq = out / "sequences" / "00"
    if state == "interrupted":  # killed after frame 0
        for frame in (1, 2):
            (seq / "velodyne" / f"{frame:06d}.bin").unlink()
            (seq / "labels" / f"{frame:06d}.label").unlink()
        _json_edit(seq / "simulation.json", lambda d: d.update(complete=False))
    if edited == "trajectory":
        _edit_numbers(traj, 2, 11, 0.3)  # frame 2 moves 0.3 m further forward (camera z)
    else:
        tr = next(i for i, line in enumerate(calib.read_text().splitlines()) if line.startswith("Tr:"))
        _edit_numbers(calib, tr, 3, 0.05)
    before = _snapshot(tmp_path)
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and f"the content of --{edited}" in err, err
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("other", ["another drive", "another seed"])
def test_train_resume_refuses_other_shards_of_the_same_sampling(base, tmp_path, capsys, other):
    """``train --resume`` on shards other than the run's (same sampling: another drive, or the same
    scans sampled with another seed) is one line naming both; the run is unchanged. The same shards
    moved elsewhere resume, and the run records where they are now."""
    shards = tmp_path / "other"
    if other == "another drive":
        assert main(["simulate", "--out", str(tmp_path / "sim2"), "--frames", "0:5", "--azimuth-steps", "300",
                     "--workers", "1", "--no-progress", "--seed", "3"]) == 0
        dataset, seed = tmp_path / "sim2", "0"
    else:
        dataset, seed = base / "sim", "1"
    assert main(["prepare", "--dataset", str(dataset), "--sequences", "00", "--sampling", SAMPLING, "--seed", seed,
                 "--out", str(shards)]) == 0
    run = tmp_path / "run"
    shutil.copytree(base / "run", run)
    args = ["train", "--out", str(run), "--preset", "tiny", "--epochs", "1", "--iterations", "2", "--resume"]
    before = _snapshot(run)
    capsys.readouterr()
    assert main([*args, "--shards", str(shards)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"error: {shards}: cannot resume"), err
    assert str(base / "shards") in err, err
    assert _snapshot(run) == before
    moved = tmp_path / "moved"
    shutil.copytree(base / "shards", moved)
    assert main([*args, "--shards", str(moved)]) == 0
    assert json.loads((run / "run.json").read_text())["shards"] == str(moved)


def test_evaluate_warns_while_simulate_has_not_finished_the_sequence(base, tmp_path, capsys):
    """A sequence whose simulation is unfinished (the last scan not yet written) is scored with two
    warnings: the simulation is incomplete, and ground-truth frames have no scan."""
    data = tmp_path / "sim"
    shutil.copytree(base / "sim", data)
    seq = data / "sequences" / "00"
    _json_edit(seq / "simulation.json", lambda d: d.update(complete=False))
    (seq / "velodyne" / "000004.bin").unlink()
    (seq / "labels" / "000004.label").unlink()
    argv = ["evaluate", "--estimator", "constant-velocity", "--sequences", "00", "--quiet", "--no-plots"]
    capsys.readouterr()
    assert main([*argv, "--dataset", str(data), "--out", str(tmp_path / "ev")]) == 0
    err = capsys.readouterr().err
    assert "simulate has not finished this sequence" in err, err
    assert "the scans end at frame 3, the ground truth goes on to frame 4: 1 pose without a scan" in err, err
    codes = {w["code"] for w in json.loads((tmp_path / "ev" / "metrics.json").read_text())["sequences"]["00"]["warnings"]}
    assert {"incomplete-simulation", "unscanned-frames"} <= codes
    assert main([*argv, "--dataset", str(base / "sim"), "--frames", "0:3", "--out", str(tmp_path / "whole")]) == 0
    assert "unscanned" not in (tmp_path / "whole" / "metrics.json").read_text()  # a subset asked for is no loss
    assert "simulate has not finished" not in capsys.readouterr().err


def _descendants(pid: int) -> list[int]:
    found, todo = [], [pid]
    while todo:
        children = _children(todo.pop())
        found += children
        todo += children
    return found


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, dead and not yet reaped, does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


@pytest.mark.parametrize("command", ["simulate", "prepare", "evaluate"])
def test_workers_end_when_only_their_parent_is_killed(base, tmp_path, command):
    """kill -9 of the main process alone (not its group): its worker processes end within seconds
    instead of finishing their queued work (minutes, writing files)."""
    argv = _long_job_with_workers(base, tmp_path, command, {"simulate": 400, "prepare": 2000, "evaluate": 2000}[command])
    proc = subprocess.Popen([sys.executable, "-m", "kittiodom", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True,
                            env={**os.environ, "KITTIODOM_NO_PROGRESS": "1"})
    # the resource tracker, the fork server (simulate), and the two workers
    wanted = 4 if command == "simulate" else 3
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None and len(_descendants(proc.pid)) < wanted:
            time.sleep(0.1)
        time.sleep(1.0)  # the workers at their tasks
        workers = _descendants(proc.pid)
        assert proc.poll() is None and len(workers) >= wanted, "the run did not start its workers"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(_alive(p) for p in workers):
            time.sleep(0.1)
        survivors = [p for p in workers if _alive(p)]
        assert not survivors, f"{command}: {len(survivors)} process(es) alive 15 s after their parent was killed"
    finally:
        for p in [proc.pid, *workers]:
            with contextlib.suppress(ProcessLookupError):
                if _alive(p):
                    os.kill(p, signal.SIGKILL)
        proc.wait()
