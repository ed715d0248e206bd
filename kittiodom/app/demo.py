"""The quick-start pipeline: simulate → evaluate the baselines → prepare → train → evaluate the
deep model → report, each step exactly the ``kittiodom`` command a user would type.

Every step runs in-process through :func:`kittiodom.app.cli.main` with its command line printed
first. A finished step leaves a marker ``WORK/.demo/<step>.json`` holding its command line; a
rerun skips steps whose marker matches, so an interrupted demo resumes where it stopped and
a finished one only rewrites the report.
"""

from __future__ import annotations

import importlib.util
import json
import shlex
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from kittiodom.atomic import claim_output_dir, mark_output_dir, write_text
from kittiodom.config import Field, configuration
from kittiodom.errors import KittiodomError
from kittiodom.provenance import header

MARKERS = ".demo"
OUTPUT_KIND = "demo"
"""The output-folder kind of the demo's work folder (:func:`kittiodom.atomic.claim_output_dir`)."""
STATE = "demo.json"
TRAIN_SEQUENCE, TEST_SEQUENCE = "00", "09"
BASELINES = ("identity", "constant-velocity", "icp", "kiss-icp")
DEEP = ("deep", "deep+icp")
SAMPLING = "256+128"
"""Clouds for the ``tiny`` preset: 256 non-ground + 128 ground points (its layers sample 96 + 32)."""
TRAIN_OFFSET, TEST_OFFSET = 100, 440
"""Where the two drives start in the procedural drive: different pieces (each with a 90° turn),
both already moving; the test drive also gets another world (seed + 1). 180 frames of the test
drive are about 180 m: enough 100 m segments for the devkit's drift curves."""


@configuration(frozen=False)
class DemoConfig:
    """Options of ``kittiodom demo``."""

    work: Path = Path("runs/demo")
    """Simulated data, shards, model and evaluate outputs."""
    report: Path = Path("reports/demo")
    frames: int = Field(180, ge=1)
    """Frames of each simulated drive (training and test)."""
    deep: bool = True
    """Train and evaluate the deep model (needs PyTorch)."""
    fresh: bool = False
    seed: int = 0
    workers: int = Field(2, ge=1, le=256)
    iterations: int = Field(2, ge=1)
    """Hierarchical iterations of the tiny model."""
    epochs: int = Field(2, ge=1)
    """Epochs per iteration."""


@dataclass
class Step:
    name: str
    argv: list[str]
    needs: tuple[str, ...] = ()
    """Estimators the step needs (besides its command)."""
    always: bool = False
    """Run even when an earlier run finished it (the report)."""
    outputs: tuple[Path, ...] = ()
    """What the step writes; removed before it reruns on changed inputs (not when it resumes)."""


@dataclass
class DemoResult:
    report: Path
    seconds: float
    steps: dict[str, float] = field(default_factory=dict)
    """Seconds per step that ran (skipped steps absent)."""
    skipped: list[str] = field(default_factory=list)


def torch_available() -> bool:
    return importlib.util.find_spec("torch") is not None


def plan(config: DemoConfig) -> list[Step]:
    """The demo's commands in order."""
    w, n = config.work, config.frames
    kitti, results = w / "kitti", w / "results"
    steps = [
        Step("simulate-test", ["simulate", "--out", str(kitti), "--sequence-id", TEST_SEQUENCE,
                               "--frames", f"{TEST_OFFSET}:{TEST_OFFSET + n}", "--seed", str(config.seed + 1),
                               "--workers", str(config.workers)], outputs=_sequence_files(kitti, TEST_SEQUENCE)),
        Step("evaluate-baselines", ["evaluate", *[a for e in BASELINES for a in ("--estimator", e)],
                                    "--dataset", str(kitti), "--sequences", TEST_SEQUENCE,
                                    "--out", str(results / "baselines")], needs=BASELINES,
             outputs=(results / "baselines",)),
    ]
    inputs = [str(results / "baselines")]
    if config.deep:
        steps.append(
            # the shipped model (trained on SimKITTI-v1): the paper's network alone (deep-pretrained-paper), with
            # its fine-level refinement (deep-pretrained, the default), and refined by ICP (deep+icp-pretrained)
            Step("evaluate-pretrained", ["evaluate", "--estimator", "deep:pretrained", "--param", "threads=1",
                                         "--param", "refine=none", "--label", "deep-pretrained-paper",
                                         "--estimator", "deep:pretrained", "--param", "threads=1",
                                         "--label", "deep-pretrained",
                                         "--estimator", "deep+icp:pretrained", "--param", "threads=1",
                                         "--param", "icp_input=voxel", "--dataset", str(kitti),
                                         "--sequences", TEST_SEQUENCE, "--out", str(results / "pretrained")],
                 needs=DEEP, outputs=(results / "pretrained",)))
        inputs.append(str(results / "pretrained"))
        shards, run = w / "shards", w / "tiny"  # labels: deep-tiny, deep+icp-tiny: training shown, not accuracy
        steps += [
            Step("simulate-train", ["simulate", "--out", str(kitti), "--sequence-id", TRAIN_SEQUENCE,
                                    "--frames", f"{TRAIN_OFFSET}:{TRAIN_OFFSET + n}", "--seed", str(config.seed), "--workers",
                                    str(config.workers)]),
            Step("prepare-train", ["prepare", "--dataset", str(kitti), "--sequences", TRAIN_SEQUENCE,
                                   "--sampling", SAMPLING, "--augment", "--train-sequences", TRAIN_SEQUENCE,
                                   "--out", str(shards / "train"), "--workers", str(config.workers)],
                 outputs=(shards / "train",)),
            Step("prepare-val", ["prepare", "--dataset", str(kitti), "--sequences", TEST_SEQUENCE,
                                 "--sampling", SAMPLING, "--out", str(shards / "val"),
                                 "--workers", str(config.workers)], outputs=(shards / "val",)),
            Step("train", ["train", "--shards", str(shards / "train"), "--val-shards", str(shards / "val"),
                           "--out", str(run), "--preset", "tiny", "--iterations", str(config.iterations),
                           # one torch thread: as fast for the tiny model, and no spinning when the CPUs are busy
                           "--epochs", str(config.epochs), "--threads", "1"], outputs=(run,)),
            Step("evaluate-deep", ["evaluate", "--estimator", f"deep:{run}", "--param", "threads=1",
                                   "--estimator", f"deep+icp:{run}", "--param", "threads=1",
                                   # ICP on 384 sampled points is weak; refine on the voxelized full scan
                                   "--param", "icp_input=voxel",
                                   "--dataset", str(kitti), "--sequences", TEST_SEQUENCE,
                                   "--out", str(results / "deep")], needs=DEEP, outputs=(results / "deep",)),
        ]
        inputs.append(str(results / "deep"))
    steps.append(Step("report", ["report", *inputs, "--out", str(config.report), "--title",
                                 "kittiodom demo: odometry on a simulated drive"], always=True))
    return steps


def _sequence_files(kitti: Path, seq: str) -> tuple[Path, ...]:
    return kitti / "sequences" / seq, kitti / "poses" / f"{seq}.txt"


def check_available(steps: list[Step]) -> None:
    """Fail before starting when a command or estimator the demo needs is not installed."""
    missing = []
    for cmd in dict.fromkeys(s.argv[0] for s in steps):
        if importlib.util.find_spec(f"kittiodom.app.commands.{cmd}") is None:
            missing.append(f"`kittiodom {cmd}` (module kittiodom/commands/{cmd}.py)")
    needed = [e for s in steps for e in s.needs]
    if needed:
        from kittiodom.estimators.registry import available

        have = available()
        missing += [f"estimator `{e}`" for e in dict.fromkeys(needed) if e not in have]
    if missing:
        raise KittiodomError("the demo cannot run: not installed: " + ", ".join(missing))


def _display(argv: list[str]) -> str:
    return "kittiodom " + shlex.join(argv)


def _marker(config: DemoConfig, step: Step) -> Path:
    return config.work / MARKERS / f"{step.name}.json"


def _finished_argv(config: DemoConfig, step: Step) -> list[str] | None:
    """The command line an earlier run finished this step with (``None``: never finished)."""
    try:
        return json.loads(_marker(config, step).read_text()).get("argv")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None


def _clear(step: Step, config: DemoConfig) -> None:
    """Remove a finished step's outputs and marker before it reruns on changed inputs."""
    for path in step.outputs:
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
    _marker(config, step).unlink(missing_ok=True)


def _prepare_work(config: DemoConfig) -> None:
    work = config.work
    claim_output_dir(work, OUTPUT_KIND, "--out")  # never delete what is not ours
    if config.fresh and work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    mark_output_dir(work, OUTPUT_KIND)
    state = work / STATE
    if not state.is_file():
        write_text(state, json.dumps({"provenance": header("kittiodom-demo")}))


def _run_as_typed(main, argv: list[str]) -> int:
    """``main(argv)`` with ``sys.argv`` set as if the user had typed the command, so that the
    provenance the commands record (run.json, manifest.json) names the step, not ``demo``."""
    saved = sys.argv
    sys.argv = ["kittiodom", *argv]
    try:
        return main(argv)
    finally:
        sys.argv = saved


def run_demo(config: DemoConfig, out=None) -> DemoResult:
    """Run (or resume) the demo; returns where the report is and how long each step took."""
    from kittiodom.app.cli import main

    out = out or sys.stdout
    if config.frames < 20:
        raise KittiodomError(f"--frames must be at least 20 (got {config.frames})")
    if config.deep and not torch_available():
        print("PyTorch is not installed: skipping the deep model (pip install 'kittiodom[deep]')", file=out)
        config.deep = False
    steps = plan(config)
    check_available(steps)
    _prepare_work(config)
    start = time.perf_counter()
    result = DemoResult(report=config.report / "report.html", seconds=0.0)
    upstream_ran = False  # once a step runs, every later one depends on fresh data and runs too
    for i, step in enumerate(steps, start=1):
        finished = _finished_argv(config, step)
        if not step.always and not upstream_ran and finished == step.argv:
            print(f"[{i}/{len(steps)}] {step.name}: done earlier, skipped ($ {_display(step.argv)})", file=out,
                  flush=True)
            result.skipped.append(step.name)
            continue
        if finished is not None:
            _clear(step, config)  # finished with other inputs: start it over
        argv = step.argv
        if step.name == "train" and any(p.exists() for p in step.outputs):
            argv = [*argv, "--resume"]  # interrupted earlier: continue where it stopped
        line = _display(argv)
        print(f"[{i}/{len(steps)}] {step.name}\n$ {line}", file=out, flush=True)
        t0 = time.perf_counter()
        code = _run_as_typed(main, argv)
        if code != 0:
            raise KittiodomError(f"demo step {step.name!r} failed (exit {code}): {line}; rerun `kittiodom demo` "
                                 "to resume once fixed")
        result.steps[step.name] = time.perf_counter() - t0
        upstream_ran = True
        write_text(_marker(config, step), json.dumps({"argv": step.argv, "seconds": result.steps[step.name]}))
    result.seconds = time.perf_counter() - start
    state = json.loads((config.work / STATE).read_text())
    state.setdefault("runs", []).append({"seconds": round(result.seconds, 1),
                                         "steps": {k: round(v, 1) for k, v in result.steps.items()}})
    write_text(config.work / STATE, json.dumps(state, indent=1))
    return result
