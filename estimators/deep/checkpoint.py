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
``complete``, ``best``, ``history`` and ``rng`` (torch CPU / CUDA generator states, uint8
tensors). It holds only tensors and plain Python values (dicts, lists, tuples, str, int, float,
bool, None): :func:`save` converts NumPy scalars and arrays to those and refuses anything else, and
:func:`load` reads with ``torch.load(weights_only=True)``, which never unpickles other objects (a
file that holds one is refused with a one-line :class:`InputError`).

For inference, :func:`build_model` returns the network with batch norm folded into its weights
(:func:`~kittiodom.estimators.deep.runtime.fold_batchnorm`).
"""

from __future__ import annotations

import json
import os
import re
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kittiodom.atomic import atomic_path
from kittiodom.errors import InputError
from kittiodom.estimators.deep.config import ModelConfig
from kittiodom.estimators.deep.loss import LabelCodec, LabelStats
from kittiodom.estimators.deep.model import OdometryNet
from kittiodom.estimators.deep.runfolder import RUN_FILE, RUN_FORMAT, iteration_dir  # noqa: F401 (the run folder's names)
from kittiodom.estimators.deep.runtime import fold_batchnorm

FORMAT = "kittiodom-deep/1"

_PLAIN = (str, int, float, bool, type(None))


def plain(value: Any, where: str = "payload") -> Any:
    """``value`` as what ``torch.load(weights_only=True)`` accepts: tensors, dicts, lists, tuples and
    plain scalars; NumPy scalars become Python scalars, NumPy arrays tensors. ``TypeError`` for
    anything else (it could not be loaded back)."""
    if isinstance(value, torch.Tensor) or type(value) in _PLAIN:
        return value
    if isinstance(value, np.generic):
        return plain(value.item(), where)
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value))
    if isinstance(value, dict):
        out = OrderedDict() if isinstance(value, OrderedDict) else {}  # state dicts stay OrderedDicts
        for k, v in value.items():
            if type(k) not in _PLAIN:
                raise TypeError(f"checkpoint {where}: key {k!r} of type {type(k).__name__} is not a plain value")
            out[k] = plain(v, f"{where}[{k!r}]")
        if hasattr(value, "_metadata"):  # a module state dict's version information
            out._metadata = plain(value._metadata, f"{where}._metadata")
        return out
    if isinstance(value, (list, tuple)):
        items = [plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
        return items if isinstance(value, list) else tuple(items)
    if isinstance(value, _PLAIN):  # subclasses of plain types (e.g. an IntEnum): their plain value
        for t in (bool, int, float, str):
            if isinstance(value, t):
                return t(value)
    raise TypeError(f"checkpoint {where}: a {type(value).__module__}.{type(value).__name__} is not loadable "
                    "with weights_only=True; store tensors and plain values")


def save(path: str | os.PathLike, payload: dict[str, Any]) -> None:
    """Write a checkpoint atomically (temporary name, then rename), as plain data (:func:`plain`)."""
    payload = plain(payload)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:  # our handle: closed even when the write fails
        torch.save(payload, f)


def _refusal(exc: Exception) -> str:
    """One line for a failed ``torch.load``; never torch's advice to load with ``weights_only=False``.

    Whatever torch's wording (2.4: "Unsupported global: GLOBAL x", 2.13: "Trying to load unsupported
    GLOBAL x whose module y is blocked"), a refusal of the weights-only unpickler is an
    ``UnpicklingError`` that says "weights only" / ``weights_only``."""
    import pickle

    text = str(exc)
    unsafe = re.search(r"GLOBAL ([\w.]+)", text)
    if unsafe:
        return (f"refused: the checkpoint holds a pickled {unsafe.group(1)} object, not only tensors and plain "
                "values (it is read with weights_only=True; it is not from kittiodom, or was tampered with)")
    if isinstance(exc, pickle.UnpicklingError) or re.search(r"weights[ _]only", text, re.I):
        return ("unreadable checkpoint (not a torch file of tensors and plain values: weights_only=True cannot "
                "read it)")
    first = next((line.strip() for line in text.splitlines() if line.strip()), "")
    return f"unreadable checkpoint ({type(exc).__name__}: {first[:300]})"


def load(path: str | os.PathLike, map_location: str | torch.device = "cpu", fmt: str = FORMAT) -> dict[str, Any]:
    """Read a checkpoint; :class:`InputError` (one line, naming the file) if it is missing, unreadable,
    holds anything but tensors and plain values, or is not a ``fmt`` checkpoint of ours."""
    path = Path(path)
    if not path.is_file():
        raise InputError("checkpoint not found", path)
    try:
        with warnings.catch_warnings():  # torch's notes on a foreign file's pickle protocol: the refusal says it
            warnings.simplefilter("ignore")
            payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises assorted errors for truncated, foreign or unsafe files
        raise InputError(_refusal(exc), path) from None
    if not isinstance(payload, dict) or payload.get("format") != fmt:
        raise InputError(f"not a {fmt} checkpoint", path)
    return payload


def build_model(
    payload: dict[str, Any], device: str | torch.device = "cpu", where: object = None, fold: bool = True
) -> tuple[OdometryNet, LabelCodec]:
    """The network (eval mode, weights loaded) and label codec of a checkpoint, for inference.

    With ``fold`` (the default) batch norm is merged into the weights (:func:`fold_batchnorm`):
    the same outputs, faster, but the copy cannot be trained and its state dict differs; pass
    ``fold=False`` for the network as trained."""
    codec = LabelCodec(payload["labels"], LabelStats.from_dict(payload["stats"]))
    net = OdometryNet(ModelConfig.from_dict(payload["model_config"], where), codec.rotation_outputs)
    try:
        net.load_state_dict(payload["model"])
    except RuntimeError as exc:
        first = str(exc).splitlines()[1].strip() if len(str(exc).splitlines()) > 1 else str(exc)
        raise InputError(
            f"the checkpoint's weights do not fit this version's network (saved by kittiodom "
            f"{payload.get('version', '?')}): {first[:200]}",
            where,
        ) from None
    net = net.eval()
    if fold:
        net = fold_batchnorm(net)
    return net.to(device), codec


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
        folder = iteration_dir(run_dir, k + 1)
        last = folder / "last.pt"
        if not last.is_file():  # an exported (inference-only) run, or an iteration kept from another run,
            last = folder / "best.pt"  # keeps best.pt alone, marked complete
            if not last.is_file():
                return k
            payload = load(last)
            if not (payload.get("exported") or payload.get("kept_from")):
                return k
        else:
            payload = load(last)
        if not payload.get("complete"):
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
