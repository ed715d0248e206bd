"""The run folder of a training run: claiming and marking it, and the checks before resuming it.

``kittiodom train --out RUN_DIR`` claims the folder as a training run's
(:func:`kittiodom.atomic.claim_output_dir`); :func:`open_run` reads an existing run back and
refuses, in one line, to resume it with other settings, another preset, sampling or number of
processes; :func:`check_checkpoint` refuses a checkpoint that is not this run's.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from kittiodom.atomic import claim_output_dir, mark_output_dir, write_json
from kittiodom.errors import InputError
from kittiodom.estimators.deep import checkpoint as ckpt
from kittiodom.estimators.deep.config import ModelConfig, TrainConfig, as_current

OUTPUT_KIND = "train"
"""The output-folder kind of a training run (:func:`kittiodom.atomic.claim_output_dir`)."""


def before_first_epoch(path: Path) -> bool:
    """Files of a run that failed before finishing its first epoch (nothing to resume: removed with
    the folder it created)."""
    return path.name in (ckpt.RUN_FILE, "best.pt", "metrics.csv") or "tensorboard" in path.parts


def _has_progress(out: Path) -> bool:
    """Whether a run folder holds a finished epoch (a ``last.pt``) or an iteration summary in ``run.json``."""
    if any(out.glob("iter_*/last.pt")) or any(out.glob("iter_*/best.pt")):
        return True
    try:
        return bool(ckpt.read_run(out).get("iterations"))
    except InputError:
        return True  # not ours to judge: claim_output_dir / read_run report it


RESUME_IGNORED = ("device", "num_workers", "iterations")
"""Training settings that may change on ``--resume`` (where it runs, and how many iterations in all)."""


def _plain(value: Any) -> Any:
    """``value`` as JSON reads it back: tuples (a checkpoint, a fresh config) and lists (run.json) alike."""
    return json.loads(json.dumps(value, default=str))


def differing_settings(saved: dict, wanted: dict, where: Path) -> list[str]:
    """Training settings that differ between a saved configuration and a wanted one (one either
    lacks differs), but for :data:`RESUME_IGNORED`."""
    saved = as_current(saved, "training configuration", where)
    wanted = as_current(wanted, "training configuration", where)
    keys = sorted((set(saved) | set(wanted)) - set(RESUME_IGNORED))
    return [key for key in keys if key not in saved or key not in wanted or _plain(saved[key]) != _plain(wanted[key])]


def check_checkpoint(payload: dict, k: int, run: dict, path: Path) -> None:
    """Refuse a checkpoint in ``iter_K`` of a run folder that is not this run's iteration ``k``: one of
    another iteration, preset, sampling or training configuration (a file copied in from elsewhere)."""
    payload = {key: _plain(payload.get(key)) for key in ("iteration", "model_config", "sampling", "train_config")}
    run = {key: _plain(run.get(key)) for key in ("model_config", "sampling", "train_config")}
    for record, where in ((payload, path), (run, path.parent.parent / ckpt.RUN_FILE)):
        record["model_config"] = as_current(record["model_config"] or {}, "model configuration", where)
    if payload.get("iteration") != k:
        raise InputError(f"cannot resume: the checkpoint is of iteration {payload.get('iteration')!r}, "
                         f"but it lies in the folder of iteration {k}", path)
    if payload.get("model_config") != run["model_config"]:
        name = (payload.get("model_config") or {}).get("name")
        raise InputError(f"cannot resume: the checkpoint is of preset {name!r}, the run of "
                         f"{run['model_config'].get('name')!r} (a checkpoint of another run?)", path)
    if payload.get("sampling") != run["sampling"]:
        raise InputError(f"cannot resume: the checkpoint was trained on sampling "
                         f"{(payload.get('sampling') or {}).get('name')!r}, the run on "
                         f"{run['sampling'].get('name')!r} (a checkpoint of another run?)", path)
    saved, wanted = payload.get("train_config") or {}, run["train_config"]
    differing = differing_settings(saved, wanted, path)
    if differing:
        key = differing[0]
        raise InputError(f"cannot resume: the checkpoint has {key} = {saved.get(key)!r}, the run "
                         f"{wanted.get(key)!r} (a checkpoint of another run?)", path)


def compare_configs(saved: dict, wanted: dict, where: Path) -> None:
    differing = differing_settings(saved, wanted, where)  # more (or fewer) iterations may be asked on resume
    if differing:
        key = differing[0]
        raise InputError(
            f"cannot resume: {key} is {saved.get(key)!r} in the run but {wanted.get(key)!r} was asked", where
        )


def open_run(
    out: Path, resume: bool, config: TrainConfig, model_config: ModelConfig, sampling: dict, world: int, main: bool,
    inputs: tuple | list = (),
) -> dict | None:
    """Claim ``out`` for a training run; the ``run.json`` of the run there to continue (``resume``,
    checked against this launch), or None for a fresh run. A ``run.json`` without a finished epoch
    is removed (by the ``main`` process): nothing there to resume or keep."""
    run_file = out / ckpt.RUN_FILE
    claim_output_dir(out, OUTPUT_KIND, "--out", inputs=inputs)
    stale = run_file.exists() and not _has_progress(out)
    if stale and main:
        run_file.unlink(missing_ok=True)
    if stale or not run_file.exists():
        return None
    if not resume:
        raise InputError("a training run already exists here; pass --resume to continue it", out)
    run = ckpt.read_run(out)
    compare_configs(run["train_config"], config.to_dict(), run_file)
    recorded = ModelConfig.from_dict(run["model_config"], run_file)
    if recorded != model_config:
        old, new = recorded.to_dict(), model_config.to_dict()
        changed = ", ".join(f"{k} is {old[k]!r} in the run but {new[k]!r} was asked" for k in old if old[k] != new[k])
        raise InputError(f"cannot resume: the run's model configuration differs from the requested one: {changed}",
                         run_file)
    if run["sampling"] != sampling:
        raise InputError(f"cannot resume: the run was trained on sampling {run['sampling'].get('name')!r}, the "
                         f"shards are sampled as {sampling.get('name')!r}", run_file)
    if run.get("world_size", 1) != world:
        raise InputError(f"cannot resume exactly: the run was trained by {run.get('world_size', 1)} "
                         f"processes, this launch has {world} (the batches would differ)", run_file)
    run["train_config"] = as_current(run["train_config"], "training configuration", run_file)
    run["model_config"] = as_current(run["model_config"], "model configuration", run_file)
    if run["train_config"]["iterations"] != config.iterations:  # more (or fewer) iterations may be asked
        run["train_config"]["iterations"] = config.iterations
        run["complete"] = False
    return run


def create_run(out: Path, summary: dict) -> None:
    """Create and mark a fresh run folder with its ``run.json``."""
    out.mkdir(parents=True, exist_ok=True)
    mark_output_dir(out, OUTPUT_KIND)
    write_json(out / ckpt.RUN_FILE, summary)
