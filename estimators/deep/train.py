"""Hierarchical training of the deep odometry model (``kittiodom train``).

Iteration 1 learns the label ``T_gt``. Iteration k > 1 is a fresh network trained on the
residual left by the frozen best networks of iterations 1..k−1 (``docs/conventions.md``): with
``P = T̂_{k−1} ⋯ T̂_1`` the source cloud is moved by ``P`` and the label becomes
``R = T_gt · P⁻¹``. ``P`` is computed once per iteration for every pair (eval mode), and the
residuals' own statistics normalize iteration k's labels (iteration 1 uses the shards'
``label_stats``).

Each epoch writes ``iter_K/metrics.csv``, ``iter_K/last.pt`` (everything needed for an exact
resume) and, when the validation error improved, ``iter_K/best.pt``; ``run.json`` summarizes the
run. Optimizer: Adam with a step learning-rate decay; adaptive OHEM; mixed precision on CUDA.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kittiodom import __version__
from kittiodom.atomic import discard_if_unused, output_lock, remove_leftovers, write_json, write_text
from kittiodom.errors import InputError
from kittiodom.estimators.deep import checkpoint as ckpt
from kittiodom.estimators.deep import resume as run_folder
from kittiodom.estimators.deep.augment import augmentation_rng
from kittiodom.estimators.deep.config import ModelConfig, TrainConfig, preset
from kittiodom.estimators.deep.distributed import SINGLE, Replicas
from kittiodom.estimators.deep.inference import Chain, batch_clouds, predict, resolve_device
from kittiodom.estimators.deep.loss import LabelCodec, LabelStats, UncertaintyLoss, ohem_fraction
from kittiodom.estimators.deep.model import OdometryNet
from kittiodom.estimators.deep.runfolder import METRIC_FIELDS
from kittiodom.estimators.deep.runtime import keep_freed_memory
from kittiodom.estimators.deep.train_common import (
    close_epoch,
    data_loader,
    diverged,
    open_shards,
    rng_state,
    set_rng_state,
    tensorboard,
    write_metrics,
)
from kittiodom.estimators.deep.validation import displacement_errors, yaw_errors
from kittiodom.labels import relative_errors, residual
from kittiodom.progress import progress
from kittiodom.provenance import header
from kittiodom.shards import same_content

PROVENANCE_KIND = "kittiodom-train"
"""The ``kind`` of a training run's provenance header (``run.json``)."""


BEST_BY = {"loss": "val_error", "rre": "val_rre_mean", "rte": "val_rte_mean", "displacement": "val_displacement_mean"}
"""``TrainConfig.best_by`` → the validation column (:data:`METRIC_FIELDS`) whose lowest value picks ``best.pt``."""


def chain_priors(
    chain: Chain, ds, batch_size: int, device: torch.device, workers: int, desc: str, show: bool = True
) -> np.ndarray:
    """``T̂_K ⋯ T̂_1`` for every pair of ``ds`` (len, 4, 4); identities for an empty chain."""
    from kittiodom.estimators.deep.torch_pairs import TorchPairs

    out = np.broadcast_to(np.eye(4), (len(ds), 4, 4)).copy()
    if not chain:
        return out
    pairs = TorchPairs(ds, expand_repeats=False)
    loader = data_loader(pairs, batch_size, None, workers)
    for batch in progress(loader, desc, unit="batch") if show else loader:
        out[batch["index"].numpy()] = predict(chain, batch_clouds(batch, device, None))
    return out


def _summary_row(history: list[dict], best_epoch: int | None) -> dict:
    rows = [r for r in history if r["epoch"] == best_epoch]
    return dict(rows[0]) if rows else {}


def planner_of(net: torch.nn.Module, device: torch.device) -> Callable | None:
    """The function computing a batch's :class:`~kittiodom.estimators.deep.model.Plan` from its
    prepared ``(idx, prior, clouds)`` for ``net`` (an :class:`OdometryNet`, or DDP around one),
    or None where planning ahead gains nothing: on CUDA the selection runs on the GPU, in the
    step's own stream."""
    if device.type != "cpu":
        return None
    module = getattr(net, "module", net)
    return lambda item: module.plan(*item[2])


def planned(items: Iterable, planner: Callable | None) -> Iterator[tuple[Any, Any]]:
    """``(item, plan)`` for each of ``items`` in order, ``planner(item)`` (or None without a
    planner) computed in a background thread one item ahead: the next batch's index selection
    (KD-trees, FPS) runs while this batch's step does, on another core. The items are drawn in
    the same order as without planning, so random draws made while preparing them are the same."""
    if planner is None:
        for item in items:
            yield item, None
        return
    with ThreadPoolExecutor(1, thread_name_prefix="kittiodom-plan") as pool:
        it = iter(items)
        current = next(it, _END)
        future = pool.submit(planner, current) if current is not _END else None
        while current is not _END:
            following = next(it, _END)
            ahead = pool.submit(planner, following) if following is not _END else None
            yield current, future.result()
            current, future = following, ahead


_END = object()


class Trainer:
    """Trains all iterations of one run folder (see the module docstring)."""

    plan_ahead = True
    """Compute each batch's index selection one batch ahead in a background thread (CPU); the
    weights are bit-identical either way (tested)."""

    keep_memory = True
    """On CPU, keep the memory a step frees for the next step (:func:`~kittiodom.estimators.deep.runtime.keep_freed_memory`;
    process-wide, from the first trainer on); ``bench/bench_train.py --malloc default`` turns it off."""

    def __init__(
        self,
        shards: str | Path,
        out: str | Path,
        config: TrainConfig,
        val_shards: str | Path | None = None,
        resume: bool = False,
        model_config: ModelConfig | None = None,
        stop_after: int | None = None,
        show_progress: bool = True,
        replicas: Replicas = SINGLE,
        command: list[str] | None = None,
    ):
        """``stop_after``: leave after that many epochs in this invocation, as if interrupted (a job
        limited in time; ``--resume`` continues exactly). ``replicas``: the processes training
        together (:mod:`kittiodom.estimators.deep.distributed`: this rank of a torchrun job, or
        the single process). ``command``: the command line the provenance header records (default:
        this process's)."""
        self.config = config
        self.command = command
        self.out = Path(out)
        self.replicas = replicas
        self.main = replicas.main
        self.device = replicas.device(resolve_device(config.device))
        if self.device.type == "cpu" and self.keep_memory:
            keep_freed_memory()
        self.model_config = model_config or preset(config.preset)
        self.ds = open_shards(shards)
        from kittiodom.shards import MANIFEST

        self.sampling = self.ds.manifest["sampling"]
        self.model_config.check_sampling(self.ds.sampling, Path(shards) / MANIFEST)
        self.val = None
        if val_shards is not None:
            self.val = open_shards(val_shards, "--val-shards")
            if self.val.sampling != self.ds.sampling:
                raise InputError(
                    f"--val-shards are sampled as {self.val.sampling} but --shards as {self.ds.sampling}",
                    Path(val_shards) / MANIFEST,
                )
        self.shards_path = str(shards)  # as the user gave them: a run folder records no machine's absolute paths
        self.val_path = str(val_shards) if val_shards is not None else None
        self.stop_after = stop_after
        self.epochs_run = 0
        self.show_progress = show_progress and self.main
        self.init_dir, self.init_iterations = self._init_source()
        self.keep_dir = self._keep_source()
        self._prepare_out(resume)

    def _init_source(self) -> tuple[Path | None, int]:
        """The run folder ``init_from`` names and how many of its iterations start this run's,
        checked against this run before anything is written (one-line errors)."""
        spec = self.config.init_from
        if spec is None:
            return None, 0
        src, run = self._source_run(spec, "--init-from")
        where = src / ckpt.RUN_FILE
        if run["train_config"].get("labels") != self.config.labels:
            raise InputError(f"--init-from: the run's labels are {run['train_config'].get('labels')!r}, "
                             f"this run's {self.config.labels!r}", where)
        finished = ckpt.trained_iterations(src)
        if finished == 0:
            raise InputError("--init-from: the run has no finished iteration", src)
        wanted = self.config.init_iterations or finished
        if wanted > finished:
            raise InputError(f"--param init_iterations={wanted}, but the run has {finished} finished "
                             "iteration(s)", src)
        return src, wanted

    def _keep_source(self) -> Path | None:
        """The run folder whose iterations 1..``keep_iterations`` this run keeps (``init_from``),
        checked before anything is written; None when none are kept."""
        keep = self.config.keep_iterations
        if not keep:
            return None
        src, _ = self._source_run(self.config.init_from, "--init-from")
        finished = ckpt.trained_iterations(src)
        if keep > finished:
            raise InputError(f"--param keep_iterations={keep}, but the run has {finished} finished iteration(s)", src)
        return src

    def _source_run(self, spec: str, option: str) -> tuple[Path, dict]:
        """The run folder ``spec`` names (a path or ``pretrained[:NAME]``) and its ``run.json``,
        refused in one line naming ``option`` unless it is of this run's preset and sampling."""
        from kittiodom.estimators.deep import pretrained

        src = pretrained.run_dir(spec)
        run = ckpt.read_run(src)
        where = src / ckpt.RUN_FILE
        if ModelConfig.from_dict(run["model_config"], where) != self.model_config:
            raise InputError(f"{option}: the run is of preset {run['model_config'].get('name')!r}, "
                             f"this one of {self.model_config.name!r}", where)
        if run.get("sampling") != self.sampling:
            raise InputError(f"{option}: the run was trained on sampling "
                             f"{(run.get('sampling') or {}).get('name')!r}, these shards are "
                             f"{self.sampling.get('name')!r}", where)
        return src, run

    # --- run folder -----------------------------------------------------------------------------

    def _prepare_out(self, resume: bool) -> None:
        run = run_folder.open_run(self.out, resume, self.config, self.model_config, self.sampling,
                                  self.replicas.world, self.main, inputs=[self.shards_path, self.val_path, self.init_dir])
        self._fresh = run is None
        data = {**self.ds.content_record(),
                **({f"val_{k}": v for k, v in self.val.content_record().items()} if self.val is not None else {})}
        if run is not None:
            self._check_same_shards(run, data)
            run.update(shards=self.shards_path, val_shards=self.val_path, data=data)  # where they are now
        self.summary = run if run is not None else {
            "format": ckpt.RUN_FORMAT,
            "provenance": header(PROVENANCE_KIND, self.command),
            "train_config": self.config.to_dict(),
            "model_config": self.model_config.to_dict(),
            "sampling": self.sampling,
            "shards": self.shards_path,
            "val_shards": self.val_path,
            "train_sequences": sorted(set(self.ds.pair_table["sequence"].astype(str))),
            "data": data,
            "iterations": [],
            "complete": False,
            **self.replicas.run_fields(),
        }

    def _check_same_shards(self, run: dict, data: dict) -> None:
        """Refuse, in one line naming both, to resume ``run`` on shards (or validation shards) other
        than those it was trained on (:meth:`~kittiodom.shards.ShardDataset.content_record`). A
        ``run.json`` of an older version records none: nothing to compare."""
        recorded = run.get("data")
        if recorded is None:
            return
        train_part = {k: v for k, v in recorded.items() if not k.startswith("val_")} if isinstance(recorded, dict) \
            else recorded
        if not same_content(train_part, data):
            raise InputError(f"cannot resume: these shards are not the ones the run in {self.out} was trained on "
                             f"({run.get('shards')}): other pairs, labels or sampled scans", self.shards_path)
        if not same_content(recorded, data):
            raise InputError(f"cannot resume: the run in {self.out} was validated on other shards "
                             f"({run.get('val_shards') or 'a split of its --shards'}) than these "
                             f"({self.val_path or 'a split of --shards'}); give the same --val-shards",
                             self.val_path or self.shards_path)

    def create_out(self) -> None:
        """Create and mark a fresh run folder (the main process, once every process has checked it)."""
        if self._fresh and self.main:
            run_folder.create_run(self.out, self.summary)
        if self.main:  # a killed run's temporary files (under the output lock: none is a live run's)
            for folder in (self.out, *sorted(self.out.glob("iter_*"))):
                remove_leftovers(folder)

    def _write_summary(self) -> None:
        if self.main:
            write_json(self.out / ckpt.RUN_FILE, self.summary)

    # --- training -------------------------------------------------------------------------------

    def run(self) -> dict:
        """Train every iteration (skipping finished ones); returns the run summary."""
        chain: Chain = []
        for k in range(1, self.config.iterations + 1):
            if k <= self.config.keep_iterations:
                self._keep_iteration(k)
            else:
                finished = self._train_iteration(k, chain)
                if not finished:
                    return self.summary
            self.replicas.barrier()  # the main process has written best.pt
            best_path = ckpt.iteration_dir(self.out, k) / "best.pt"
            payload = ckpt.load(best_path)
            if k <= self.config.keep_iterations:
                if payload.get("iteration") != k or not payload.get("kept_from"):
                    raise InputError(f"not iteration {k} kept from the kept run (a file copied in?)", best_path)
            else:
                run_folder.check_checkpoint(payload, k, self.summary, best_path)
            chain.append(ckpt.build_model(payload, self.device))
        self.summary["complete"] = True
        self._write_summary()
        return self.summary

    def _keep_iteration(self, k: int) -> None:
        """Copy the best network of iteration ``k`` of the kept run (``init_from``)
        into this run, as it is (``keep_iterations``); its figures are the source's."""
        it_dir = ckpt.iteration_dir(self.out, k)
        if not self.main:
            return
        source = ckpt.iteration_dir(self.keep_dir, k) / "best.pt"
        kept_from = str(ckpt.iteration_dir(self.config.init_from, k) / "best.pt")  # as the user named the run
        payload = ckpt.load(source)
        if payload.get("iteration") != k:
            raise InputError(f"the kept checkpoint is of iteration {payload.get('iteration')!r}, not {k}",
                             source)
        if not (it_dir / "best.pt").is_file():
            for key in ("optimizer", "scheduler", "scaler", "rng", "rng_ranks"):
                payload.pop(key, None)
            payload.update(complete=True, kept_from=kept_from)
            it_dir.mkdir(parents=True, exist_ok=True)
            if (source.parent / "metrics.csv").is_file():
                write_text(it_dir / "metrics.csv", (source.parent / "metrics.csv").read_text())
            ckpt.save(it_dir / "best.pt", payload)
        entries = [e for e in ckpt.read_run(self.keep_dir).get("iterations", []) if e.get("iteration") == k]
        entry = dict(entries[0]) if entries else {"iteration": k, "stats": payload.get("stats")}
        entry["kept_from"] = kept_from
        its = [e for e in self.summary["iterations"] if e["iteration"] != k] + [entry]
        self.summary["iterations"] = sorted(its, key=lambda e: e["iteration"])
        self._write_summary()

    def _train_iteration(self, k: int, chain: Chain) -> bool:
        cfg = self.config
        it_dir = ckpt.iteration_dir(self.out, k)
        last_path = it_dir / "last.pt"
        state = ckpt.load(last_path, self.device) if last_path.is_file() else None
        if state is not None:
            run_folder.check_checkpoint(state, k, self.summary, last_path)
            # last.pt is the commit point of an epoch: the record (metrics.csv, run.json) is rebuilt
            # from it, so a kill between the files cannot leave them disagreeing
            write_metrics(it_dir / "metrics.csv", list(state["history"]), METRIC_FIELDS)
            self._record(k, list(state["history"]), dict(state["best"]), LabelStats.from_dict(state["stats"]))
            if state.get("complete"):
                return True
        bs, workers = cfg.batch_size, cfg.num_workers
        show = self.show_progress
        train_priors = chain_priors(chain, self.ds, bs, self.device, workers, f"iter {k}: earlier estimates", show)
        val_priors = None
        if self.val is not None:
            val_priors = chain_priors(chain, self.val, bs, self.device, workers, f"iter {k}: earlier (val)", show)
        labels = self.ds.labels
        if k == 1:
            spread = LabelStats.from_dict(self.ds.label_stats)
        else:
            spread = LabelStats.of(residual(labels, [train_priors]))
        stats = spread.shared() if cfg.normalization == "shared" else spread
        codec = LabelCodec(cfg.labels, stats)

        torch.manual_seed(cfg.seed * 1000 + k)
        net = OdometryNet(self.model_config, codec.rotation_outputs).to(self.device)
        net = self.replicas.prepare_net(net)
        self.replicas.reseed(cfg.seed * 1000 + k)
        criterion = UncertaintyLoss(cfg.loss, codec.rotation_outputs).to(self.device)
        optimizer = torch.optim.Adam(
            list(net.parameters()) + list(criterion.parameters()), lr=cfg.lr, weight_decay=cfg.weight_decay
        )
        scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.lr_step, gamma=cfg.lr_gamma)
        use_amp = cfg.amp and self.device.type == "cuda"
        scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
        history: list[dict] = []
        best = {"epoch": None, "score": math.inf}
        start = 0
        if state is not None:
            net.load_state_dict(state["model"])
            criterion.load_state_dict(state["loss"])
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            scaler.load_state_dict(state["scaler"])
            history, best, start = list(state["history"]), dict(state["best"]), int(state["epoch"])
            set_rng_state(self.replicas.own_rng(state), self.device)
            stats = LabelStats.from_dict(state["stats"])
            codec = LabelCodec(cfg.labels, stats)
        elif k <= self.init_iterations:
            source = ckpt.iteration_dir(self.init_dir, k) / "best.pt"
            init = ckpt.load(source)
            if init.get("iteration") != k:
                raise InputError(f"--init-from: the checkpoint is of iteration {init.get('iteration')!r}, "
                                 f"not {k}", source)
            net.load_state_dict(init["model"])
            # loss weights of another loss mode (comp: 2, indiv: one per output) start afresh
            if init.get("loss") is not None and (init.get("train_config") or {}).get("loss") == cfg.loss:
                criterion.load_state_dict(init["loss"])

        from kittiodom.estimators.deep.torch_pairs import TorchPairs

        train_set = TorchPairs(self.ds, expand_repeats=True)
        val_set = TorchPairs(self.val, expand_repeats=False) if self.val is not None else None
        writer = tensorboard(it_dir / "tensorboard") if self.main else None
        model = self.replicas.wrap(net, self.device)
        base = {
            "format": ckpt.FORMAT, "version": __version__, "iteration": k,
            "model_config": self.model_config.to_dict(), "train_config": cfg.to_dict(), "sampling": self.sampling,
            "labels": cfg.labels, "stats": stats.to_dict(),
        }
        try:
            for epoch in range(start, cfg.epochs):
                if self.stop_after is not None and self.epochs_run >= self.stop_after:
                    return False
                t0 = time.perf_counter()
                keep = ohem_fraction(epoch, cfg.epochs, cfg.ohem_start, cfg.ohem_ramp)
                shuffle_seed = cfg.seed * 1_000_003 + k * 1009 + epoch
                loader = self.replicas.loader(train_set, bs, shuffle_seed, workers)
                motions = None
                if cfg.augment > 0.0:
                    motions = (augmentation_rng(cfg.seed, k, epoch), spread.std, cfg.augment)
                train_loss, train_error = self._train_epoch(
                    model, criterion, optimizer, scaler, loader, codec, labels, train_priors, keep, use_amp,
                    f"iter {k} epoch {epoch + 1}/{cfg.epochs}", motions,
                )
                row = {
                    "epoch": epoch + 1, "train_loss": train_loss, "train_error": train_error,
                    "lr": optimizer.param_groups[0]["lr"], "ohem_fraction": keep,
                    "w": [round(float(x), 6) for x in criterion.w.detach().cpu()],
                }
                scheduler.step()
                if val_set is not None:
                    row.update(self.replicas.on_main(lambda: self._validate(net, chain, codec, val_set, val_priors, k)))
                best, improved = close_epoch(history, row, t0, train_error, best, BEST_BY[cfg.best_by])
                payload = dict(
                    base, model=net.state_dict(), loss=criterion.state_dict(), optimizer=optimizer.state_dict(),
                    scheduler=scheduler.state_dict(), scaler=scaler.state_dict(), epoch=epoch + 1,
                    complete=epoch + 1 == cfg.epochs, best=best, history=history, rng=rng_state(self.device),
                )
                payload.update(self.replicas.checkpoint_fields(payload["rng"]))
                if improved and self.main:
                    ckpt.save(it_dir / "best.pt", payload)
                if self.main:
                    ckpt.save(last_path, payload)
                    write_metrics(it_dir / "metrics.csv", history, METRIC_FIELDS)
                if writer is not None:
                    for key, value in row.items():
                        if isinstance(value, (int, float)) and key != "epoch":
                            writer.add_scalar(f"iter_{k}/{key}", value, epoch + 1)
                self.epochs_run += 1
                self._record(k, history, best, stats)
        finally:
            if writer is not None:
                writer.close()
        return True

    def _record(self, k: int, history: list[dict], best: dict, stats: LabelStats) -> None:
        entry = {"iteration": k, "best_epoch": best["epoch"], "epochs_done": len(history), "stats": stats.to_dict()}
        entry.update({f"best_{key}": v for key, v in _summary_row(history, best["epoch"]).items() if key != "epoch"})
        its = [e for e in self.summary["iterations"] if e["iteration"] != k] + [entry]
        self.summary["iterations"] = sorted(its, key=lambda e: e["iteration"])
        self._write_summary()

    def _train_epoch(
        self, net, criterion, optimizer, scaler, loader, codec, labels, priors, keep, use_amp, desc, motions=None
    ) -> tuple[float, float]:
        """One epoch; ``motions`` = ``(rng, std, scale)`` augments every pair by a random rigid
        motion of the source (:mod:`kittiodom.estimators.deep.augment`), composed with its prior."""
        net.train()
        total_loss = total_error = 0.0
        count = 0
        bar = progress(loader, desc, unit="batch") if self.show_progress else loader

        def prepared():
            for batch in bar:
                idx = batch["index"].numpy()
                prior = priors[idx]
                if motions is not None:
                    rng, std, scale = motions
                    prior = self.replicas.motions(rng, len(idx), std, scale) @ prior
                yield idx, prior, batch_clouds(batch, self.device, prior)

        planner = planner_of(net, self.device) if self.plan_ahead else None
        for (idx, prior, clouds), plan in planned(prepared(), planner):
            target = residual(labels[idx], [prior])
            rot_t, trans_t = (torch.from_numpy(a).float().to(self.device) for a in codec.encode(target))
            with torch.autocast(device_type=self.device.type, dtype=torch.float16, enabled=use_amp):
                rot, trans = net(*clouds, plan=plan)
            loss, error = self.replicas.loss(criterion, rot, trans, rot_t, trans_t, keep)
            if not bool(torch.isfinite(loss)):
                raise diverged(desc, loss, [self.ds.pair_name(int(i)) for i in idx], self.config.lr,
                               "the batch of pairs", ", or check these pairs' shards")
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            self.replicas.after_backward(criterion)
            if self.config.grad_clip:
                scaler.unscale_(optimizer)
                torch.nn.utils.clip_grad_norm_(net.parameters(), self.config.grad_clip)
            scaler.step(optimizer)
            scaler.update()
            n = len(idx)
            total_loss += float(loss.detach()) * n
            total_error += float(error.detach()) * n
            count += n
        total_loss, total_error, count = self.replicas.totals(total_loss, total_error, count)
        return total_loss / count, total_error / count

    @torch.no_grad()
    def _validate(self, net, chain: Chain, codec, val_set, priors, k: int) -> dict:
        net.eval()
        errors, rte, rre, yaw = [], [], [], []
        labels = self.val.labels
        for batch in data_loader(val_set, self.config.batch_size, None, self.config.num_workers):
            idx = batch["index"].numpy()
            clouds = batch_clouds(batch, self.device, priors[idx])
            rot, trans = net(*clouds)
            rot_t, trans_t = (torch.from_numpy(a).float() for a in codec.encode(residual(labels[idx], [priors[idx]])))
            errors.append(((rot.float().cpu() - rot_t).norm(dim=1) + (trans.float().cpu() - trans_t).norm(dim=1)).numpy())
            estimate = codec.decode(rot.float().cpu().numpy(), trans.float().cpu().numpy()) @ priors[idx]
            t_err, r_err = relative_errors(labels[idx], estimate)
            rte.append(t_err)
            rre.append(r_err)
            yaw.append(yaw_errors(labels[idx], estimate))
        rte_a, rre_a = np.concatenate(rte), np.concatenate(rre)
        return {
            "val_error": float(np.concatenate(errors).mean()),
            "val_rte_mean": float(rte_a.mean()), "val_rte_rmse": float(np.sqrt((rte_a**2).mean())),
            "val_rre_mean": float(rre_a.mean()), "val_rre_rmse": float(np.sqrt((rre_a**2).mean())),
            "val_yaw_mean": float(np.concatenate(yaw).mean()),
            "val_displacement_mean": float(displacement_errors(rte_a, rre_a).mean()),
        }


def train(
    shards: str | Path,
    out: str | Path,
    config: TrainConfig,
    *,
    on_start: Callable[[Trainer], None] | None = None,
    replicas: Replicas = SINGLE,
    **options: Any,
) -> dict:
    """Train a hierarchical run into ``out``; returns the ``run.json`` summary.

    ``options``: :class:`Trainer`'s (``val_shards``, ``resume``, ``model_config``, ``stop_after``,
    ``show_progress``, ``command``). ``replicas``: this process's rank of a torchrun job
    (:mod:`kittiodom.estimators.deep.distributed`, already started), or the single process: every
    rank checks the inputs, the main one holds the ``--out`` lock and writes. ``on_start`` is
    called with the trainer once the run folder is ready.
    """
    with contextlib.ExitStack() as stack:
        replicas.agree(lambda: stack.enter_context(output_lock(Path(out), "--out")) if replicas.main else None)
        if replicas.world == 1:  # a single process removes what it created if it fails before its first epoch
            stack.enter_context(discard_if_unused(out, run_folder.before_first_epoch))
        trainer = replicas.agree(lambda: Trainer(shards, out, config, replicas=replicas, **options))
        replicas.agree(trainer.create_out)
        if on_start is not None:
            on_start(trainer)
        return trainer.run()
