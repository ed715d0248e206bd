"""Where and how the deep model runs: torch's CPU threads, the allocator, and the inference-only network.

:func:`configure_threads` sets torch's thread counts once per process; :func:`keep_freed_memory`
lets a CPU training process reuse the memory its steps free; :func:`fold_batchnorm` merges batch
norm into the weights of a network for inference (the same outputs to float rounding, faster).
"""

from __future__ import annotations

import copy
import ctypes
import math
import os
import platform
from pathlib import Path

import torch
from torch import nn

from kittiodom.estimators.deep.layers import SharedMLP

_THREADS_AT_IMPORT = torch.get_num_threads()
_threads_configured = False


def available_cpus() -> int:
    """CPUs this process may use: its affinity mask, limited by a cgroup (v2 or v1) CPU quota."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    quotas = [("/sys/fs/cgroup/cpu.max", None), ("/sys/fs/cgroup/cpu/cpu.cfs_quota_us", "/sys/fs/cgroup/cpu/cpu.cfs_period_us")]
    for quota_file, period_file in quotas:
        try:
            if period_file is None:
                quota, period = Path(quota_file).read_text().split()[:2]
            else:
                quota, period = Path(quota_file).read_text().strip(), Path(period_file).read_text().strip()
            if quota not in ("max", "-1") and int(period) > 0:
                n = min(n, max(1, math.ceil(int(quota) / int(period))))
            break
        except (OSError, ValueError):
            continue
    return max(1, n)


def configure_threads() -> int:
    """Set torch's CPU threads once per process: intra-op at most :func:`available_cpus`, inter-op 1.

    torch's default intra-op count is the machine's cores, which in a container limited by a CPU
    quota or an affinity mask oversubscribes the CPUs it may use; it is lowered to those. It is
    never raised, and left alone when the user chose it: ``OMP_NUM_THREADS`` or ``MKL_NUM_THREADS``
    is set, or ``torch.set_num_threads`` changed it after this module was imported. Returns the
    intra-op thread count in force.
    """
    global _threads_configured
    if not _threads_configured:
        _threads_configured = True
        chosen = any(os.environ.get(v) for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"))
        if not chosen and torch.get_num_threads() == _THREADS_AT_IMPORT:
            n = available_cpus()
            if torch.get_num_threads() > n:
                torch.set_num_threads(n)
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:  # already set, or inter-op work has started: keep what is there
            pass
    return torch.get_num_threads()


_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4  # glibc's mallopt parameters (malloc.h)
_kept_freed_memory: bool | None = None


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep the memory this process frees, for its next allocations (CPU training).

    A training step allocates and frees tensors of tens of MB (the activations of every group
    member). glibc serves each such allocation with fresh ``mmap`` pages and unmaps them when
    freed, so every step pays again for faulting in and zeroing them: a quarter of a ``paper``
    step on CPU (``bench/bench_deep.py``). With ``mmap`` off and the heap never trimmed, freed
    blocks are reused instead; the process's resident memory stays at its peak until it exits.
    Process-wide and for the rest of the process, once; it covers the main thread's allocations
    (other threads' of more than 64 MB are still mapped and unmapped). Nothing when not on glibc,
    or when the user chose malloc settings (``MALLOC_MMAP_MAX_``, ``MALLOC_TRIM_THRESHOLD_``,
    ``MALLOC_MMAP_THRESHOLD_``, ``glibc.malloc`` tunables). Returns whether the setting is in force.
    """
    global _kept_freed_memory
    if _kept_freed_memory is None:
        _kept_freed_memory = False
        user_set = any(v in os.environ for v in ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_"))
        user_set = user_set or "glibc.malloc" in os.environ.get("GLIBC_TUNABLES", "")
        if not user_set and platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
            libc = ctypes.CDLL(None)
            trim = libc.mallopt(_M_TRIM_THRESHOLD, ctypes.c_int(2**31 - 1))
            no_mmap = libc.mallopt(_M_MMAP_MAX, ctypes.c_int(0))
            _kept_freed_memory = bool(trim and no_mmap)
    return _kept_freed_memory


@torch.no_grad()
def _fold(linear: nn.Linear, bn: nn.BatchNorm1d) -> nn.Linear:
    scale = bn.weight.double() / torch.sqrt(bn.running_var.double() + bn.eps)
    bias = bn.bias.double() - bn.running_mean.double() * scale
    if linear.bias is not None:
        bias = bias + linear.bias.double() * scale
    out = nn.Linear(linear.in_features, linear.out_features, bias=True, device=linear.weight.device,
                    dtype=linear.weight.dtype)
    out.weight.copy_((linear.weight.double() * scale[:, None]).to(linear.weight.dtype))
    out.bias.copy_(bias.to(linear.weight.dtype))
    return out


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """An eval-mode copy of ``model`` in which every ``BatchNorm1d`` of a :class:`SharedMLP` is merged
    into the ``Linear`` before it (inference: ``y = W'x + b'`` with ``W' = γ/σ · W`` and
    ``b' = β − γ μ/σ``, σ = √(running_var + eps), computed in float64).

    The outputs equal the eval-mode model's to float rounding. The copy is for inference only: its
    state dict has other keys, and switching it to training mode raises ``RuntimeError``.
    ``model`` itself is unchanged.
    """
    folded = copy.deepcopy(model).eval()
    for m in folded.modules():
        if not isinstance(m, SharedMLP) or m.folded:
            continue
        layers: list[nn.Module] = []
        src = list(m.layers)
        i = 0
        while i < len(src):
            if isinstance(src[i], nn.Linear) and i + 1 < len(src) and isinstance(src[i + 1], nn.BatchNorm1d):
                layers.append(_fold(src[i], src[i + 1]))
                i += 2
            else:
                layers.append(src[i])
                i += 1
        m.layers = nn.ModuleList(layers)
        m.folded = True
    return folded
