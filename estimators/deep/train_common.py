"""Helpers of both trainers (the hierarchical :mod:`~kittiodom.estimators.deep.train` and the
temporal one): the training shards, the loader, random states, the per-epoch record, divergence."""

from __future__ import annotations

import csv
import io
import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from kittiodom.atomic import write_text
from kittiodom.errors import InputError, KittiodomError


def open_shards(path: str | Path, role: str = "--shards"):
    """A labelled :class:`~kittiodom.shards.ShardDataset`; InputError when unusable for training."""
    from kittiodom.shards import INDEX, MANIFEST, ShardDataset
    from kittiodom.transforms import is_rigid, rigidity_error

    ds = ShardDataset(path)
    if len(ds) == 0:
        raise InputError(f"{role}: the shards hold no pairs", Path(path) / MANIFEST)
    if not ds.has_labels:
        raise InputError(
            f"{role}: the shards have pairs without ground-truth labels (prepared from sequences without poses); "
            "training needs labelled pairs",
            Path(path) / MANIFEST,
        )
    rigid = is_rigid(ds.labels)
    if not rigid.all():
        i = int(np.flatnonzero(~rigid)[0])
        raise InputError(f"{role}: the label of pair {ds.pair_name(i)} is not a rigid transform (rotation block "
                         f"{float(rigidity_error(ds.labels[i])):.2g} from orthonormal, or last row not 0 0 0 1; "
                         f"{int((~rigid).sum())} such pair(s)): edited or damaged; prepare the shards again",
                         Path(path) / INDEX)
    return ds


def diverged(desc: str, loss: torch.Tensor, names: Sequence[str], lr: float, what: str, hint: str = "") -> KittiodomError:
    """The one-line error for a non-finite training loss: where (``desc``), the value, the examples
    of the batch (``what``, the first 8 ``names``) and what to do; the last finished epoch stays
    resumable."""
    shown = ", ".join(names[:8]) + (f" and {len(names) - 8} more" if len(names) > 8 else "")
    return KittiodomError(f"{desc}: the training loss is {float(loss.detach())} on {what} {shown} "
                          f"(diverged: lower --lr (now {lr:g}){hint}); the last finished epoch is kept for --resume")


def data_loader(dataset, batch_size: int, shuffle_seed: int | None, workers: int) -> DataLoader:
    """Batches of ``dataset``: shuffled by a generator seeded with ``shuffle_seed``, in order when None."""
    generator = None
    if shuffle_seed is not None:
        generator = torch.Generator().manual_seed(shuffle_seed)
    return DataLoader(
        dataset, batch_size=batch_size, shuffle=shuffle_seed is not None, generator=generator,
        num_workers=workers, drop_last=False,
    )


def rng_state(device: torch.device) -> dict:
    """torch's CPU (and CUDA) generator states, for a checkpoint."""
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict, device: torch.device) -> None:
    """Restore the states :func:`rng_state` saved."""
    torch.set_rng_state(state["torch"].cpu())  # map_location may have moved it
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


def write_metrics(path: Path, history: list[dict], fields: Sequence[str]) -> None:
    """``metrics.csv``: one row per epoch of ``history``, columns ``fields`` (lists as JSON), atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    for row in history:
        w.writerow({k: (json.dumps(v) if isinstance(v, list) else v) for k, v in row.items()})
    write_text(path, buf.getvalue())


def tensorboard(log_dir: Path):
    """A TensorBoard writer into ``log_dir``; None when tensorboard is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(log_dir))


def close_epoch(
    history: list[dict], row: dict, t0: float, error: float, best: dict, key: str = "val_error"
) -> tuple[dict, bool]:
    """Finish an epoch's ``row``: its wall time since ``t0`` (``time.perf_counter``, s), appended to
    ``history``. Returns the best epoch so far, ``{"epoch", "score"}`` (the lowest ``row[key]``, a
    validation figure, or training ``error`` without validation), and whether it is this one."""
    row["seconds"] = round(time.perf_counter() - t0, 3)
    history.append(row)
    score = row.get(key, error)
    if score < best["score"]:
        return {"epoch": row["epoch"], "score": float(score)}, True
    return best, False
