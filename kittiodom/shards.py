"""HDF5 shards of sampled frames and labelled pairs: writer, reader, manifest (``docs/prepare.md``).

Layout of a shards folder::

    SHARDS_DIR/manifest.json            configuration, sources, counts, statistics (JSON)
    SHARDS_DIR/index.h5                 the frame table and the pair table
    SHARDS_DIR/frames/NN_FFFFFF.h5      sampled points of consecutive frames of sequence NN,
                                        starting at frame FFFFFF (at most ``frames_per_shard``)

Frame shard datasets (F frames): ``frame`` (F,) int32; ``nonground`` (F, n, 3) float32;
``ground`` (F, m, 3) float32 (m = 0 without the split); ``counts`` (F, 5) int32
``[n_raw, n_cropped, n_ground, nonground_unique, ground_unique]``; ``source_size`` and
``source_mtime_ns`` (F,) int64. Attributes: ``format``, ``sequence``, ``key`` (digest of the
configuration and the source files, for resumption), ``skipped`` (JSON list).

``index.h5``: group ``frames`` (one row per stored frame: ``sequence`` S2, ``frame`` int32,
``shard`` int32 index into the ``shards`` attribute, ``row`` int32, ``repeated`` bool) and group
``pairs`` (one row per distinct pair; consecutive pairs in sequence order first, then identity
pairs): ``sequence`` S2, ``source_frame``/``target_frame`` int32, ``source``/``target`` int64 rows
of the frame table, ``T`` (P, 4, 4) float64 velodyne label ``T_{i,i+1}`` (NaN without ground
truth), ``vector`` (P, 6) float64 ``[α, β, γ, tx, ty, tz]``, ``has_label``/``identity``/``both``
bool, ``rotation_copies``/``translation_copies`` int32, ``repeats`` int64. The camera-frame label
is ``Tr · T · Tr⁻¹`` with ``Tr`` from ``manifest["sequences"][NN]["Tr"]``.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kittiodom.atomic import atomic_path
from kittiodom.errors import InputError

FORMAT = "kittiodom-shards/1"
FRAME_FORMAT = "kittiodom-frames/1"
MANIFEST = "manifest.json"
INDEX = "index.h5"
FRAMES_DIR = "frames"


@dataclass(frozen=True)
class Storage:
    """HDF5 storage of the point datasets; defaults chosen by ``bench/bench_prepare.py --storage``."""

    compression: str | None = None
    """``None``, ``"lzf"`` or ``"gzip"``."""
    level: int | None = None
    shuffle: bool = False
    frames_per_chunk: int = 1
    """Frames per HDF5 chunk; 1 makes reading one pair touch only its two frames."""
    max_shard_mb: float = 256.0
    """Upper bound of a frame shard's size (uncompressed point data), MiB."""

    def frames_per_shard(self, points_per_frame: int) -> int:
        frame_bytes = points_per_frame * 3 * 4 + 64
        return max(1, int(self.max_shard_mb * 2**20 // frame_bytes))

    def to_dict(self) -> dict:
        return {
            "compression": self.compression,
            "level": self.level,
            "shuffle": self.shuffle,
            "frames_per_chunk": self.frames_per_chunk,
            "max_shard_mb": self.max_shard_mb,
        }


@contextlib.contextmanager
def _h5_file(path: str | os.PathLike) -> Iterator:
    """A new HDF5 file built in memory, written to ``path`` atomically when the block ends.

    HDF5 writing straight to a disk that fills up prints errors from its destructors and can
    crash the process on exit; built in memory, the file reaches the disk in one plain write,
    whose failure is an ordinary ``OSError`` (and the temporary file is removed)."""
    import io

    import h5py

    buffer = io.BytesIO()
    with h5py.File(buffer, "w") as f:
        yield f
    with atomic_path(path) as tmp:
        tmp.write_bytes(buffer.getbuffer())


def shard_name(sequence: str, first_frame: int) -> str:
    return f"{sequence}_{int(first_frame):06d}.h5"


def write_frame_shard(
    path: str | os.PathLike,
    sequence: str,
    frames: np.ndarray,
    nonground: np.ndarray,
    ground: np.ndarray,
    counts: np.ndarray,
    source_size: np.ndarray,
    source_mtime_ns: np.ndarray,
    key: str,
    skipped: list[dict] | None = None,
    storage: Storage | None = None,
) -> None:
    """Write one frame shard atomically (temporary name, renamed when complete)."""

    storage = storage or Storage()
    with _h5_file(path) as f:
        f.attrs["format"] = FRAME_FORMAT
        f.attrs["sequence"] = sequence
        f.attrs["key"] = key
        f.attrs["skipped"] = json.dumps(skipped or [])
        f.create_dataset("frame", data=np.asarray(frames, dtype=np.int32)).id.close()
        for name, data in (("nonground", nonground), ("ground", ground)):
            data = np.asarray(data, dtype=np.float32)
            kwargs = {}
            if data.size:
                kwargs = {
                    "chunks": (min(storage.frames_per_chunk, len(data)), data.shape[1], 3),
                    "compression": storage.compression,
                    "compression_opts": storage.level if storage.compression == "gzip" else None,
                    "shuffle": storage.shuffle,
                }
            # closed at once: a dataset left open (a reference held elsewhere, e.g. by a Dask worker's
            # sampling profiler) keeps its chunks in the cache and they land later in the file;
            # closing each in turn makes the bytes of a shard the same in every process
            f.create_dataset(name, data=data, **kwargs).id.close()
        f.create_dataset("counts", data=np.asarray(counts, dtype=np.int32).reshape(-1, 5)).id.close()
        f.create_dataset("source_size", data=np.asarray(source_size, dtype=np.int64)).id.close()
        f.create_dataset("source_mtime_ns", data=np.asarray(source_mtime_ns, dtype=np.int64)).id.close()


def read_shard_header(path: str | os.PathLike) -> dict | None:
    """``{"key", "frame", "counts", "skipped"}`` of a complete frame shard, or None if unreadable."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != FRAME_FORMAT:
                return None
            return {
                "key": str(f.attrs["key"]),
                "frame": f["frame"][:],
                "counts": f["counts"][:],
                "skipped": json.loads(f.attrs["skipped"]),
            }
    except (OSError, KeyError, ValueError):
        return None


def is_frame_shard(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a complete frame shard (one that ``kittiodom prepare`` wrote)."""
    return read_shard_header(path) is not None


def write_index(path: str | os.PathLike, shards: list[str], frames: dict, pairs: dict) -> None:
    """Write ``index.h5`` atomically from column dicts (see the module docstring)."""

    with _h5_file(path) as f:
        f.attrs["format"] = FORMAT
        f.attrs["shards"] = json.dumps(shards)
        for group, table in (("frames", frames), ("pairs", pairs)):
            g = f.create_group(group)
            for name, column in table.items():
                g.create_dataset(name, data=column)


def index_columns(frame_table: dict[str, list], pairs, vectors: np.ndarray,
                  rebalanced: dict[str, np.ndarray]) -> tuple[dict, dict]:
    """The ``frames`` and ``pairs`` columns of ``index.h5`` (see the module docstring).

    ``frame_table``: lists ``sequence, frame, shard, row, repeated, counts``, one entry per stored
    frame; ``pairs``: the consecutive pairs (``sequence``, ``source``, ``target``, ``T``,
    ``labelled``, P rows, :class:`kittiodom.prepare.pairs.Pairs`) with their ``vectors`` (P, 6)
    and ``rebalanced`` columns (P,) ``identity_of`` (bool), ``both``, ``rotation_copies``,
    ``translation_copies``, ``repeats``. The identity pairs follow the consecutive ones.
    """
    id_idx = np.flatnonzero(rebalanced["identity_of"])
    n, n_identity = len(pairs.T), len(id_idx)
    pair_seq = list(pairs.sequence) + [pairs.sequence[i] for i in id_idx]
    pair_src = np.concatenate([pairs.source, pairs.source[id_idx]])
    pair_dst = np.concatenate([pairs.target, pairs.source[id_idx]])
    row_of = {(s, f): k for k, (s, f) in enumerate(zip(frame_table["sequence"], frame_table["frame"], strict=True))}

    def extra(values: np.ndarray, fill, dtype) -> np.ndarray:  # consecutive pairs' column + the identity pairs'
        return np.concatenate([values, np.full(n_identity, fill)]).astype(dtype)

    pair_columns = {
        "sequence": np.array(pair_seq, dtype="S2"),
        "source_frame": pair_src.astype(np.int32),
        "target_frame": pair_dst.astype(np.int32),
        "source": np.array([row_of[(s, int(f))] for s, f in zip(pair_seq, pair_src, strict=True)], np.int64),
        "target": np.array([row_of[(s, int(f))] for s, f in zip(pair_seq, pair_dst, strict=True)], np.int64),
        "T": np.concatenate([pairs.T, np.broadcast_to(np.eye(4), (n_identity, 4, 4))]),
        "vector": np.concatenate([vectors, np.zeros((n_identity, 6))]),
        "has_label": extra(pairs.labelled, True, bool),
        "identity": np.concatenate([np.zeros(n, bool), np.ones(n_identity, bool)]),
        "both": extra(rebalanced["both"], False, bool),
        "rotation_copies": extra(rebalanced["rotation_copies"], 0, np.int32),
        "translation_copies": extra(rebalanced["translation_copies"], 0, np.int32),
        "repeats": extra(rebalanced["repeats"], 1, np.int64),
    }
    frame_columns = {
        "sequence": np.array(frame_table["sequence"], dtype="S2"),
        "frame": np.array(frame_table["frame"], np.int32),
        "shard": np.array(frame_table["shard"], np.int32),
        "row": np.array(frame_table["row"], np.int32),
        "repeated": np.array(frame_table["repeated"], bool),
        "counts": np.array(frame_table["counts"], np.int32).reshape(-1, 5),
    }
    return frame_columns, pair_columns


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{exc.__class__.__name__}: {text[0][:200] if text else ''}"


def write_manifest(out_dir: str | os.PathLike, manifest: dict) -> Path:
    """Write ``manifest.json`` atomically (NaN as ``null``); returns its path."""
    from kittiodom.atomic import write_json

    path = Path(out_dir) / MANIFEST
    write_json(path, manifest)
    return path


LABELS = {
    "label_frame": "velodyne",
    "label_convention": "T_{i,i+1} = Q_{i+1}^-1 Q_i maps frame-i points into frame i+1; camera: Tr T Tr^-1",
    "vector": ["alpha", "beta", "gamma", "tx", "ty", "tz"],
}
"""The manifest's description of the labels (``T`` and ``vector`` of ``index.h5``)."""
SAMPLING_METHODS = {
    "fps": "fpsample.bucket_fps_kdline_sampling",
    "ground_segmentation": "pypatchworkpp.patchworkpp (fresh instance per frame)",
    "too_few_points": "all points in FPS order, repeated cyclically; counts in frames/counts",
}
"""The manifest's description of how the frames were sampled, beside the sampling configuration."""


def manifest_record(head: dict, sampling: dict, body: dict) -> dict:
    """A shards folder's manifest: ``format``, then ``head`` (provenance, ``dry_run``, ``dataset``),
    the label description, ``sampling`` (the configuration and its seeding) with the sampling
    methods, then ``body`` (seed, rebalancing, label statistics, counts, skipped frames, sequences,
    storage, shards)."""
    return {"format": FORMAT, **head, **LABELS, "sampling": {**sampling, **SAMPLING_METHODS}, **body}


def same_content(recorded: dict | None, now: dict) -> bool:
    """Whether a recorded :meth:`ShardDataset.content_record` (possibly with ``val_`` entries) matches
    the shards' ``now``: every entry it holds (a record of an older version holds fewer) agrees."""
    return isinstance(recorded, dict) and "labels_sha256" in recorded and all(
        now.get(key) == value for key, value in recorded.items())


def read_manifest(shards_dir: str | os.PathLike) -> dict:
    """The ``manifest.json`` of a shards folder; InputError if missing or corrupt."""
    path = Path(shards_dir) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("manifest not found (not a prepared shards folder)", path) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"corrupt manifest ({exc})", path) from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise InputError(f"not a {FORMAT} manifest", path)
    return manifest


@dataclass
class Pair:
    """One pair of sampled frames; points in each frame's own velodyne coordinates (float32, metres).

    ``T`` maps source points into the target frame (``T_{i,i+1}``, velodyne), NaN without a label.
    """

    index: int
    sequence: str
    source_frame: int
    target_frame: int
    source_nonground: np.ndarray
    source_ground: np.ndarray
    target_nonground: np.ndarray
    target_ground: np.ndarray
    T: np.ndarray
    vector: np.ndarray
    has_label: bool
    identity: bool
    repeats: int


class ShardDataset:
    """Numpy access to a prepared shards folder: ``ds.pair(i)``, ``len(ds)``, iteration in order.

    Files are opened lazily and reopened in a forked process (safe with DataLoader workers).
    """

    def __init__(self, shards_dir: str | os.PathLike):
        self.dir = Path(shards_dir)
        self.manifest = read_manifest(self.dir)
        if self.manifest.get("dry_run"):
            raise InputError("dry-run manifest: no frames were prepared", self.dir / MANIFEST)
        index_path = self.dir / INDEX
        import h5py

        try:
            with h5py.File(index_path, "r") as f:
                self.shards = json.loads(f.attrs["shards"])
                frames = {k: f["frames"][k][:] for k in f["frames"]}
                pairs = {k: f["pairs"][k][:] for k in f["pairs"]}
        except FileNotFoundError:
            raise InputError("index not found", index_path) from None
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"corrupt index ({exc})", index_path) from None
        try:
            self._frame_shard = frames["shard"].astype(np.int64)
            self._frame_row = frames["row"].astype(np.int64)
            self.frame_sequence = frames["sequence"].astype(str)
            self.frame_index = frames["frame"].astype(np.int64)
            self._pairs = pairs
            self._sequence = pairs["sequence"].astype(str)
            self.repeats = pairs["repeats"].astype(np.int64)
        except (KeyError, ValueError, TypeError) as exc:
            raise InputError(f"corrupt index ({exc.__class__.__name__}: {exc})", index_path) from None
        self._handles: dict[int, object] = {}
        self._pid = os.getpid()
        self._check(index_path)

    def _check(self, index_path: Path) -> None:
        """Everything read from the manifest and the index is checked before it is used (a hand-edited
        or corrupted folder gives one error naming the file): shard names stay inside ``frames/``, rows
        point into the tables, the label statistics and labels are finite, and every shard holds
        frames of the manifest's sampling."""
        from kittiodom.validate import check_finite, member_path, sequence_key

        where = self.dir / MANIFEST
        s = self.manifest.get("sampling")
        if not isinstance(s, dict) or not all(k in s for k in ("name", "nonground", "ground", "split")):
            raise InputError('no valid "sampling" entry (name, nonground, ground, split)', where)
        if not all(isinstance(s[k], int) and not isinstance(s[k], bool) and s[k] >= 0 for k in ("nonground", "ground")):
            raise InputError('"sampling": nonground and ground must be non-negative integers', where)
        stats = self.manifest.get("label_stats")
        if not isinstance(stats, dict):
            raise InputError('no "label_stats" entry (mean and std of the labels)', where)
        for key in ("mean", "std"):
            v = stats.get(key)
            if not (isinstance(v, list) and len(v) == 6 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                               for x in v)):
                raise InputError(f'"label_stats.{key}" must be a list of 6 numbers, not {v!r:.80}', where)
            check_finite(np.array(v, float), f'"label_stats.{key}"', where)
        if not isinstance(self.shards, list):
            raise InputError('the "shards" attribute is not a list of file names', index_path)
        self._shard_paths = [member_path(self.dir / FRAMES_DIR, name, "shard", index_path) for name in self.shards]
        n_frames, n_shards = len(self._frame_shard), len(self.shards)
        if len(self._frame_shard) and (self._frame_shard.min() < 0 or self._frame_shard.max() >= n_shards):
            raise InputError(f"frame table names a shard outside the {n_shards} listed", index_path)
        for key in ("source", "target"):
            rows = self._pairs[key]
            if len(rows) and (rows.min() < 0 or rows.max() >= n_frames):
                raise InputError(f"pair table: a {key} row outside the {n_frames} frames", index_path)
        for seq in set(self._sequence) | set(self.frame_sequence):
            sequence_key(seq, index_path)
        labelled = self._pairs["has_label"].astype(bool)
        check_finite(self._pairs["T"][labelled], "labels of the pair table", index_path)
        from kittiodom.rebalance import MAX_MEAN_REPEATS

        if len(self.repeats) and self.repeats.min() < 0:
            k = int(np.argmin(self.repeats))
            raise InputError(f"pair table: pair {k} has {int(self.repeats[k])} repeats (a count: 0 or more)", index_path)
        if len(self.repeats) and int(self.repeats.sum()) > MAX_MEAN_REPEATS * len(self.repeats):
            raise InputError(f"pair table: {int(self.repeats.sum())} repeats an epoch for {len(self.repeats)} pairs, more "
                             f"than {MAX_MEAN_REPEATS} a pair on average (edited index?)", index_path)
        import h5py

        used = np.unique(self._frame_shard)
        for i in used:
            path = self._shard_paths[i]
            need = int(self._frame_row[self._frame_shard == i].max()) + 1
            try:
                with h5py.File(path, "r") as f:
                    shapes = f["nonground"].shape, f["ground"].shape
            except FileNotFoundError:
                raise InputError("shard listed in the index not found", path) from None
            except (OSError, KeyError, ValueError, RuntimeError) as exc:
                raise InputError(f"corrupt shard ({_first_line(exc)})", path) from None
            want = ((s["nonground"], 3), (s["ground"], 3))
            if (shapes[0][1:], shapes[1][1:]) != want or min(shapes[0][0], shapes[1][0]) < need:
                raise InputError(
                    f"shard holds {shapes[0][0]} frames of {shapes[0][1]} non-ground + {shapes[1][1]} ground points, "
                    f"but the manifest says sampling {s['name']!r} ({s['nonground']} + {s['ground']}) and the index "
                    f"{need} frames (edited or mixed shards folder?)", path)

    @property
    def sampling(self) -> dict:
        s = self.manifest["sampling"]
        return {"name": s["name"], "nonground": s["nonground"], "ground": s["ground"], "split": s["split"]}

    @property
    def has_labels(self) -> bool:
        """True when every pair has a ground-truth label."""
        return bool(np.all(self._pairs["has_label"])) if len(self) else False

    @property
    def label_stats(self) -> dict:
        return self.manifest["label_stats"]

    @property
    def pair_table(self) -> dict[str, np.ndarray]:
        """The pair table of ``index.h5`` (column name → array, one row per pair; read-only use)."""
        return self._pairs

    @property
    def labels(self) -> np.ndarray:
        """All labels (len, 4, 4) float64."""
        return self._pairs["T"]

    @property
    def vectors(self) -> np.ndarray:
        """All 6-vectors (len, 6) float64."""
        return self._pairs["vector"]

    def __len__(self) -> int:
        return len(self._sequence)

    def _shard(self, i: int):
        import h5py

        if os.getpid() != self._pid:
            self._handles = {}
            self._pid = os.getpid()
        handle = self._handles.get(i)
        if handle is None:
            path = self._shard_paths[i]
            try:
                handle = h5py.File(path, "r")
            except OSError as exc:
                raise InputError(f"cannot open shard ({_first_line(exc)})", path) from None
            self._handles[i] = handle
        return handle

    def frame(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        """``(nonground, ground)`` points of row ``row`` of the frame table; an :class:`InputError`
        naming the shard and the frame if it cannot be read or holds a non-finite point."""
        i = int(self._frame_shard[row])
        f = self._shard(i)
        r = int(self._frame_row[row])
        where = f"{self._shard_paths[i]}: frame {self.frame_sequence[row]}/{int(self.frame_index[row]):06d}"
        try:
            nonground, ground = f["nonground"][r], f["ground"][r]
        except (OSError, KeyError, ValueError, RuntimeError) as exc:  # h5py's errors for damaged bytes
            raise InputError(f"corrupt shard ({_first_line(exc)})", where) from None
        if not (np.isfinite(nonground).all() and np.isfinite(ground).all()):
            bad = int((~np.isfinite(nonground).all(axis=1)).sum() + (~np.isfinite(ground).all(axis=1)).sum())
            raise InputError(f"{bad} sampled points hold NaN or infinite values (corrupted or edited shard)", where)
        return nonground, ground

    def pair(self, i: int) -> Pair:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"pair {i} out of range ({n} pairs)")
        i = int(i) % n
        p = self._pairs
        sng, sg = self.frame(int(p["source"][i]))
        if p["target"][i] == p["source"][i]:
            tng, tg = sng.copy(), sg.copy()
        else:
            tng, tg = self.frame(int(p["target"][i]))
        return Pair(
            index=i,
            sequence=str(self._sequence[i]),
            source_frame=int(p["source_frame"][i]),
            target_frame=int(p["target_frame"][i]),
            source_nonground=sng,
            source_ground=sg,
            target_nonground=tng,
            target_ground=tg,
            T=p["T"][i].copy(),
            vector=p["vector"][i].copy(),
            has_label=bool(p["has_label"][i]),
            identity=bool(p["identity"][i]),
            repeats=int(self.repeats[i]),
        )

    def content_record(self) -> dict:
        """What identifies the pairs and points of this folder without reading the points (checked
        before a training run is resumed on it): ``pairs``; ``labels_sha256``, of the labels'
        float64 bytes; ``shards_sha256``, of the pair table's sequences, frames and repeats and of
        each frame shard's ``key`` (the digest of the sampling settings and of the source scans'
        sizes and times that ``prepare`` wrote the shard from)."""
        import hashlib

        import h5py

        labels = hashlib.sha256(np.ascontiguousarray(self.labels, dtype=np.float64).tobytes()).hexdigest()
        p = self._pairs
        table = [self._sequence.tolist(), p["source_frame"].tolist(), p["target_frame"].tolist(),
                 self.repeats.tolist()]
        keys = []
        for i in np.unique(self._frame_shard).tolist():
            path = self._shard_paths[i]
            try:
                with h5py.File(path, "r") as f:
                    keys.append([self.shards[i], str(f.attrs.get("key", ""))])
            except OSError as exc:
                raise InputError(f"cannot open shard ({_first_line(exc)})", path) from None
        shards = hashlib.sha256(json.dumps([table, keys]).encode()).hexdigest()
        return {"pairs": len(self), "labels_sha256": labels, "shards_sha256": shards}

    def pair_name(self, i: int) -> str:
        """``SEQ/SOURCE->TARGET`` frames of pair ``i``, e.g. ``00/000002->000003``, for messages."""
        p = self._pairs
        return f"{self._sequence[i]}/{int(p['source_frame'][i]):06d}->{int(p['target_frame'][i]):06d}"

    def __getitem__(self, i: int) -> Pair:
        return self.pair(i)

    def __iter__(self) -> Iterator[Pair]:
        for i in range(len(self)):
            yield self.pair(i)

    def epoch_indices(self) -> np.ndarray:
        """Pair indices of one rebalanced epoch: pair i appears ``repeats[i]`` times (in order)."""
        return np.repeat(np.arange(len(self)), self.repeats)

    def close(self) -> None:
        for handle in self._handles.values():
            handle.close()
        self._handles = {}

    def __enter__(self) -> ShardDataset:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_handles"] = {}
        return state
