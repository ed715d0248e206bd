"""Distributed data-parallel training under ``torchrun`` (``torchrun --nproc-per-node N -m kittiodom train …``).

torchrun starts one process per rank with ``RANK``, ``LOCAL_RANK``, ``WORLD_SIZE``,
``MASTER_ADDR`` and ``MASTER_PORT`` set; :func:`from_environment` reads them, :meth:`Ddp.start`
joins the process group (gloo on CPU, NCCL on CUDA, one GPU per local rank) and the
:class:`~kittiodom.estimators.deep.train.Trainer` asks this object at the few places where a
rank's work differs from a single process's (a plain run gets :data:`SINGLE`, whose methods do
what one process does):

- the sampler (:class:`EpochShare`): over the repeat-expanded pairs, the single process's
  shuffled order of the epoch (seeded per epoch); rank ``r`` takes positions ``r, r+W, …``, so
  one step of W ranks × batch B sees the pairs of a single process's batch W·B (the epoch is
  padded to a multiple of W with pairs from its start, as torch's ``DistributedSampler`` does);
- the step: DistributedDataParallel averages the network's gradients, the uncertainty weights'
  gradients are averaged here, OHEM keeps the hardest ``ceil(keep · W·B)`` examples of the
  global batch (their losses gathered from every rank), and the motion augmentation is drawn for
  the global batch, rank ``r`` taking rows ``r::W``: a step equals the single process's step on
  batch W·B up to float rounding — with ``--sync-bn`` (batch statistics over the global batch)
  and without dropout (``keep_prob = 1``; dropout masks are drawn per rank);
- the writing: checkpoints, ``metrics.csv``, TensorBoard logs, ``run.json`` and validation on
  rank 0 only; every rank reads the run folder (shared storage) and its own random state back
  on ``--resume`` (all ranks' states are in ``last.pt``), so a resume is exact.

``--batch-size`` is per process: the global batch is ``WORLD_SIZE ×`` it.
"""

from __future__ import annotations

import datetime
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch
from torch import nn

from kittiodom.errors import KittiodomError

T = TypeVar("T")
TORCHRUN_VARIABLES = ("RANK", "LOCAL_RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")
LAUNCH = "launch with torchrun --nproc-per-node N -m kittiodom train … (docs/scale.md)"


@dataclass
class Ddp:
    """This process's place in a torchrun job."""

    rank: int
    local_rank: int
    world: int
    sync_batchnorm: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0

    # --- set-up -----------------------------------------------------------------------------------

    def device(self, device: torch.device) -> torch.device:
        """The device of this rank: ``cuda:LOCAL_RANK`` for a CUDA run, else ``device``."""
        if device.type != "cuda":
            return device
        if self.local_rank >= torch.cuda.device_count():
            raise KittiodomError(f"torchrun: LOCAL_RANK {self.local_rank} but only {torch.cuda.device_count()} "
                                 "CUDA devices here; use --nproc-per-node <= the GPUs per node")
        return torch.device("cuda", self.local_rank)

    def start(self, device: torch.device, timeout_s: float = 300.0) -> None:
        """Join the process group (NCCL for CUDA, gloo otherwise); :class:`KittiodomError` in one
        line when the rendezvous fails (an unreachable ``MASTER_ADDR``, a missing rank)."""
        import torch.distributed as dist

        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(device)
        try:
            dist.init_process_group(backend, rank=self.rank, world_size=self.world,
                                    timeout=datetime.timedelta(seconds=timeout_s))
        except Exception as exc:  # torch raises RuntimeError, DistStoreError, ValueError…
            first = next((line.strip() for line in str(exc).splitlines() if line.strip()), type(exc).__name__)
            raise KittiodomError(f"torchrun: cannot join the {backend} process group at "
                                 f"{os.environ.get('MASTER_ADDR')}:{os.environ.get('MASTER_PORT')} "
                                 f"(rank {self.rank} of {self.world}): {first[:300]}") from None

    def stop(self) -> None:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()

    def agree(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` on every rank; if it raised a :class:`KittiodomError` on any, raise it on all
        (no rank is left waiting in a collective for one that gave up)."""
        import torch.distributed as dist

        error: str | None = None
        result = None
        try:
            result = fn()
        except KittiodomError as exc:
            error = str(exc)
        errors: list[str | None] = [None] * self.world
        dist.all_gather_object(errors, error)
        failed = [(r, e) for r, e in enumerate(errors) if e is not None]
        if failed:
            rank, message = failed[0]
            raise KittiodomError(message if rank == self.rank or error == message else f"rank {rank}: {message}")
        return result

    def barrier(self) -> None:
        import torch.distributed as dist

        dist.barrier()

    # --- the model --------------------------------------------------------------------------------

    def prepare_net(self, net: nn.Module) -> nn.Module:
        """``net`` with synchronised batch norm when asked (torch's ``SyncBatchNorm`` on CUDA,
        :class:`GlobalBatchNorm1d` on CPU); the state-dict keys stay those of ``BatchNorm1d``."""
        if not self.sync_batchnorm:
            return net
        if next(net.parameters()).device.type == "cuda":
            return nn.SyncBatchNorm.convert_sync_batchnorm(net)
        return convert_global_batchnorm(net)

    def wrap(self, net: nn.Module, device: torch.device) -> nn.Module:
        from torch.nn.parallel import DistributedDataParallel

        ids = [device.index] if device.type == "cuda" else None
        return DistributedDataParallel(net, device_ids=ids)

    def reseed(self, seed: int) -> None:
        """Give every rank but 0 its own random stream (dropout masks) once the net is built."""
        if self.rank:
            torch.manual_seed(seed + 104_729 * self.rank)

    # --- one epoch --------------------------------------------------------------------------------

    def loader(self, dataset, batch_size: int, shuffle_seed: int, workers: int):
        """This rank's share of an epoch (see the module docstring)."""
        from torch.utils.data import DataLoader

        sampler = EpochShare(len(dataset), shuffle_seed, self.rank, self.world)
        return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=workers, drop_last=False)

    def motions(self, rng: np.random.Generator, n: int, std, scale: float) -> np.ndarray:
        """This rank's rows of the motions of the global batch (W·n, drawn on every rank alike)."""
        from kittiodom.estimators.deep.augment import random_motions

        return random_motions(rng, n * self.world, std, scale)[self.rank :: self.world]

    def loss(self, criterion, rot, trans, rot_t, trans_t, keep: float) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loss, error)`` of this rank such that DDP's gradient average is the gradient of the
        global batch's OHEM loss: the ``ceil(keep · N)`` hardest of all N examples."""
        import torch.distributed as dist

        per, error = criterion.per_example(rot, trans, rot_t, trans_t)
        gathered = [torch.empty_like(per) for _ in range(self.world)]
        dist.all_gather(gathered, per.detach().contiguous())
        every = torch.cat(gathered)
        k = max(1, math.ceil(keep * len(every) - 1e-9))
        if k < len(every):
            threshold = every.topk(k).values[-1]
            per = per * (per.detach() >= threshold)
        return per.sum() * (self.world / k), error.mean()

    def after_backward(self, criterion: nn.Module) -> None:
        """Average the gradients of the loss's own parameters (DDP averages only the net's)."""
        import torch.distributed as dist

        for p in criterion.parameters():
            if p.grad is not None:
                dist.all_reduce(p.grad)
                p.grad /= self.world

    def totals(self, *values: float) -> list[float]:
        """Sums over the ranks (the epoch's loss and error totals and counts)."""
        import torch.distributed as dist

        t = torch.tensor(values, dtype=torch.float64)
        dist.all_reduce(t)
        return t.tolist()

    def on_main(self, fn: Callable[[], T]) -> T:
        """``fn()`` on rank 0, its result sent to every rank (validation)."""
        import torch.distributed as dist

        box: list[Any] = [fn() if self.main else None]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def checkpoint_fields(self, rng: dict) -> dict[str, Any]:
        """What a checkpoint records of the job: every rank's random state (``rng`` is this rank's)
        and the number of processes."""
        import torch.distributed as dist

        states: list[Any] = [None] * self.world
        dist.all_gather_object(states, rng)
        return {"rng_ranks": states, "world_size": self.world}

    def own_rng(self, checkpoint: dict) -> dict:
        """This rank's random state in a checkpoint."""
        return checkpoint["rng_ranks"][self.rank]

    def run_fields(self) -> dict[str, Any]:
        """What ``run.json`` records of the job."""
        return {"world_size": self.world, "sync_batchnorm": self.sync_batchnorm}


class Single:
    """A plain run: one process, the interface of :class:`Ddp` doing what one process does."""

    rank, local_rank, world, sync_batchnorm, main = 0, 0, 1, False, True

    def device(self, device: torch.device) -> torch.device:
        return device

    def start(self, device: torch.device) -> None:
        pass

    def stop(self) -> None:
        pass

    def agree(self, fn: Callable[[], T]) -> T:
        return fn()

    def barrier(self) -> None:
        pass

    def prepare_net(self, net: nn.Module) -> nn.Module:
        return net

    def wrap(self, net: nn.Module, device: torch.device) -> nn.Module:
        return net

    def reseed(self, seed: int) -> None:
        pass

    def loader(self, dataset, batch_size: int, shuffle_seed: int, workers: int):
        from kittiodom.estimators.deep.train_common import data_loader

        return data_loader(dataset, batch_size, shuffle_seed, workers)

    def motions(self, rng: np.random.Generator, n: int, std, scale: float) -> np.ndarray:
        from kittiodom.estimators.deep.augment import random_motions

        return random_motions(rng, n, std, scale)

    def loss(self, criterion, rot, trans, rot_t, trans_t, keep: float) -> tuple[torch.Tensor, torch.Tensor]:
        return criterion(rot, trans, rot_t, trans_t, keep)

    def after_backward(self, criterion: nn.Module) -> None:
        pass

    def totals(self, *values: float) -> list[float]:
        return list(values)

    def on_main(self, fn: Callable[[], T]) -> T:
        return fn()

    def checkpoint_fields(self, rng: dict) -> dict[str, Any]:
        return {}

    def own_rng(self, checkpoint: dict) -> dict:
        return checkpoint["rng"]

    def run_fields(self) -> dict[str, Any]:
        return {}


SINGLE = Single()
"""The one process of a plain run."""

Replicas = Ddp | Single
"""The processes training together, as the trainer sees them."""


class EpochShare(torch.utils.data.Sampler):
    """Rank ``rank``'s positions ``rank, rank+W, …`` of a single process's shuffled epoch order.

    The order is the one a single-process ``DataLoader(shuffle=True)`` with a generator seeded
    ``seed`` yields (asked of such a loader over ``range(n)``, so it stays torch's order whatever
    torch draws from the generator); it is padded from its start to a multiple of W, as torch's
    ``DistributedSampler`` does, so every rank runs the same number of steps.
    """

    def __init__(self, n: int, seed: int, rank: int, world: int):
        from torch.utils.data import DataLoader

        loader = DataLoader(range(n), batch_size=max(n, 1), shuffle=True,
                            generator=torch.Generator().manual_seed(seed))
        order = torch.cat(list(loader)).tolist() if n else []
        pad = -len(order) % world
        order += (order * (pad // max(len(order), 1) + 1))[:pad]
        self.indices = order[rank::world]

    def __iter__(self):
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


class GlobalBatchNorm1d(nn.BatchNorm1d):
    """``BatchNorm1d`` whose training statistics are those of the global batch of all ranks.

    Written here because torch's ``SyncBatchNorm`` runs on GPUs only; on CPU (gloo) the per-channel
    count, sum and sum of squares (float64) are summed over the ranks with the autograd-aware
    ``torch.distributed.nn.functional.all_reduce``, so gradients flow to every rank's inputs as
    with ``SyncBatchNorm``. Eval mode and a single process are plain ``BatchNorm1d``.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        import torch.distributed as dist

        if not self.training or not dist.is_initialized() or dist.get_world_size() == 1 or x.dim() != 2:
            return super().forward(x)
        from torch.distributed.nn.functional import all_reduce

        c = x.shape[1]
        xd = x.double()
        packed = torch.cat([xd.sum(0), (xd * xd).sum(0), xd.new_tensor([x.shape[0]])])
        packed = all_reduce(packed)
        n = packed[2 * c]
        mean = packed[:c] / n
        var = (packed[c : 2 * c] / n - mean * mean).clamp_min(0.0)
        if self.track_running_stats and self.running_mean is not None:
            with torch.no_grad():
                self.num_batches_tracked += 1
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                unbiased = var * (n / (n - 1.0)) if n > 1 else var
                self.running_mean.mul_(1.0 - m).add_(mean.to(self.running_mean.dtype), alpha=m)
                self.running_var.mul_(1.0 - m).add_(unbiased.to(self.running_var.dtype), alpha=m)
        y = (x - mean.to(x.dtype)) * torch.rsqrt(var.to(x.dtype) + self.eps)
        return y * self.weight + self.bias if self.affine else y


def convert_global_batchnorm(module: nn.Module) -> nn.Module:
    """Replace every ``BatchNorm1d`` of ``module`` by a :class:`GlobalBatchNorm1d` sharing its
    parameters and buffers (in place; returns ``module``)."""
    for name, child in module.named_children():
        if type(child) is nn.BatchNorm1d:
            new = GlobalBatchNorm1d(child.num_features, child.eps, child.momentum, child.affine,
                                    child.track_running_stats)
            if child.affine:
                new.weight, new.bias = child.weight, child.bias
            if child.track_running_stats:
                new.running_mean, new.running_var = child.running_mean, child.running_var
                new.num_batches_tracked = child.num_batches_tracked
            new.train(child.training)
            setattr(module, name, new)
        else:
            convert_global_batchnorm(child)
    return module


def from_environment(sync_batchnorm: bool = False) -> Replicas:
    """The torchrun job this process belongs to; :data:`SINGLE` for a plain (single-process) run.

    A job of one process (``--nproc-per-node 1``) is a plain run. Some but not all of torchrun's
    variables, or values that do not fit, are a :class:`KittiodomError` naming what is wrong
    (before anything is read or written).
    """
    env = os.environ
    present = [v for v in TORCHRUN_VARIABLES if v in env]
    if not present:
        return SINGLE  # one process: its batch norm is over the whole batch already
    missing = [v for v in TORCHRUN_VARIABLES if v not in env]
    if missing:
        raise KittiodomError(f"torchrun environment incomplete: {', '.join(present)} set but "
                             f"{', '.join(missing)} missing; {LAUNCH}")
    try:
        rank, local_rank, world = int(env["RANK"]), int(env["LOCAL_RANK"]), int(env["WORLD_SIZE"])
        int(env["MASTER_PORT"])
    except ValueError:
        raise KittiodomError(f"torchrun environment: RANK, LOCAL_RANK, WORLD_SIZE and MASTER_PORT must be integers "
                             f"(RANK={env['RANK']!r}, LOCAL_RANK={env['LOCAL_RANK']!r}, "
                             f"WORLD_SIZE={env['WORLD_SIZE']!r}, MASTER_PORT={env['MASTER_PORT']!r}); {LAUNCH}") from None
    if world < 1 or not 0 <= rank < world or local_rank < 0:
        raise KittiodomError(f"torchrun environment: RANK {rank} does not fit WORLD_SIZE {world}; {LAUNCH}")
    if world == 1:
        return SINGLE
    return Ddp(rank, local_rank, world, sync_batchnorm)
