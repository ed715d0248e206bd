"""Training the fine-level refinement (``kittiodom train-refine``).

The refinement does not need the coarse network: it is trained on the true motion of each
labelled pair perturbed by a random motion of the coarse stage's error size
(:class:`RefineTrainConfig` ``perturb_*``), so it trains beside iteration 1, not after it. The loss
is the refined pose's error in natural units, one scale for the rotation and one for the
translation: ``angle(R̂ Rᵀ) / rotation_scale + ‖t̂ − t‖ / translation_scale``.

A refinement folder::

    REFINE_DIR/refine.pt       best weights (lowest validation loss), config, sampling, figures
    REFINE_DIR/last.pt         the state after the last finished epoch (``--resume``)
    REFINE_DIR/metrics.csv     one row per epoch
    REFINE_DIR/run.json        provenance, configuration, the best epoch's validation figures and
                               those of the untrained solve (uniform weights) on the same pairs
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kittiodom.atomic import claim_output_dir, mark_output_dir, output_lock, remove_leftovers, write_json
from kittiodom.errors import InputError
from kittiodom.estimators.deep import checkpoint as ckpt
from kittiodom.estimators.deep.refine import BEST, FORMAT, RefineConfig, Refiner, se3_exp_left
from kittiodom.estimators.deep.runtime import keep_freed_memory
from kittiodom.estimators.deep.train_common import (
    close_epoch,
    data_loader,
    diverged,
    open_shards,
    rng_state,
    set_rng_state,
    write_metrics,
)
from kittiodom.progress import progress
from kittiodom.shards import same_content

KIND = "train-refine"
LAST = "last.pt"


@dataclass(frozen=True)
class RefineTrainConfig:
    """How the refinement is trained (defaults: the shipped refinement's)."""

    epochs: int = 3
    batch_size: int = 8
    lr: float = 1e-3
    seed: int = 0
    pairs_per_epoch: int = 0
    """Pairs drawn per epoch (0: every pair once)."""
    val_pairs: int = 256
    """Validation pairs (the first ones of the validation shards, each with one fixed perturbation)."""
    perturb_rotation_deg: float = 0.35
    """Standard deviation of each perturbation angle about the vertical (yaw), degrees; roll and pitch get a third."""
    perturb_translation_m: float = 0.12
    """Standard deviation of the forward perturbation, metres; sideways a half, vertical a quarter."""
    rotation_scale_deg: float = 0.05
    """Loss scale of the rotation error, degrees."""
    translation_scale_m: float = 0.02
    """Loss scale of the translation error, metres."""

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "val_pairs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be ≥ 1")
        if self.pairs_per_epoch < 0 or self.seed < 0:
            raise ValueError("pairs_per_epoch and seed must be ≥ 0")
        for name in ("lr", "perturb_rotation_deg", "perturb_translation_m", "rotation_scale_deg",
                     "translation_scale_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")

    def to_dict(self) -> dict:
        return asdict(self)


def refine_configs(values: dict[str, Any]) -> tuple[RefineConfig, RefineTrainConfig]:
    """Split ``KEY=VALUE`` parameters into the refinement's and the training's; one-line
    :class:`InputError` for an unknown key or a bad value."""
    model_keys = {f.name: f.type for f in fields(RefineConfig)}
    train_keys = {f.name: f.type for f in fields(RefineTrainConfig)}
    model: dict[str, Any] = {}
    train: dict[str, Any] = {}
    for key, raw in values.items():
        if key in model_keys:
            target, kind = model, model_keys[key]
        elif key in train_keys:
            target, kind = train, train_keys[key]
        else:
            known = ", ".join(sorted({*model_keys, *train_keys}))
            raise InputError(f"unknown train-refine parameter {key!r} (known: {known})")
        try:
            target[key] = int(raw) if kind == "int" else float(raw)
        except (TypeError, ValueError):
            raise InputError(f"{key}={raw!r}: expected {'an integer' if kind == 'int' else 'a number'}") from None
    try:
        return RefineConfig(**model), RefineTrainConfig(**train)
    except ValueError as exc:
        raise InputError(str(exc)) from None


def perturbation(n: int, config: RefineTrainConfig, generator: torch.Generator) -> torch.Tensor:
    """(n, 4, 4) random motions of the coarse stage's error size (velodyne frame: x forward, z up)."""
    r = math.radians(config.perturb_rotation_deg) * torch.tensor([1 / 3, 1 / 3, 1.0], dtype=torch.float64)
    t = config.perturb_translation_m * torch.tensor([1.0, 0.5, 0.25], dtype=torch.float64)
    xi = torch.randn(n, 6, generator=generator, dtype=torch.float64) * torch.cat([r, t])
    return se3_exp_left(xi)


def pose_errors(T: torch.Tensor, truth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation error (radians, from the chordal distance, smooth at 0) and translation error (m)."""
    R = T[:, :3, :3] @ truth[:, :3, :3].transpose(1, 2)
    chord = (R - torch.eye(3, dtype=T.dtype, device=T.device)).flatten(1).square().sum(-1)
    angle = 2 * torch.asin((chord + 1e-14).sqrt().clamp(max=2 * math.sqrt(2) - 1e-6) / (2 * math.sqrt(2)))
    trans = ((T[:, :3, 3] - truth[:, :3, 3]).square().sum(-1) + 1e-14).sqrt()
    return angle, trans


def motion_pairs(ds):
    """The shards' pairs as a torch dataset, each once, without the identity pairs of ``prepare
    --augment`` (a frame against itself teaches the refinement nothing), so that augmented and plain
    shards of the same frames train the same refinement."""
    from torch.utils.data import Subset

    from kittiodom.estimators.deep.torch_pairs import TorchPairs

    keep = np.flatnonzero(~np.asarray(ds.pair_table["identity"], dtype=bool))
    if len(keep) == 0:
        raise InputError("the shards hold only identity pairs: the refinement trains on consecutive frames", ds.dir)
    return Subset(TorchPairs(ds, expand_repeats=False), keep.tolist())


def _clouds(batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    src = torch.cat([batch["source_nonground"], batch["source_ground"]], 1)
    tgt = torch.cat([batch["target_nonground"], batch["target_ground"]], 1)
    return src, tgt, batch["T"].to(torch.float64)


def _loss(model: Refiner, batch: dict, start: torch.Tensor, config: RefineTrainConfig, weights: str = "learned"):
    src, tgt, truth = _clouds(batch)
    out = model(src, tgt, (start @ truth).to(src.dtype), weights=weights)
    angle, trans = pose_errors(out.T.to(torch.float64), truth)
    loss = angle / math.radians(config.rotation_scale_deg) + trans / config.translation_scale_m
    return loss.mean(), angle, trans, out.ok


@torch.no_grad()
def validate(model: Refiner, pairs, config: RefineTrainConfig, weights: str = "learned") -> dict[str, float]:
    """Mean rotation (°) and translation (m) errors after refining each validation pair from its
    fixed perturbation, the failed share, and the loss."""
    loader = data_loader(motion_pairs(pairs), config.batch_size, None, 0)
    generator = torch.Generator().manual_seed(12345)
    angles, trans, oks, losses, starts = [], [], [], [], []
    seen = 0
    for batch in loader:
        if seen >= config.val_pairs:
            break
        batch = {k: (v[: config.val_pairs - seen] if torch.is_tensor(v) else v) for k, v in batch.items()}
        n = len(batch["T"])
        start = perturbation(n, config, generator)
        loss, a, t, ok = _loss(model, batch, start, config, weights)
        angles.append(a), trans.append(t), oks.append(ok), losses.append(float(loss) * n)
        starts.append(torch.stack(pose_errors(start @ batch["T"].double(), batch["T"].double()), 1))
        seen += n
    a, t, ok, s = torch.cat(angles), torch.cat(trans), torch.cat(oks), torch.cat(starts)
    return {"val_error": sum(losses) / seen, "val_rotation_deg": float(torch.rad2deg(a).mean()),
            "val_translation_m": float(t.mean()), "val_failed": float((~ok).double().mean()), "val_pairs": seen,
            "val_start_rotation_deg": float(torch.rad2deg(s[:, 0]).mean()), "val_start_translation_m": float(s[:, 1].mean())}


def _data_record(ds, val) -> dict:
    """What identifies the training and validation pairs (:meth:`~kittiodom.shards.ShardDataset.content_record`
    of each, the validation one's entries prefixed ``val_``), checked on resume."""
    return {**ds.content_record(), **{f"val_{k}": v for k, v in val.content_record().items()}}


def train_refine(shards: str | Path, out: str | Path, config: RefineConfig, train: RefineTrainConfig,
                 val_shards: str | Path | None = None, resume: bool = False, show_progress: bool = True,
                 command: list[str] | None = None) -> dict[str, Any]:
    """Train a refinement on ``shards`` into ``out`` (see the module docstring); returns the summary
    written to ``run.json``. ``resume`` continues the run in ``out`` exactly (same settings)."""
    from kittiodom import provenance

    out = Path(out)
    with output_lock(out):
        owned = claim_output_dir(out, KIND, inputs=[shards, val_shards])
        if resume and not (out / LAST).is_file():
            raise InputError("--resume: no refinement run to continue (no last.pt)", out)
        if owned and not resume:
            raise InputError("--out: holds a train-refine run; add --resume to continue it or choose another folder",
                             out)
        ds = open_shards(shards)
        val = open_shards(val_shards, "--val-shards") if val_shards is not None else ds
        torch.manual_seed(train.seed)
        keep_freed_memory()  # the refinement trains on CPU
        model = Refiner(config)
        optimizer = torch.optim.Adam(model.parameters(), lr=train.lr)
        history: list[dict] = []
        best = {"epoch": 0, "score": math.inf}
        start_epoch = 0
        if resume:
            state = ckpt.load(out / LAST, fmt=FORMAT)
            def same(d: dict) -> dict:  # more epochs may be asked for: the run goes on
                return {k: v for k, v in d.items() if k != "epochs"}

            if state["config"] != config.to_dict() or same(state["train_config"]) != same(train.to_dict()):
                raise InputError("--resume: the settings differ from the run's (give the same parameters; only "
                                 "--epochs may grow)", out / LAST)
            if train.epochs < int(state["epoch"]):
                raise InputError(f"--resume: the run has done {state['epoch']} epochs, more than --epochs {train.epochs}",
                                 out / LAST)
            if not same_content(state.get("data"), _data_record(ds, val)):
                raise InputError("--resume: these shards are not the ones the run trained on (other pairs or labels)",
                                 out / LAST)
            model.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
            history, best, start_epoch = list(state["history"]), dict(state["best"]), int(state["epoch"])
            set_rng_state(state["rng"], torch.device("cpu"))
        out.mkdir(parents=True, exist_ok=True)
        mark_output_dir(out, KIND)
        remove_leftovers(out)  # a killed run's temporary files (under the output lock: none is a live run's)
        untrained = validate(Refiner(config), val, train, weights="uniform")
        data = motion_pairs(ds)
        payload_base = {"format": FORMAT, "config": config.to_dict(), "train_config": train.to_dict(),
                        "data": _data_record(ds, val),
                        "sampling": dict(ds.sampling), "shards": str(shards),  # as given: no machine's absolute path
                        "val_shards": None if val_shards is None else str(val_shards)}
        for epoch in range(start_epoch + 1, train.epochs + 1):
            t0 = time.perf_counter()
            loader = data_loader(data, train.batch_size, train.seed * 1000 + epoch, 0)
            generator = torch.Generator().manual_seed(train.seed * 1000 + epoch)
            limit = train.pairs_per_epoch or len(data)
            total, seen = 0.0, 0
            model.train()
            bar = progress(loader, desc=f"train-refine epoch {epoch}/{train.epochs}", unit="batch",
                           total=math.ceil(min(limit, len(data)) / train.batch_size)) if show_progress else loader
            for batch in bar:
                if seen >= limit:
                    break
                start = perturbation(len(batch["T"]), train, generator)
                loss, *_ = _loss(model, batch, start, train)
                if not torch.isfinite(loss):
                    names = [ds.pair_name(int(i)) for i in batch["index"]]
                    raise diverged(f"train-refine epoch {epoch}", loss, names, train.lr, "pairs")
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                total += float(loss.detach()) * len(batch["T"])
                seen += len(batch["T"])
            model.eval()
            row = {"epoch": epoch, "train_loss": total / max(seen, 1), **validate(model, val, train)}
            best, improved = close_epoch(history, row, t0, row["train_loss"], best)
            state = {**payload_base, "model": model.state_dict(), "epoch": epoch, "history": history, "best": best}
            if improved:
                ckpt.save(out / BEST, {**state, "validation": row, "untrained": untrained})
            ckpt.save(out / LAST, {**state, "optimizer": optimizer.state_dict(), "rng": rng_state(torch.device("cpu"))})
            write_metrics(out / "metrics.csv", history, list(row))
        best_row = next(r for r in history if r["epoch"] == best["epoch"])
        summary = {"provenance": provenance.header("kittiodom-train-refine", command), "config": config.to_dict(),
                   "train_config": train.to_dict(), "sampling": dict(ds.sampling), "best_epoch": best["epoch"],
                   "validation": best_row,
                   "untrained": untrained, "complete": len(history) == train.epochs,
                   "parameters": int(sum(p.numel() for p in model.parameters()))}
        write_json(out / "run.json", summary)
        return summary
