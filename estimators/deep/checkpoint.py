"""Checkpoints of the deep model and trained run folders.

A run folder (``kittiodom train --out RUN_DIR``)::

    RUN_DIR/run.json              training configuration, sampling, per-iteration best figures
    RUN_DIR/iter_K/last.pt        state after the last finished epoch of iteration K (resume)
    RUN_DIR/iter_K/best.pt        state at the epoch with the best validation error
    RUN_DIR/iter_K/metrics.csv    one row per epoch

A checkpoint is a ``torch.save`` dict: ``format``, ``version`` (``kittiodom.__version__``),
``iteration``, ``model_config``, ``train_config``, ``sampling`` (the shards' manifest sampling),
``labels`` (``euler``/``tmat``), ``stats`` (normalization of this iteration's labels), ``model``,
``loss``, ``optimizer``, ``scheduler``, ``scaler`` state dicts, ``epoch`` (epochs done),
``complete``, ``best``, ``history`` and ``rng`` (torch CPU / CUDA generator states). It holds
only tensors and plain Python values, so it loads with ``weights_only=True``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from kittiodom.atomic import atomic_path
from kittiodom.errors import InputError
from kittiodom.estimators.deep.config import ModelConfig
from kittiodom.estimators.deep.loss import LabelCodec, LabelStats
from kittiodom.estimators.deep.model import OdometryNet

FORMAT = "kittiodom-deep/1"
RUN_FORMAT = "kittiodom-deep-run/1"
RUN_FILE = "run.json"


def iteration_dir(run_dir: str | os.PathLike, k: int) -> Path:
    return Path(run_dir) / f"iter_{k}"


def save(path: str | os.PathLike, payload: dict[str, Any]) -> None:
    """Write a checkpoint atomically (temporary name, then rename)."""
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint; :class:`InputError` if it is missing, unreadable or not ours."""
    path = Path(path)
    if not path.is_file():
        raise InputError("checkpoint not found", path)
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises assorted errors for truncated or foreign files
        raise InputError(f"unreadable checkpoint ({type(exc).__name__}: {exc})", path) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise InputError(f"not a {FORMAT} checkpoint", path)
    return payload


def build_model(
    payload: dict[str, Any], device: str | torch.device = "cpu", where: object = None
) -> tuple[OdometryNet, LabelCodec]:
    """The network (eval mode, weights loaded) and label codec of a checkpoint."""
    codec = LabelCodec(payload["labels"], LabelStats.from_dict(payload["stats"]))
    net = OdometryNet(ModelConfig.from_dict(payload["model_config"]), codec.rotation_outputs)
    try:
        net.load_state_dict(payload["model"])
    except RuntimeError as exc:
        first = str(exc).splitlines()[1].strip() if len(str(exc).splitlines()) > 1 else str(exc)
        raise InputError(
            f"the checkpoint's weights do not fit this version's network (saved by kittiodom "
            f"{payload.get('version', '?')}): {first[:200]}",
            where,
        ) from None
    return net.to(device).eval(), codec


def read_run(run_dir: str | os.PathLike) -> dict[str, Any]:
    """``run.json`` of a run folder; :class:`InputError` if absent or corrupt."""
    path = Path(run_dir) / RUN_FILE
    try:
        run = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("not a training run folder (no run.json)", path) from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"corrupt run summary ({exc})", path) from None
    if not isinstance(run, dict) or run.get("format") != RUN_FORMAT:
        raise InputError(f"not a {RUN_FORMAT} run summary", path)
    return run


def trained_iterations(run_dir: str | os.PathLike) -> int:
    """Number of consecutive iterations 1..K whose training finished."""
    k = 0
    while True:
        last = iteration_dir(run_dir, k + 1) / "last.pt"
        if not last.is_file() or not load(last).get("complete"):
            return k
        k += 1


def load_chain(
    run_dir: str | os.PathLike, iterations: int | None = None, device: str | torch.device = "cpu"
) -> tuple[list[tuple[OdometryNet, LabelCodec]], list[dict[str, Any]]]:
    """The best networks of iterations 1..K of a run (all finished ones when ``iterations`` is None)."""
    available = trained_iterations(run_dir)
    if available == 0:
        raise InputError("the run has no finished iteration (train it first, or --resume it)", Path(run_dir))
    k = available if iterations is None else int(iterations)
    if not 1 <= k <= available:
        raise InputError(f"iterations={k} asked, but the run has {available} finished iteration(s)", Path(run_dir))
    chain, payloads = [], []
    for i in range(1, k + 1):
        path = iteration_dir(run_dir, i) / "best.pt"
        payload = load(path)
        chain.append(build_model(payload, device, path))
        payloads.append(payload)
    return chain, payloads
