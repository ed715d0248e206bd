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

import csv
import io
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from kittiodom import __version__
from kittiodom.atomic import claim_output_dir, discard_if_unused, mark_output_dir, output_lock, write_json, write_text
from kittiodom.errors import InputError, KittiodomError
from kittiodom.estimators.deep import checkpoint as ckpt
from kittiodom.estimators.deep.augment import augmentation_rng, random_motions
from kittiodom.estimators.deep.config import ModelConfig, TrainConfig, preset, without_retired
from kittiodom.estimators.deep.loss import LabelCodec, LabelStats, UncertaintyLoss, ohem_fraction
from kittiodom.estimators.deep.model import OdometryNet
from kittiodom.labels import relative_errors, residual
from kittiodom.progress import progress

Chain = list[tuple[OdometryNet, LabelCodec]]
METRIC_FIELDS = (
    "epoch", "train_loss", "train_error", "val_error", "val_rte_mean", "val_rte_rmse", "val_rre_mean",
    "val_rre_rmse", "lr", "ohem_fraction", "w", "seconds",
)


def resolve_device(name: str) -> torch.device:
    """``cpu`` or ``cuda[:N]``; :class:`KittiodomError` when CUDA is asked for but unavailable."""
    if name == "cpu":
        return torch.device("cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise KittiodomError(
                f"--device {name}: CUDA is not available (torch {torch.__version__}, "
                f"built with CUDA {torch.version.cuda or 'none'}); use --device cpu"
            )
        return torch.device(name)
    raise InputError(f"unknown device {name!r} (cpu or cuda)")


def open_shards(path: str | Path, role: str = "--shards"):
    """A labelled :class:`~kittiodom.shards.ShardDataset`; InputError when unusable for training."""
    from kittiodom.shards import MANIFEST, ShardDataset

    ds = ShardDataset(path)
    if len(ds) == 0:
        raise InputError(f"{role}: the shards hold no pairs", Path(path) / MANIFEST)
    if not ds.has_labels:
        raise InputError(
            f"{role}: the shards have pairs without ground-truth labels (prepared from sequences without poses); "
            "training needs labelled pairs",
            Path(path) / MANIFEST,
        )
    return ds


OUTPUT_KIND = "train"
"""The output-folder kind of a training run (:func:`kittiodom.atomic.claim_output_dir`)."""


def _is_training_run(folder: Path) -> bool:
    """A run written before output folders were marked: its own ``run.json``."""
    try:
        return (folder / ckpt.RUN_FILE).is_file() and bool(ckpt.read_run(folder))
    except InputError:
        return False


def _before_first_epoch(path: Path) -> bool:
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


def _differing(saved: dict, wanted: dict, where: Path) -> list[str]:
    """Training settings that differ between a saved configuration and a wanted one, but for
    :data:`RESUME_IGNORED`. A setting either lacks (a run or checkpoint written before the setting
    existed) counts as its default, which is what that run trained with."""
    defaults = TrainConfig().to_dict()
    saved = without_retired(saved, "training configuration", where)
    out = []
    for key in sorted(set(saved) | set(wanted)):
        if key in RESUME_IGNORED:
            continue
        old = saved[key] if key in saved else defaults.get(key)
        new = wanted[key] if key in wanted else defaults.get(key)
        if _plain(old) != _plain(new):
            out.append(key)
    return out


def check_checkpoint(payload: dict, k: int, run: dict, path: Path) -> None:
    """Refuse a checkpoint in ``iter_K`` of a run folder that is not this run's iteration ``k``: one of
    another iteration, preset, sampling or training configuration (a file copied in from elsewhere)."""
    payload = {key: _plain(payload.get(key)) for key in ("iteration", "model_config", "sampling", "train_config")}
    run = {key: _plain(run.get(key)) for key in ("model_config", "sampling", "train_config")}
    for record, where in ((payload, path), (run, path.parent.parent / ckpt.RUN_FILE)):
        record["model_config"] = without_retired(record["model_config"] or {}, "model configuration", where)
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
    differing = _differing(saved, wanted, path)
    if differing:
        key = differing[0]
        raise InputError(f"cannot resume: the checkpoint has {key} = {saved.get(key)!r}, the run "
                         f"{wanted.get(key)!r} (a checkpoint of another run?)", path)


def diverged(desc: str, loss: torch.Tensor, names: Sequence[str], lr: float, what: str, hint: str = "") -> KittiodomError:
    """The one-line error for a non-finite training loss: where (``desc``), the value, the examples
    of the batch (``what``, the first 8 ``names``) and what to do; the last finished epoch stays
    resumable."""
    shown = ", ".join(names[:8]) + (f" and {len(names) - 8} more" if len(names) > 8 else "")
    return KittiodomError(f"{desc}: the training loss is {float(loss.detach())} on {what} {shown} "
                          f"(diverged: lower --lr (now {lr:g}){hint}); the last finished epoch is kept for --resume")


def move_points(P: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply transforms (B, 4, 4) to clouds (B, N, 3): ``x' = R x + t``."""
    P = P.to(points.dtype)
    return points @ P[:, :3, :3].transpose(1, 2) + P[:, :3, 3].unsqueeze(1)


def _batch_clouds(batch: dict, device: torch.device, prior: np.ndarray | None):
    clouds = [batch[k].to(device, non_blocking=True) for k in
              ("source_nonground", "source_ground", "target_nonground", "target_ground")]
    if prior is not None:
        P = torch.from_numpy(prior).to(device)
        clouds[0], clouds[1] = move_points(P, clouds[0]), move_points(P, clouds[1])
    return clouds


@torch.no_grad()
def predict(chain: Chain, clouds: Sequence[torch.Tensor], prior: np.ndarray | None = None) -> np.ndarray:
    """Compose the chain's estimates for one batch: ``T̂_K ⋯ T̂_1 · prior`` (B, 4, 4) float64.

    ``clouds`` are (source non-ground, source ground, target non-ground, target ground) on the
    chain's device; each network sees the source moved by the product so far.
    """
    B = clouds[0].shape[0]
    P = np.broadcast_to(np.eye(4), (B, 4, 4)).copy() if prior is None else np.asarray(prior, dtype=np.float64)
    for net, codec in chain:
        device = clouds[0].device
        Pt = torch.from_numpy(P).to(device)
        rot, trans = net(move_points(Pt, clouds[0]), move_points(Pt, clouds[1]), clouds[2], clouds[3])
        P = codec.decode(rot.float().cpu().numpy(), trans.float().cpu().numpy()) @ P
    return P


def _loader(dataset, batch_size: int, shuffle_seed: int | None, workers: int) -> DataLoader:
    generator = None
    if shuffle_seed is not None:
        generator = torch.Generator().manual_seed(shuffle_seed)
    return DataLoader(
        dataset, batch_size=batch_size, shuffle=shuffle_seed is not None, generator=generator,
        num_workers=workers, drop_last=False,
    )


def chain_priors(
    chain: Chain, ds, batch_size: int, device: torch.device, workers: int, desc: str, show: bool = True
) -> np.ndarray:
    """``T̂_K ⋯ T̂_1`` for every pair of ``ds`` (len, 4, 4); identities for an empty chain."""
    from kittiodom.estimators.deep.torch_pairs import TorchPairs

    out = np.broadcast_to(np.eye(4), (len(ds), 4, 4)).copy()
    if not chain:
        return out
    pairs = TorchPairs(ds, expand_repeats=False)
    loader = _loader(pairs, batch_size, None, workers)
    for batch in progress(loader, desc, unit="batch") if show else loader:
        out[batch["index"].numpy()] = predict(chain, _batch_clouds(batch, device, None))
    return out


def _rng_state(device: torch.device) -> dict:
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["torch"].cpu())  # map_location may have moved it
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


def write_metrics(path: Path, history: list[dict], fields: Sequence[str] = METRIC_FIELDS) -> None:
    """``metrics.csv``: one row per epoch of ``history``, columns ``fields`` (lists as JSON), atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    for row in history:
        w.writerow({k: (json.dumps(v) if isinstance(v, list) else v) for k, v in row.items()})
    write_text(path, buf.getvalue())


def _tensorboard(log_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(log_dir))


def _compare_configs(saved: dict, wanted: dict, where: Path) -> None:
    differing = _differing(saved, wanted, where)  # more (or fewer) iterations may be asked on resume
    if differing:
        key = differing[0]
        raise InputError(
            f"cannot resume: {key} is {saved.get(key)!r} in the run but {wanted.get(key)!r} was asked", where
        )


def _summary_row(history: list[dict], best_epoch: int | None) -> dict:
    rows = [r for r in history if r["epoch"] == best_epoch]
    return dict(rows[0]) if rows else {}


class Trainer:
    """Trains all iterations of one run folder (see the module docstring)."""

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
        ddp=None,
    ):
        """``stop_after``: leave after that many epochs in this invocation, as if interrupted (a job
        limited in time; ``--resume`` continues exactly). ``ddp``: this process's rank in a torchrun
        job (:class:`kittiodom.estimators.deep.distributed.Ddp`); None for a single process."""
        self.config = config
        self.out = Path(out)
        self.ddp = ddp
        self.main = ddp is None or ddp.main
        self.device = resolve_device(config.device)
        if ddp is not None:
            self.device = ddp.device(self.device)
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
        self.shards_path, self.val_path = str(Path(shards).resolve()), (
            str(Path(val_shards).resolve()) if val_shards is not None else None
        )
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
        run_file = self.out / ckpt.RUN_FILE
        claim_output_dir(self.out, OUTPUT_KIND, "--out", legacy=_is_training_run)
        stale = run_file.exists() and not _has_progress(self.out)
        if stale and self.main:
            run_file.unlink(missing_ok=True)  # a run that failed before finishing any epoch holds nothing to resume or keep
        self._fresh = stale or not run_file.exists()
        if not self._fresh:
            if not resume:
                raise InputError("a training run already exists here; pass --resume to continue it", self.out)
            run = ckpt.read_run(self.out)
            _compare_configs(run["train_config"], self.config.to_dict(), run_file)
            if ModelConfig.from_dict(run["model_config"], run_file) != self.model_config:
                raise InputError(
                    f"cannot resume: the run's model configuration ({run['model_config']['name']!r}) differs from the "
                    f"requested preset {self.model_config.name!r}",
                    run_file,
                )
            if run["sampling"] != self.sampling:
                raise InputError(
                    f"cannot resume: the run was trained on sampling {run['sampling'].get('name')!r}, the shards are "
                    f"sampled as {self.sampling.get('name')!r}",
                    run_file,
                )
            world = self.ddp.world if self.ddp is not None else 1
            if run.get("world_size", 1) != world:
                raise InputError(f"cannot resume exactly: the run was trained by {run.get('world_size', 1)} "
                                 f"processes, this launch has {world} (the batches would differ)", run_file)
            run["train_config"] = without_retired(run["train_config"], "training configuration", run_file)
            run["model_config"] = without_retired(run["model_config"], "model configuration", run_file)
            if run["train_config"]["iterations"] != self.config.iterations:
                run["train_config"]["iterations"] = self.config.iterations
                run["complete"] = False
            self.summary = run
        else:
            self.summary = {
                "format": ckpt.RUN_FORMAT,
                "version": __version__,
                "train_config": self.config.to_dict(),
                "model_config": self.model_config.to_dict(),
                "sampling": self.sampling,
                "shards": self.shards_path,
                "val_shards": self.val_path,
                "train_sequences": sorted(set(self.ds.pair_table["sequence"].astype(str))),
                "iterations": [],
                "complete": False,
            }
            if self.ddp is not None:
                self.summary.update(world_size=self.ddp.world, sync_batchnorm=self.ddp.sync_batchnorm)
            if self.ddp is None:
                self.create_out()

    def create_out(self) -> None:
        """Create and mark a fresh run folder (rank 0; a torchrun job calls it once every rank has
        checked the folder)."""
        if self._fresh and self.main:
            self.out.mkdir(parents=True, exist_ok=True)
            mark_output_dir(self.out, OUTPUT_KIND)
            self._write_summary()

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
            if self.ddp is not None:
                self.ddp.barrier()  # rank 0 has written best.pt
            best_path = ckpt.iteration_dir(self.out, k) / "best.pt"
            payload = ckpt.load(best_path)
            if k <= self.config.keep_iterations:
                if payload.get("iteration") != k or not payload.get("kept_from"):
                    raise InputError(f"not iteration {k} kept from the kept run (a file copied in?)", best_path)
            else:
                check_checkpoint(payload, k, self.summary, best_path)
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
        payload = ckpt.load(source)
        if payload.get("iteration") != k:
            raise InputError(f"the kept checkpoint is of iteration {payload.get('iteration')!r}, not {k}",
                             source)
        if not (it_dir / "best.pt").is_file():
            for key in ("optimizer", "scheduler", "scaler", "rng", "rng_ranks"):
                payload.pop(key, None)
            payload.update(complete=True, kept_from=str(source.resolve()))
            it_dir.mkdir(parents=True, exist_ok=True)
            if (source.parent / "metrics.csv").is_file():
                write_text(it_dir / "metrics.csv", (source.parent / "metrics.csv").read_text())
            ckpt.save(it_dir / "best.pt", payload)
        entries = [e for e in ckpt.read_run(self.keep_dir).get("iterations", []) if e.get("iteration") == k]
        entry = dict(entries[0]) if entries else {"iteration": k, "stats": payload.get("stats")}
        entry["kept_from"] = str(source.resolve())
        its = [e for e in self.summary["iterations"] if e["iteration"] != k] + [entry]
        self.summary["iterations"] = sorted(its, key=lambda e: e["iteration"])
        self._write_summary()

    def _train_iteration(self, k: int, chain: Chain) -> bool:
        cfg = self.config
        it_dir = ckpt.iteration_dir(self.out, k)
        last_path = it_dir / "last.pt"
        state = ckpt.load(last_path, self.device) if last_path.is_file() else None
        if state is not None:
            check_checkpoint(state, k, self.summary, last_path)
            # last.pt is the commit point of an epoch: the record (metrics.csv, run.json) is rebuilt
            # from it, so a kill between the files cannot leave them disagreeing
            write_metrics(it_dir / "metrics.csv", list(state["history"]))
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
            stats = LabelStats.from_dict(self.ds.label_stats)
        else:
            stats = LabelStats.of(residual(labels, [train_priors]))
        codec = LabelCodec(cfg.labels, stats)

        torch.manual_seed(cfg.seed * 1000 + k)
        net = OdometryNet(self.model_config, codec.rotation_outputs).to(self.device)
        if self.ddp is not None:
            net = self.ddp.prepare_net(net)
            self.ddp.reseed(cfg.seed * 1000 + k)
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
            _set_rng_state(state["rng_ranks"][self.ddp.rank] if self.ddp is not None else state["rng"], self.device)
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
        writer = _tensorboard(it_dir / "tensorboard") if self.main else None
        model = self.ddp.wrap(net, self.device) if self.ddp is not None else net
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
                if self.ddp is not None:
                    loader = self.ddp.loader(train_set, bs, shuffle_seed, workers)
                else:
                    loader = _loader(train_set, bs, shuffle_seed, workers)
                motions = None
                if cfg.augment > 0.0:
                    motions = (augmentation_rng(cfg.seed, k, epoch), stats.std, cfg.augment)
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
                if val_set is not None and self.ddp is not None:
                    row.update(self.ddp.on_main(lambda: self._validate(net, chain, codec, val_set, val_priors, k)))
                elif val_set is not None:
                    row.update(self._validate(net, chain, codec, val_set, val_priors, k))
                row["seconds"] = round(time.perf_counter() - t0, 3)
                history.append(row)
                score = row.get("val_error", train_error)
                improved = score < best["score"]
                if improved:
                    best = {"epoch": epoch + 1, "score": float(score)}
                payload = dict(
                    base, model=net.state_dict(), loss=criterion.state_dict(), optimizer=optimizer.state_dict(),
                    scheduler=scheduler.state_dict(), scaler=scaler.state_dict(), epoch=epoch + 1,
                    complete=epoch + 1 == cfg.epochs, best=best, history=history, rng=_rng_state(self.device),
                )
                if self.ddp is not None:
                    payload.update(rng_ranks=self.ddp.rng_states(payload["rng"]), world_size=self.ddp.world)
                if improved and self.main:
                    ckpt.save(it_dir / "best.pt", payload)
                if self.main:
                    ckpt.save(last_path, payload)
                    write_metrics(it_dir / "metrics.csv", history)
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
        for batch in bar:
            idx = batch["index"].numpy()
            prior = priors[idx]
            if motions is not None:
                rng, std, scale = motions
                if self.ddp is not None:
                    prior = self.ddp.motions(rng, len(idx), std, scale) @ prior
                else:
                    prior = random_motions(rng, len(idx), std, scale) @ prior
            clouds = _batch_clouds(batch, self.device, prior)
            target = residual(labels[idx], [prior])
            rot_t, trans_t = (torch.from_numpy(a).float().to(self.device) for a in codec.encode(target))
            with torch.autocast(device_type=self.device.type, dtype=torch.float16, enabled=use_amp):
                rot, trans = net(*clouds)
            if self.ddp is not None:
                loss, error = self.ddp.loss(criterion, rot, trans, rot_t, trans_t, keep)
            else:
                loss, error = criterion(rot, trans, rot_t, trans_t, keep)
            if not bool(torch.isfinite(loss)):
                raise diverged(desc, loss, [self.ds.pair_name(int(i)) for i in idx], self.config.lr,
                               "the batch of pairs", ", or check these pairs' shards")
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            if self.ddp is not None:
                self.ddp.after_backward(criterion)
            if self.config.grad_clip:
                scaler.unscale_(optimizer)
                torch.nn.utils.clip_grad_norm_(net.parameters(), self.config.grad_clip)
            scaler.step(optimizer)
            scaler.update()
            n = len(idx)
            total_loss += float(loss.detach()) * n
            total_error += float(error.detach()) * n
            count += n
        if self.ddp is not None:
            total_loss, total_error, count = self.ddp.totals(total_loss, total_error, count)
        return total_loss / count, total_error / count

    @torch.no_grad()
    def _validate(self, net, chain: Chain, codec, val_set, priors, k: int) -> dict:
        net.eval()
        errors, rte, rre = [], [], []
        labels = self.val.labels
        for batch in _loader(val_set, self.config.batch_size, None, self.config.num_workers):
            idx = batch["index"].numpy()
            clouds = _batch_clouds(batch, self.device, priors[idx])
            rot, trans = net(*clouds)
            rot_t, trans_t = (torch.from_numpy(a).float() for a in codec.encode(residual(labels[idx], [priors[idx]])))
            errors.append(((rot.float().cpu() - rot_t).norm(dim=1) + (trans.float().cpu() - trans_t).norm(dim=1)).numpy())
            estimate = codec.decode(rot.float().cpu().numpy(), trans.float().cpu().numpy()) @ priors[idx]
            t_err, r_err = relative_errors(labels[idx], estimate)
            rte.append(t_err)
            rre.append(r_err)
        rte_a, rre_a = np.concatenate(rte), np.concatenate(rre)
        return {
            "val_error": float(np.concatenate(errors).mean()),
            "val_rte_mean": float(rte_a.mean()), "val_rte_rmse": float(np.sqrt((rte_a**2).mean())),
            "val_rre_mean": float(rre_a.mean()), "val_rre_rmse": float(np.sqrt((rre_a**2).mean())),
        }


def train(
    shards: str | Path,
    out: str | Path,
    config: TrainConfig,
    val_shards: str | Path | None = None,
    resume: bool = False,
    model_config: ModelConfig | None = None,
    stop_after: int | None = None,
    show_progress: bool = True,
    on_start: Callable[[Trainer], None] | None = None,
    ddp=None,
) -> dict:
    """Train a hierarchical run into ``out``; returns the ``run.json`` summary.

    ``ddp``: this process's rank of a torchrun job (:mod:`kittiodom.estimators.deep.distributed`,
    already started): every rank checks the inputs, rank 0 holds the ``--out`` lock and writes.
    """
    if ddp is not None:
        import contextlib

        with contextlib.ExitStack() as lock:
            ddp.agree(lambda: lock.enter_context(output_lock(Path(out), "--out")) if ddp.main else None)
            trainer = ddp.agree(lambda: Trainer(shards, out, config, val_shards, resume, model_config, stop_after,
                                                show_progress, ddp))
            ddp.agree(trainer.create_out)
            if on_start is not None:
                on_start(trainer)
            return trainer.run()
    with output_lock(Path(out), "--out"), discard_if_unused(out, _before_first_epoch):
        trainer = Trainer(shards, out, config, val_shards, resume, model_config, stop_after, show_progress)
        if on_start is not None:
            on_start(trainer)
        return trainer.run()

