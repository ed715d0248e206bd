"""Distributed data-parallel training under torchrun (gloo, 2 CPU processes): the CLI launch, a
step of 2 processes × batch B equal to one process × batch 2B, exact resume, bad launches."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from test_deep_shards_fixture import make_shards  # noqa: E402

from kittiodom.app.cli import main  # noqa: E402
from kittiodom.estimators.deep import checkpoint as ckpt  # noqa: E402
from kittiodom.estimators.deep.config import preset, train_config  # noqa: E402
from kittiodom.estimators.deep.train import train  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")
HERE = Path(__file__).parent
ENV = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "RANK", "WORLD_SIZE", "LOCAL_RANK",
                                                         "MASTER_ADDR", "MASTER_PORT")}
ENV |= {"KITTIODOM_NO_PROGRESS": "1", "OMP_NUM_THREADS": "1"}
TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
CONFIG = {"epochs": 2, "iterations": 1, "augment": 1.0, "lr": 3e-3}
"""OHEM on (the default: half the batch kept in epoch 1) and motion augmentation on."""


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    # 9 frames: 8 pairs, two steps of batch 4 per epoch
    return make_shards(tmp_path_factory.mktemp("ddp") / "shards", frames=9, nonground=384, ground=128)


def torchrun(args: list[str], cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    """``args`` under torchrun, run in ``cwd`` (the installed kittiodom only, not the checkout's folder)."""
    proc = subprocess.run([*TORCHRUN, *args], capture_output=True, text=True, env=ENV, timeout=timeout, cwd=cwd)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def test_two_processes_match_one_with_the_double_batch_and_resume_exactly(shards, tmp_path):
    """2 ranks × batch 2 with --sync-bn, no dropout: after 4 steps (2 epochs) the weights equal one
    process's with batch 4 to float rounding; an interrupted 2-rank run resumes bit for bit."""
    spec = {"shards": str(shards), "config": {**CONFIG, "batch_size": 2}, "keep_prob": 1.0,
            "runs": [{"out": str(tmp_path / "ddp")},
                     {"out": str(tmp_path / "part"), "stop_after": 1},
                     {"out": str(tmp_path / "part"), "resume": True}]}
    torchrun([str(HERE / "ddp_job.py"), json.dumps(spec)], tmp_path)
    model = dataclasses.replace(preset("tiny"), keep_prob=1.0)
    train(shards, tmp_path / "one", train_config("tiny", **CONFIG, batch_size=4), model_config=model,
          show_progress=False)
    one = ckpt.load(tmp_path / "one" / "iter_1" / "last.pt")
    ddp = ckpt.load(tmp_path / "ddp" / "iter_1" / "last.pt")
    # the losses of every epoch (epoch 2's from the weights after two steps) agree to float rounding
    for ra, rb in zip(one["history"], ddp["history"], strict=True):
        assert ra["train_loss"] == pytest.approx(rb["train_loss"], rel=1e-6)
        assert ra["train_error"] == pytest.approx(rb["train_error"], rel=1e-6)
        assert ra["ohem_fraction"] == rb["ohem_fraction"] and ra["w"] == rb["w"]
    # the weights too, but for entries whose gradient is zero in exact arithmetic (the biases of a
    # batch norm whose output reaches another batch norm, which cancels constant shifts): Adam
    # turns their rounding noise into steps of about ±lr, so they may differ by up to steps × lr
    steps, lr = 4, CONFIG["lr"]
    entries = off = 0
    for name, a in one["model"].items():
        b = ddp["model"][name]
        if not a.is_floating_point():
            assert torch.equal(a, b), name  # num_batches_tracked: the same number of steps
            continue
        diff = (a - b).abs()
        if "running" not in name:
            assert float(diff.max()) <= steps * lr * 1.5, name
            entries += diff.numel()
            off += int((diff > 1e-4).sum())
    assert off <= entries // 500, (off, entries)  # here 17 of 25382 (one bias vector)
    assert ddp["world_size"] == 2 and len(ddp["rng_ranks"]) == 2
    # the interrupted run, resumed, is the uninterrupted one exactly
    part = ckpt.load(tmp_path / "part" / "iter_1" / "last.pt")
    for name, a in ddp["model"].items():
        assert torch.equal(a, part["model"][name]), name
    assert [r["train_loss"] for r in ddp["history"]] == [r["train_loss"] for r in part["history"]]
    print(f"DDP 2x2 vs 1x4 after {steps} steps: {off} of {entries} weights differ by more than 1e-4")


def test_torchrun_kittiodom_train_two_gloo_processes(shards, tmp_path, capsys):
    out = tmp_path / "run"
    proc = torchrun(["-m", "kittiodom", "train", "--shards", str(shards), "--out", str(out), "--preset", "tiny",
                     "--iterations", "2", "--epochs", "1", "--batch-size", "2", "--val-shards", str(shards),
                     "--sync-bn", "--threads", "1"], tmp_path)
    assert proc.stdout.count("iteration 1: best epoch") == 1  # rank 0 reports, once
    assert json.loads(proc.stdout.strip().splitlines()[-1])["complete"] is True
    run = json.loads((out / "run.json").read_text())
    assert run["complete"] and run["world_size"] == 2 and run["sync_batchnorm"] is True
    assert [it["iteration"] for it in run["iterations"]] == [1, 2]
    assert "best_val_rte_mean" in run["iterations"][1]
    for k in (1, 2):
        assert len((out / f"iter_{k}" / "metrics.csv").read_text().splitlines()) == 2  # header, one epoch
        assert (out / f"iter_{k}" / "best.pt").is_file()
    # the run resumes only with as many processes (the batches would differ)
    assert main(["train", "--shards", str(shards), "--out", str(out), "--preset", "tiny", "--iterations", "3",
                 "--epochs", "1", "--batch-size", "2", "--resume"]) == 2
    assert "trained by 2 processes, this launch has 1" in capsys.readouterr().err


@pytest.mark.parametrize("env, message", [
    ({"RANK": "0", "WORLD_SIZE": "2"}, "torchrun environment incomplete"),
    ({"RANK": "3", "WORLD_SIZE": "2", "LOCAL_RANK": "0", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29999"},
     "RANK 3 does not fit WORLD_SIZE 2"),
])
def test_a_launch_without_the_torchrun_environment_is_one_line_and_writes_nothing(shards, tmp_path, env, message,
                                                                                  monkeypatch, capsys):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    out = tmp_path / "run"
    assert main(["train", "--shards", str(shards), "--out", str(out), "--preset", "tiny"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines
    assert "torchrun --nproc-per-node" in lines[0]
    assert not out.exists() and not list(tmp_path.glob(".run*"))
