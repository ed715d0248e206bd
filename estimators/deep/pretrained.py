"""Shipped trained models: ``--estimator deep:pretrained`` and their export from a run folder.

A pretrained model is an inference-only copy of a ``kittiodom train`` run folder, installed with
the package under ``kittiodom/data/pretrained/NAME/``: ``run.json``, ``MODEL_CARD.md``,
``iter_K/best.pt`` for each iteration and the fine-level refinement ``refine/refine.pt`` if any,
each checkpoint without optimizer, scheduler and RNG state (:func:`export_run`).
``deep:pretrained`` names :data:`DEFAULT`; ``deep:pretrained:NAME`` any other shipped one.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from kittiodom.atomic import atomic_dir, write_json
from kittiodom.errors import InputError
from kittiodom.estimators.deep import shipped
from kittiodom.estimators.deep.shipped import DEFAULT, PREFIX  # noqa: F401 (re-exported: the names deep:pretrained resolves)

REFINE_FILE = "refine.pt"
"""A run's fine-level refinement, ``RUN_DIR/refine/refine.pt`` (:mod:`kittiodom.estimators.deep.refine`)."""
INFERENCE_KEYS = ("format", "version", "iteration", "model_config", "train_config", "sampling", "labels", "stats",
                  "model", "loss", "epoch", "best", "history")
"""What an exported checkpoint keeps: everything inference and the model card need."""


def available() -> list[str]:
    """Names of the shipped models."""
    root = shipped.root()
    return sorted(p.name for p in root.iterdir() if (p / "run.json").is_file()) if root.is_dir() else []


is_pretrained = shipped.is_shipped
"""Whether a ``deep`` checkpoint argument names a shipped model (``pretrained[:NAME]``)."""


def resolve(spec: str) -> Path:
    """The folder of the shipped model ``pretrained`` / ``pretrained:NAME``; one-line error if unknown."""
    folder = shipped.model_dir(spec)
    if not (folder / "run.json").is_file():
        names = ", ".join(f"pretrained:{n}" for n in available()) or "none installed"
        raise InputError(f"no pretrained model {folder.name!r}; shipped: {names}")
    return folder


def run_dir(spec: str) -> Path:
    """The run folder a ``deep`` checkpoint argument names: a shipped model (``pretrained[:NAME]``,
    checked) or a path as given."""
    return resolve(spec) if is_pretrained(spec) else Path(spec)


def export_run(run_dir: str | os.PathLike, out: str | os.PathLike, iterations: int | None = None) -> Path:
    """Copy the best checkpoint of iterations 1..K of ``run_dir`` into ``out`` for inference only.

    Each ``iter_K/best.pt`` keeps :data:`INFERENCE_KEYS` and is marked ``complete`` (so the run
    reads as finished without ``last.pt``); ``run.json`` keeps the run's summary of those
    iterations; a fine-level refinement in ``RUN_DIR/refine`` comes along (its ``refine.pt``, not
    its ``last.pt``). The result loads with ``deep:OUT`` exactly as ``deep:RUN_DIR`` does.
    """
    from kittiodom.estimators.deep import checkpoint as ckpt

    run_dir, out = Path(run_dir), Path(out)
    k_max = ckpt.trained_iterations(run_dir)
    k_max = k_max if iterations is None else min(k_max, int(iterations))
    if k_max == 0:
        raise InputError("the run has no finished iteration to export", run_dir)
    run = ckpt.read_run(run_dir)
    with atomic_dir(out) as tmp:
        for k in range(1, k_max + 1):
            payload = ckpt.load(ckpt.iteration_dir(run_dir, k) / "best.pt")
            slim = {key: payload[key] for key in INFERENCE_KEYS if key in payload}
            slim["complete"] = True
            slim["exported"] = True
            ckpt.save(ckpt.iteration_dir(tmp, k) / "best.pt", slim)
            metrics = ckpt.iteration_dir(run_dir, k) / "metrics.csv"
            if metrics.is_file():
                shutil.copy2(metrics, ckpt.iteration_dir(tmp, k) / "metrics.csv")
        refine = run_dir / "refine"
        if (refine / REFINE_FILE).is_file():  # the run's fine-level refinement: its weights and record only
            (tmp / "refine").mkdir()
            for name in (REFINE_FILE, "run.json", "metrics.csv"):
                if (refine / name).is_file():
                    shutil.copy2(refine / name, tmp / "refine" / name)
        run = dict(run, iterations=[it for it in run.get("iterations", []) if it["iteration"] <= k_max])
        run["train_config"] = dict(run["train_config"], iterations=k_max)
        write_json(tmp / ckpt.RUN_FILE, run)
    return out
