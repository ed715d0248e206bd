"""Training of the temporal model (``kittiodom train-temporal``): two-stage, as the paper's.

The base (iteration 1 of a finished ``kittiodom train`` run) is frozen; its features at the chosen
level are computed once and cached (:mod:`~kittiodom.estimators.deep.temporal.features`); the
temporal network learns the last pair of each window with the registration model's loss family
(``comp`` / ``indiv`` learned uncertainty weights), adaptive OHEM, the base's label
normalization, Adam and a step learning-rate decay.

An output folder ``TEMPORAL_DIR``::

    temporal.json     configurations, base (source, weights digest), shards, per-epoch history, best epoch
    best.pt / last.pt the network at the best validation epoch / after the last epoch (exact resume);
                      both carry the base's weights, so the folder is all ``deep-temporal:DIR`` needs
    metrics.csv       one row per epoch
    cache/            the feature caches (unless ``--cache`` puts them elsewhere)
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kittiodom import __version__
from kittiodom.atomic import claim_output_dir, mark_output_dir, output_lock, read_json, write_json
from kittiodom.errors import InputError
from kittiodom.estimators.deep import checkpoint as ckpt
from kittiodom.estimators.deep.inference import resolve_device
from kittiodom.estimators.deep.loss import UncertaintyLoss, ohem_fraction
from kittiodom.estimators.deep.runfolder import TEMPORAL_METRIC_FIELDS as METRIC_FIELDS
from kittiodom.estimators.deep.temporal import features as tf
from kittiodom.estimators.deep.temporal.config import TemporalConfig, TemporalTrainConfig
from kittiodom.estimators.deep.temporal.model import TemporalNet
from kittiodom.estimators.deep.temporal.saved import FORMAT, SUMMARY
from kittiodom.estimators.deep.train_common import close_epoch, diverged, open_shards, write_metrics
from kittiodom.labels import relative_errors
from kittiodom.provenance import header

OUTPUT_KIND = "train-temporal"
PROVENANCE_KIND = "kittiodom-train-temporal"
"""The ``kind`` of a temporal run's provenance header (``temporal.json``)."""


def _check_sampling(base: tf.Base, ds, role: str) -> None:
    from kittiodom.shards import MANIFEST

    want = base.payload["sampling"]
    got = ds.manifest["sampling"]
    keys = ("name", "nonground", "ground", "split")
    if any(want.get(k) != got.get(k) for k in keys):
        raise InputError(f"{role}: the shards are sampled as {got.get('name')!r} but the base model was trained on "
                         f"{want.get('name')!r} ({want.get('nonground')}+{want.get('ground')} points); prepare them "
                         f"with --sampling {want.get('name')}", Path(ds.dir) / MANIFEST)


def _check_lengths(ds, window: int, role: str) -> None:
    from kittiodom.shards import MANIFEST

    sequences, counts = np.unique(ds.frame_sequence, return_counts=True)
    short = [f"{s} ({c} frames)" for s, c in zip(sequences, counts, strict=True) if c < window]
    if short:
        raise InputError(f"{role}: sequence {', '.join(short)} is shorter than the window of {window} frames; "
                         "use a smaller --window or longer sequences", Path(ds.dir) / MANIFEST)


class TemporalTrainer:
    """Trains one temporal model into ``out`` (see the module docstring)."""

    def __init__(self, base_spec: str, shards: str | Path, out: str | Path, config: TemporalConfig,
                 train_config: TemporalTrainConfig, val_shards: str | Path | None = None,
                 cache_dir: str | Path | None = None, resume: bool = False, show_progress: bool = True,
                 stop_after: int | None = None, command: list[str] | None = None):
        """``command``: the command line the provenance header records (default: this process's)."""
        self.config, self.tc = config, train_config
        self.command = command
        self.out = Path(out)
        self.show = show_progress
        self.stop_after = stop_after
        self.device = resolve_device(train_config.device)
        base_dir = None if str(base_spec).startswith("pretrained") else base_spec
        claim_output_dir(self.out, OUTPUT_KIND, "--out", inputs=[shards, val_shards, base_dir])
        self.base = tf.base_from_run(base_spec, self.device)
        self.ds = open_shards(shards)
        _check_sampling(self.base, self.ds, "--shards")
        _check_lengths(self.ds, config.window, "--shards")
        self.val = open_shards(val_shards, "--val-shards") if val_shards is not None else None
        if self.val is not None:
            _check_sampling(self.base, self.val, "--val-shards")
            _check_lengths(self.val, config.window, "--val-shards")
        self.cache_dir = tf.check_cache_dir(cache_dir) if cache_dir is not None else self.out / "cache"
        self.digest = tf.base_digest(self.base)
        # the shards as the user gave them: the folder records no machine's absolute paths
        self.summary = self._prepare_out(resume, str(shards), str(val_shards) if val_shards is not None else None)

    def _prepare_out(self, resume: bool, shards: str, val_shards: str | None) -> dict:
        path = self.out / SUMMARY
        wanted = {"config": self.config.to_dict(), "train_config": self.tc.to_dict(), "base_digest": self.digest,
                  "shards": shards, "val_shards": val_shards}
        if path.is_file():
            if not resume:
                raise InputError("a temporal run already exists here; pass --resume to continue it", self.out)
            summary = read_json(path, "temporal run summary")
            for key, value in wanted.items():
                saved = summary.get(key)
                if key == "train_config":  # the device may change on resume
                    saved = {k: v for k, v in (saved or {}).items() if k != "device"}
                    value = {k: v for k, v in value.items() if k != "device"}
                if key in ("shards", "val_shards") and saved is not None and value is not None:
                    saved, value = str(Path(saved).resolve()), str(Path(value).resolve())  # the same folder, as given
                if saved != json.loads(json.dumps(value)):
                    raise InputError(f"cannot resume: {key} of the run differs from what was asked", path)
            return summary
        self.out.mkdir(parents=True, exist_ok=True)
        mark_output_dir(self.out, OUTPUT_KIND)
        summary = {"format": FORMAT, "provenance": header(PROVENANCE_KIND, self.command), "base": self.base.source, **wanted,
                   "history": [], "best_epoch": None, "complete": False}
        write_json(path, summary)
        return summary

    # --- data -----------------------------------------------------------------------------------

    def _inputs(self, ds, split: str) -> tf.WindowInputs:
        path = tf.build_cache(self.base, ds, self.config.level, self.cache_dir, split, show_progress=self.show)
        return tf.WindowInputs(tf.read_cache(path), self.config.level, ds, tf.windows(ds, self.config.steps))

    # --- training -------------------------------------------------------------------------------

    def run(self) -> dict:
        cfg, tc = self.config, self.tc
        train_in = self._inputs(self.ds, "train")
        val_in = self._inputs(self.val, "val") if self.val is not None else None
        codec = self.base.codec
        torch.manual_seed(tc.seed)
        net = TemporalNet(cfg, self.base.config, codec.rotation_outputs, self.base.trainable).to(self.device)
        criterion = UncertaintyLoss(tc.loss, codec.rotation_outputs).to(self.device)
        optimizer = torch.optim.Adam(list(net.parameters()) + list(criterion.parameters()), lr=tc.lr,
                                     weight_decay=tc.weight_decay)
        scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=tc.lr_step, gamma=tc.lr_gamma)
        last_path = self.out / "last.pt"
        history: list[dict] = []
        best = {"epoch": None, "score": math.inf}
        start = 0
        if last_path.is_file():
            state = ckpt.load(last_path, self.device, fmt=FORMAT)
            net.load_state_dict(state["model"])
            criterion.load_state_dict(state["loss"])
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            history, best, start = list(state["history"]), dict(state["best"]), int(state["epoch"])
            torch.set_rng_state(state["rng"].cpu())
        labels = self.ds.labels
        base_part = {k: self.base.payload[k] for k in tf.BASE_KEYS if k in self.base.payload}
        head = {"format": FORMAT, "version": __version__, "config": cfg.to_dict(), "train_config": tc.to_dict(),
                "base": base_part, "base_source": self.base.source, "base_digest": self.digest}
        ran = 0
        for epoch in range(start, tc.epochs):
            if self.stop_after is not None and ran >= self.stop_after:
                return self.summary
            t0 = time.perf_counter()
            keep = ohem_fraction(epoch, tc.epochs, tc.ohem_start, tc.ohem_ramp)
            order = tf.epoch_order(self.ds, tc.run_length, tc.seed, epoch)
            loss, error = self._epoch(net, criterion, optimizer, train_in, labels, codec, order, keep,
                                      f"temporal epoch {epoch + 1}/{tc.epochs}")
            row = {"epoch": epoch + 1, "train_loss": loss, "train_error": error,
                   "lr": optimizer.param_groups[0]["lr"], "ohem_fraction": keep}
            scheduler.step()
            if val_in is not None:
                row.update(self._validate(net, val_in, codec))
            best, improved = close_epoch(history, row, t0, error, best)
            payload = dict(head, model=net.state_dict(), loss=criterion.state_dict(),
                           optimizer=optimizer.state_dict(), scheduler=scheduler.state_dict(), epoch=epoch + 1,
                           complete=epoch + 1 == tc.epochs, best=best, history=history, rng=torch.get_rng_state())
            if improved:
                ckpt.save(self.out / "best.pt", payload)
            ckpt.save(last_path, payload)
            write_metrics(self.out / "metrics.csv", history, METRIC_FIELDS)
            self.summary.update(history=history, best_epoch=best["epoch"], complete=epoch + 1 == tc.epochs)
            write_json(self.out / SUMMARY, self.summary)
            ran += 1
        self.summary["complete"] = True
        write_json(self.out / SUMMARY, self.summary)
        return self.summary

    def _epoch(self, net, criterion, optimizer, inputs, labels, codec, order, keep, desc) -> tuple[float, float]:
        from kittiodom.progress import progress

        net.train()
        bs = self.tc.batch_size
        starts = range(0, len(order), bs)
        total_loss = total_error = 0.0
        for s in progress(starts, desc, unit="batch") if self.show else starts:
            idx = order[s: s + bs]
            if len(idx) < 2:  # batch norm needs two examples
                continue
            rot_t, trans_t = (torch.from_numpy(a).float().to(self.device) for a in codec.encode(labels[idx]))
            rot, trans = net(inputs.batch(idx, self.device))
            loss, error = criterion(rot, trans, rot_t, trans_t, keep)
            if not bool(torch.isfinite(loss)):
                raise diverged(desc, loss, [self.ds.pair_name(int(i)) for i in idx], self.tc.lr,
                               "the windows ending at the pairs")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if self.tc.grad_clip:
                torch.nn.utils.clip_grad_norm_(net.parameters(), self.tc.grad_clip)
            optimizer.step()
            total_loss += float(loss.detach()) * len(idx)
            total_error += float(error.detach()) * len(idx)
        return total_loss / len(order), total_error / len(order)

    @torch.no_grad()
    def _validate(self, net, inputs, codec) -> dict[str, float]:
        net.eval()
        labels = self.val.labels
        errors, estimates = [], []
        n = len(self.val)
        for s in range(0, n, 64):
            idx = np.arange(s, min(n, s + 64))
            rot, trans = net(inputs.batch(idx, self.device))
            rot_t, trans_t = (torch.from_numpy(a).float() for a in codec.encode(labels[idx]))
            errors.append(((rot.cpu() - rot_t).norm(dim=1) + (trans.cpu() - trans_t).norm(dim=1)).numpy())
            estimates.append(codec.decode(rot.cpu().numpy(), trans.cpu().numpy()))
        t_err, r_err = relative_errors(labels, np.concatenate(estimates))
        return {"val_error": float(np.concatenate(errors).mean()), "val_rte_mean": float(t_err.mean()),
                "val_rre_mean": float(r_err.mean())}


def train_temporal(base_spec: str, shards: str | Path, out: str | Path, config: TemporalConfig,
                   train_config: TemporalTrainConfig, **kwargs: Any) -> dict:
    """Train a temporal model into ``out``; returns the ``temporal.json`` summary (see :class:`TemporalTrainer`)."""
    with output_lock(Path(out), "--out"):
        return TemporalTrainer(base_spec, shards, out, config, train_config, **kwargs).run()
