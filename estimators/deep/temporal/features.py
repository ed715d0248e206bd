"""The frozen base of the temporal model, its feature levels, their cache, and windows of pairs.

**Base.** Iteration 1 of a finished ``kittiodom train`` run (``RUN_DIR`` or a shipped
``pretrained[:NAME]``): the registration network whose single-pair estimate the paper's temporal
variants are compared with. Its weights travel inside the temporal checkpoint.

**Levels** (paper Section 4.3), per pair ``i → i+1`` (``P`` = points entering the flow
embedding, ``C`` their width, ``flat`` the heads' input; small preset: 384, 64, 4096):

============ ==================================================== ==========================
level         what is cached                                       float32 bytes
============ ==================================================== ==========================
``fclf``      the flattened vector the heads see (pair)            ``4·flat`` (16 KiB)
``posf``      source points and flow-embedding features (pair)     ``4·P·(3+C)`` (101 KiB)
``pref``      each frame's points and features (frame)             ``4·P·(3+C)`` a frame
============ ==================================================== ==========================

The features do not change while the base is frozen, so they are computed once per pair (per
frame for ``pref``) and cached in ``CACHE/<split>-<level>-<key>.h5``; the key covers the base's
weights, the shards' index and the level, so a cache is reused by every temporal run over the
same base and shards and never by another. Training reads the cache into memory.

**Windows.** The window of pair ``i`` lists the pairs ``i−S+1 … i`` (``S = window − 1``) of the
same sequence, chained by frame (the pair whose target is this pair's source). Where the chain
stops (the sequence's start, a skipped frame) it is padded on the left with its earliest pair,
exactly as the online estimator pads at a sequence's start; an identity pair (rebalancing: the
vehicle standing) is a window of that pair repeated. Rebalancing applies to windows through their
last pair: the window of pair ``i`` appears ``repeats[i]`` times an epoch.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kittiodom.errors import InputError
from kittiodom.estimators.deep import checkpoint as ckpt
from kittiodom.estimators.deep.loss import LabelCodec, LabelStats
from kittiodom.estimators.deep.model import Encoded, OdometryNet
from kittiodom.progress import progress

CACHE_FORMAT = "kittiodom-temporal-features/1"
BASE_KEYS = ("format", "version", "iteration", "model_config", "train_config", "sampling", "labels", "stats", "model")
"""What of the base's checkpoint the temporal checkpoint keeps."""


@dataclass
class Base:
    """The frozen registration network: folded for feature extraction, unfolded to seed re-learned layers."""

    payload: dict[str, Any]
    net: OdometryNet
    """Eval mode, batch norm folded (inference)."""
    trainable: OdometryNet
    """Eval mode, as trained (its layers initialize the re-learned ones)."""
    codec: LabelCodec
    source: str
    """Where it came from (the run folder, or ``pretrained:NAME``)."""

    @property
    def config(self):
        return self.net.config


def base_from_run(spec: str | os.PathLike, device: torch.device | str = "cpu") -> Base:
    """Iteration 1 of a finished training run (``RUN_DIR`` or ``pretrained[:NAME]``); one-line
    :class:`InputError` when ``spec`` is not a finished ``kittiodom train`` output."""
    from kittiodom.estimators.deep import pretrained

    spec = str(spec)
    run_dir = pretrained.run_dir(spec)
    if not run_dir.is_dir():
        raise InputError("--from: not a folder (give a kittiodom train run folder or pretrained)", run_dir)
    ckpt.read_run(run_dir)  # a train output at all
    if ckpt.trained_iterations(run_dir) < 1:
        raise InputError("--from: the training run has no finished iteration (finish it with kittiodom train "
                         "--resume)", run_dir)
    path = ckpt.iteration_dir(run_dir, 1) / "best.pt"
    return base_from_payload(ckpt.load(path, device), device, spec, path)


def base_from_payload(payload: dict[str, Any], device: torch.device | str = "cpu", source: str = "",
                      where: object = None) -> Base:
    """The :class:`Base` of a registration checkpoint payload (a file's, or the one a temporal checkpoint keeps)."""
    payload = {k: payload[k] for k in BASE_KEYS if k in payload}
    net, codec = ckpt.build_model(payload, device, where)
    trainable, _ = ckpt.build_model(payload, device, where, fold=False)
    for p in list(net.parameters()) + list(trainable.parameters()):
        p.requires_grad_(False)
    return Base(payload, net, trainable, codec, source)


def base_digest(base: Base) -> str:
    """sha256 of the base's weights (part of every cache key)."""
    import hashlib

    h = hashlib.sha256()
    for name, tensor in sorted(base.payload["model"].items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


# --- features of one pair / frame ---------------------------------------------------------------


@torch.no_grad()
def encode_frames(net: OdometryNet, nonground: torch.Tensor, ground: torch.Tensor | None) -> Encoded:
    """PREF of a batch of frames (B, n, 3) [+ (B, m, 3)]: points (B, P, 3) and features (B, P, C)."""
    return net.encode(nonground, ground if net.config.split else None)


@torch.no_grad()
def pair_level(net: OdometryNet, level: str, src: Encoded, tgt: Encoded) -> dict[str, torch.Tensor]:
    """The ``posf`` or ``fclf`` inputs of pairs from both frames' PREF (as the base's forward computes them)."""
    embedded = net.flow(src.xyz, src.features, tgt.xyz, tgt.features)
    if level == "posf":
        return {"xyz": src.xyz, "features": embedded}
    _, reduced = net.post(src.xyz, embedded)
    return {"fclf": reduced.flatten(1)}  # what the base's heads see


def level_shapes(model_config, level: str) -> dict[str, tuple[int, ...]]:
    """Per-item shapes of a level's cached arrays (an item: a pair, or a frame for ``pref``)."""
    P, C = model_config.embedded_points, model_config.nonground2.mlp[-1]
    if level == "fclf":
        return {"fclf": (model_config.flat_features,)}
    if level == "posf":
        return {"xyz": (P, 3), "features": (P, model_config.flow_mlp[-1])}
    return {"xyz": (P, 3), "features": (P, C)}


def bytes_per_item(model_config, level: str) -> int:
    """float32 bytes the cache holds per pair (per frame for ``pref``)."""
    return int(sum(4 * np.prod(s) for s in level_shapes(model_config, level).values()))


# --- the cache ----------------------------------------------------------------------------------


def cache_key(base: Base, ds, level: str) -> str:
    from kittiodom.provenance import sha256_file, sha256_json
    from kittiodom.shards import INDEX

    return sha256_json({"format": CACHE_FORMAT, "base": base_digest(base), "index": sha256_file(ds.dir / INDEX),
                        "level": level})


def build_cache(base: Base, ds, level: str, cache_dir: str | os.PathLike, split: str, batch_size: int = 16,
                show_progress: bool = True) -> Path:
    """Compute the level's features of every pair (frame) of shards ``ds`` once; returns the file.

    Every level starts from each frame's PREF, so ``posf`` and ``fclf`` are computed from the
    ``pref`` cache (built first, then kept for the other levels): each frame is encoded once
    however many levels are trained. An existing file with the same key is reused; a new one is
    written under a temporary name and renamed when complete (an interrupted run recomputes it).
    """
    key = cache_key(base, ds, level)
    path = Path(cache_dir) / f"{split}-{level}-{key[:16]}.h5"
    if _valid_cache(path, key):
        return path
    device = next(base.net.parameters()).device
    if level == "pref":
        n = len(ds.frame_index)

        def compute(rows: np.ndarray) -> dict[str, torch.Tensor]:
            enc = encode_frames(base.net, *_frames(ds, rows, device))
            return {"xyz": enc.xyz, "features": enc.features}
    else:
        pref = read_cache(build_cache(base, ds, "pref", cache_dir, split, batch_size, show_progress))
        n = len(ds)
        source, target = ds.pair_table["source"], ds.pair_table["target"]

        def compute(rows: np.ndarray) -> dict[str, torch.Tensor]:
            src = Encoded(pref["xyz"][source[rows]].to(device), pref["features"][source[rows]].to(device))
            tgt = Encoded(pref["xyz"][target[rows]].to(device), pref["features"][target[rows]].to(device))
            return pair_level(base.net, level, src, tgt)

    _write_cache(path, key, level, level_shapes(base.config, level), n, compute, batch_size,
                 f"{split}: {level} features" if show_progress else None)
    return path


CACHE_NAME = re.compile(r"(?:\.)?[a-z]+-(?:pref|posf|fclf)-[0-9a-f]{16}\.h5(?:\.tmp-.*)?")
"""The names :func:`build_cache` writes into a cache folder (a temporary one while it writes)."""


def check_cache_dir(folder: str | os.PathLike, option: str = "--cache") -> Path:
    """``folder`` if it is absent, empty or holds only feature caches; one-line :class:`InputError`
    otherwise (a dataset root or any other folder of the user's would be written into)."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{option}: not a folder", folder)
    foreign = sorted(p.name for p in folder.iterdir() if not CACHE_NAME.fullmatch(p.name)) if folder.is_dir() else []
    if foreign:
        raise InputError(f"{option}: the folder holds {foreign[0]!r}, which is not a train-temporal feature cache; "
                         "give an empty or new folder, or one that holds only such caches", folder)
    return folder


def _valid_cache(path: Path, key: str) -> bool:
    import h5py

    if not path.is_file():
        return False
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("key") == key
    except OSError:
        return False


def _write_cache(path: Path, key: str, level: str, shapes: dict, n: int, compute, batch_size: int,
                 desc: str | None) -> None:
    import h5py

    from kittiodom.atomic import atomic_path

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format"], f.attrs["key"], f.attrs["level"] = CACHE_FORMAT, key, level
        out = {k: f.create_dataset(k, (n, *s), dtype="f4") for k, s in shapes.items()}
        starts = range(0, n, batch_size)
        for s in progress(starts, desc, unit="batch") if desc else starts:
            rows = np.arange(s, min(n, s + batch_size))
            with torch.no_grad():
                for k, value in compute(rows).items():
                    out[k][s: s + len(rows)] = value.float().cpu().numpy()


def _frames(ds, rows, device) -> tuple[torch.Tensor, torch.Tensor]:
    clouds = [ds.frame(int(r)) for r in rows]
    ng = torch.from_numpy(np.stack([c[0] for c in clouds])).to(device)
    g = torch.from_numpy(np.stack([c[1] for c in clouds])).to(device)
    return ng, g


MEMORY_LIMIT = 8 << 30
"""Caches up to this size (bytes) are read into memory; larger ones are read per batch from disk."""


class _DiskArray:
    """Rows of an HDF5 dataset read on demand: ``a[idx]`` for an integer tensor of any shape."""

    def __init__(self, path: Path, name: str):
        self.path, self.name = path, name
        self._file = None

    def __getitem__(self, idx: torch.Tensor) -> torch.Tensor:
        import h5py

        if self._file is None:
            self._file = h5py.File(self.path, "r")
        flat = idx.reshape(-1).numpy()
        unique, inverse = np.unique(flat, return_inverse=True)
        rows = torch.from_numpy(self._file[self.name][unique])  # h5py reads sorted unique rows
        return rows[torch.from_numpy(inverse)].reshape(*idx.shape, *rows.shape[1:])


def read_cache(path: str | os.PathLike, memory_limit: int = MEMORY_LIMIT) -> dict[str, torch.Tensor]:
    """A cache file's arrays as float32 tensors: in memory up to ``memory_limit`` bytes, else read
    per batch from the file (slower, any size)."""
    import h5py

    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            if sum(f[k].size * 4 for k in f.keys()) > memory_limit:
                return {k: _DiskArray(path, k) for k in f.keys()}
            return {k: torch.from_numpy(f[k][:]) for k in f.keys()}
    except (OSError, KeyError) as exc:
        raise InputError(f"unreadable feature cache ({exc}); delete it to recompute", path) from None


# --- windows ------------------------------------------------------------------------------------


def windows(ds, steps: int) -> np.ndarray:
    """Pair indices (len(ds), steps) of each pair's window, oldest first, the pair itself last (see
    the module docstring for the chaining and the padding)."""
    p = ds.pair_table
    seq = p["sequence"].astype(str)
    identity = p["identity"].astype(bool)
    by_target = {(seq[i], int(p["target_frame"][i])): i for i in range(len(ds)) if not identity[i]}
    out = np.empty((len(ds), steps), dtype=np.int64)
    for i in range(len(ds)):
        chain = [i]
        if not identity[i]:
            while len(chain) < steps:
                prev = by_target.get((seq[chain[-1]], int(p["source_frame"][chain[-1]])))
                if prev is None:
                    break
                chain.append(prev)
        chain += [chain[-1]] * (steps - len(chain))
        out[i] = chain[::-1]
    return out


def epoch_order(ds, run_length: int, seed: int, epoch: int) -> np.ndarray:
    """The windows (by last pair) of one epoch: pair ``i`` ``repeats[i]`` times (the rebalancing),
    in shuffled *runs* of ``run_length`` consecutive pairs of a sequence (an identity pair is a run
    of its own), so that a batch's windows share most of their pairs and each pair's front is
    computed once per batch. ``run_length`` 1 is a plain shuffle. Seeded by ``(seed, epoch)``."""
    p = ds.pair_table
    identity = p["identity"].astype(bool)
    seq = p["sequence"].astype(str)
    runs: list[np.ndarray] = []
    for s in np.unique(seq[~identity]):
        members = np.flatnonzero((seq == s) & ~identity)
        members = members[np.argsort(p["source_frame"][members], kind="stable")]
        runs += [members[k: k + run_length] for k in range(0, len(members), run_length)]
    runs += [np.array([i]) for i in np.flatnonzero(identity)]
    rng = np.random.default_rng([seed, epoch])
    shuffled = [runs[k] for k in rng.permutation(len(runs))]
    return np.repeat(np.concatenate(shuffled), ds.repeats[np.concatenate(shuffled)]) if shuffled else np.zeros(0, int)


class WindowInputs:
    """Batches of a level's inputs for windows, gathered from the cache.

    A batch holds each distinct pair of its windows once (``U`` pairs) and ``index`` (B, S), the
    position of every window's pairs among them: the model's front runs once per distinct pair.
    """

    def __init__(self, cache: dict[str, torch.Tensor], level: str, ds, windows: np.ndarray):
        self.cache, self.level, self.windows = cache, level, torch.from_numpy(windows)
        self.source = torch.from_numpy(ds.pair_table["source"].astype(np.int64))
        self.target = torch.from_numpy(ds.pair_table["target"].astype(np.int64))

    def batch(self, pairs: np.ndarray, device: torch.device) -> dict[str, torch.Tensor]:
        """Inputs of the windows of ``pairs`` (B,): ``index`` (B, S) and the level's tensors (U, …) on ``device``."""
        w = self.windows[torch.from_numpy(np.asarray(pairs, dtype=np.int64))]  # (B, S)
        unique, index = torch.unique(w, return_inverse=True)
        out = {"index": index.to(device)}
        if self.level != "pref":
            out.update({k: v[unique].to(device) for k, v in self.cache.items()})
            return out
        src, tgt = self.source[unique], self.target[unique]
        out.update({"src_xyz": self.cache["xyz"][src].to(device), "src_features": self.cache["features"][src].to(device),
                    "tgt_xyz": self.cache["xyz"][tgt].to(device), "tgt_features": self.cache["features"][tgt].to(device)})
        return out


def stats_of(base: Base) -> LabelStats:
    return LabelStats.from_dict(base.payload["stats"])
