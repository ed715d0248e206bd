"""``kittiodom prepare``: sample frames, label and rebalance pairs, write HDF5 shards (docs/prepare.md)."""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

HELP = "Down-sample scans (crop, ground split, FPS), label and rebalance pairs, write HDF5 shards."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, metavar="KITTI_ROOT", help="KITTI odometry root (poses/, sequences/)")
    parser.add_argument("--sequences", nargs="+", default=["00-08"], help="sequences, e.g. 00-08 or 09 10 (default 00-08)")
    parser.add_argument(
        "--sampling", default="8k4k", help="8k4k, 4k2k, 6k, N+M (non-ground+ground) or N (global); default 8k4k"
    )
    parser.add_argument("--out", required=True, metavar="SHARDS_DIR", help="output folder")
    parser.add_argument("--augment", action="store_true", help="rebalance training pairs and add identity pairs")
    parser.add_argument(
        "--train-sequences", default="00-08", help="sequences rebalanced by --augment and used for statistics (00-08)"
    )
    parser.add_argument("--a", type=float, default=0.75, help="rebalancing ratio a (default 0.75)")
    parser.add_argument("--D", type=float, default=4.0, help="rebalancing divisor D (default 4, the paper's)")
    parser.add_argument("--identity-probability", type=float, default=0.1, help="share of identity pairs (0.1)")
    parser.add_argument(
        "--rule", default="two-sided", choices=("two-sided", "upper", "printed"), help="rebalancing selection rule"
    )
    parser.add_argument("--crop", type=float, default=50.0, help="crop half-width in metres, |x|,|y| <= crop (50)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of FPS start points and identity pairs (0)")
    parser.add_argument("--dry-run", action="store_true", help="read poses only: labels, rebalancing, manifest")
    parser.add_argument("--skip-bad", action="store_true", help="skip bad or missing scans (listed in the manifest)")
    parser.add_argument("--max-shard-mb", type=float, default=256.0, help="bound of a frame shard's size, MiB (256)")
    parser.add_argument(
        "--compression", default="none", choices=("none", "lzf", "gzip"), help="HDF5 compression (default none)"
    )


def run(args: argparse.Namespace) -> int:
    options = PrepareOptions(
        dataset=args.dataset,
        sequences=args.sequences,
        sampling=args.sampling,
        out=args.out,
        augment=args.augment,
        train_sequences=args.train_sequences,
        a=args.a,
        D=args.D,
        identity_probability=args.identity_probability,
        rule=args.rule,
        crop=args.crop,
        workers=args.workers,
        seed=args.seed,
        dry_run=args.dry_run,
        skip_bad=args.skip_bad,
        max_shard_mb=args.max_shard_mb,
        compression=None if args.compression == "none" else args.compression,
    )
    manifest = prepare(options)
    print_summary(manifest)
    return 0


# --------------------------------------------------------------------------------------------
# The pipeline (numpy, h5py and the samplers are imported inside the functions).


@dataclass
class PrepareOptions:
    """Everything ``prepare`` needs; the CLI flags map one to one."""

    dataset: str
    out: str
    sequences: list[str] | str = field(default_factory=lambda: ["00-08"])
    sampling: str = "8k4k"
    augment: bool = False
    train_sequences: list[str] | str = "00-08"
    a: float = 0.75
    D: float = 4.0
    identity_probability: float = 0.1
    rule: str = "two-sided"
    crop: float = 50.0
    workers: int = 1
    seed: int = 0
    dry_run: bool = False
    skip_bad: bool = False
    max_shard_mb: float = 256.0
    compression: str | None = None
    progress: bool = True


@dataclass
class _SequencePlan:
    id: str
    has_poses: bool
    poses: object | None  # (N, 4, 4) velodyne poses Q_i, or None
    posed_frames: object | None  # (N,) frame indices of the poses
    Tr: object | None
    frames: list[int]  # frames to prepare (scans present, not skipped)
    sizes: dict[int, int] = field(default_factory=dict)
    mtimes: dict[int, int] = field(default_factory=dict)
    sources: dict = field(default_factory=dict)


def _file_info(path: Path, checksum: bool = True) -> dict | None:
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    info = {"path": str(path), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    if checksum:
        info["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    return info


def _bad(skipped: list[dict], skip_bad: bool, seq: str, frame: int, path: Path, reason: str, where=None) -> None:
    from kittiodom.errors import InputError

    if not skip_bad:
        raise InputError(reason + " (use --skip-bad to skip it)", where if where is not None else path)
    skipped.append({"sequence": seq, "frame": int(frame), "file": str(path), "reason": reason})


def _plan_sequence(dataset, seq_id: str, options: PrepareOptions, skipped: list[dict]) -> _SequencePlan:
    """Check one sequence's files (poses, calib, scan sizes) and list the frames to prepare."""
    import numpy as np

    from kittiodom.errors import InputError
    from kittiodom.labels import camera_to_lidar

    seq = dataset.sequence(seq_id)
    plan = _SequencePlan(seq.id, seq.has_poses, None, None, None, [])
    if seq.has_poses:
        traj = seq.ground_truth
        plan.Tr = seq.Tr
        plan.poses = camera_to_lidar(traj.poses, plan.Tr)
        plan.posed_frames = np.asarray(traj.frames, dtype=np.int64)
        plan.sources["poses"] = _file_info(seq.poses_file)
    plan.sources["calib"] = _file_info(seq.calib_file)
    if plan.Tr is None and seq.calib_file.is_file():
        plan.Tr = seq.Tr
    if options.dry_run:
        plan.frames = [int(f) for f in plan.posed_frames] if seq.has_poses else []
        return plan
    scans = [int(f) for f in seq.scan_frames]
    scan_set = set(scans)
    if seq.has_poses:
        posed = [int(f) for f in plan.posed_frames]
        posed_set = set(posed)
        missing = [f for f in posed if f not in scan_set]
        extra = [f for f in scans if f not in posed_set]
        if missing and not scans:
            raise InputError(f"no scans for the {len(posed)} posed frames (expected {seq.velodyne_dir}/NNNNNN.bin)",
                             seq.velodyne_dir)
        for f in missing:
            _bad(skipped, options.skip_bad, seq.id, f, seq.scan_file(f),
                 f"scan missing for posed frame {f} ({len(posed)} poses, {len(scans)} scans)")
        for f in extra:
            _bad(skipped, options.skip_bad, seq.id, f, seq.scan_file(f),
                 f"poses and scans of different counts: {len(posed)} poses, {len(scans)} scans "
                 f"(frame {f} has a scan but no pose)", where=seq.poses_file)
        candidates = [f for f in posed if f in scan_set]
    else:
        if not scans:
            raise InputError(f"sequence {seq.id} has neither poses nor scans", seq.dir)
        candidates = scans
    digest = hashlib.sha256()
    total = 0
    latest = 0
    for f in candidates:
        path = seq.scan_file(f)
        st = path.stat()
        if st.st_size % 16 or st.st_size == 0:
            _bad(skipped, options.skip_bad, seq.id, f, path,
                 f"corrupt scan: {st.st_size} bytes is not a positive multiple of 16 (x y z r float32)")
            continue
        plan.frames.append(f)
        plan.sizes[f] = st.st_size
        plan.mtimes[f] = st.st_mtime_ns
        total += st.st_size
        latest = max(latest, st.st_mtime_ns)
        digest.update(f"{f} {st.st_size} {st.st_mtime_ns}\n".encode())
    plan.sources["scans"] = {
        "dir": str(seq.velodyne_dir),
        "count": len(plan.frames),
        "bytes": total,
        "latest_mtime_ns": latest,
        "sizes_mtimes_sha256": digest.hexdigest(),
    }
    return plan


_WORKER_CONFIG = None


def _init_worker(config_dict: dict) -> None:
    global _WORKER_CONFIG
    from kittiodom.sampling import SamplingConfig

    _WORKER_CONFIG = SamplingConfig.from_dict(config_dict)


def _process_frame(task: tuple[str, list[int]]):
    """Read and sample one scan (in a worker process); returns ("ok", ng, g, counts) or ("error", msg)."""
    from kittiodom.errors import KittiodomError
    from kittiodom.kitti import read_scan
    from kittiodom.sampling import sample_frame

    path, seed = task
    try:
        sampled = sample_frame(read_scan(path), _WORKER_CONFIG, seed)
    except KittiodomError as exc:
        return ("error", str(exc))
    return ("ok", sampled.nonground, sampled.ground, sampled.counts)


def _unit_key(config_dict: dict, options: PrepareOptions, storage, plan: _SequencePlan, frames: list[int]) -> str:
    payload = {
        "sampling": config_dict,
        "seed": options.seed,
        "storage": {k: v for k, v in storage.to_dict().items() if k != "max_shard_mb"},
        "sequence": plan.id,
        "frames": [[f, plan.sizes[f], plan.mtimes[f]] for f in frames],
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def _sample_frames(plans: list[_SequencePlan], config, options: PrepareOptions, skipped: list[dict]):
    """Write (or reuse, when complete and unchanged) the frame shards; returns the shard list and frame table."""
    import multiprocessing

    import numpy as np

    from kittiodom.errors import InputError
    from kittiodom.progress import progress
    from kittiodom.shards import FRAMES_DIR, Storage, read_shard_header, shard_name, write_frame_shard

    storage = Storage(compression=options.compression, level=4 if options.compression == "gzip" else None,
                      max_shard_mb=options.max_shard_mb)
    per_shard = storage.frames_per_shard(config.total)
    config_dict = config.to_dict()
    frames_dir = Path(options.out) / FRAMES_DIR
    frames_dir.mkdir(parents=True, exist_ok=True)
    for stale in frames_dir.glob(".*.tmp-*"):
        stale.unlink(missing_ok=True)

    units = []  # (plan, frames, name, key, header-or-None)
    for plan in plans:
        for start in range(0, len(plan.frames), per_shard):
            frames = plan.frames[start : start + per_shard]
            name = shard_name(plan.id, frames[0])
            key = _unit_key(config_dict, options, storage, plan, frames)
            header = read_shard_header(frames_dir / name) if (frames_dir / name).is_file() else None
            usable = header is not None and header["key"] == key and (options.skip_bad or not header["skipped"])
            units.append((plan, frames, name, key, header if usable else None))

    todo = [k for k, u in enumerate(units) if u[4] is None]
    tasks = [
        (str(Path(options.dataset) / "sequences" / plan.id / "velodyne" / f"{f:06d}.bin"), [options.seed, int(plan.id), f])
        for k in todo
        for plan, frames in [units[k][:2]]
        for f in frames
    ]
    reused = sum(len(u[1]) for u in units if u[4] is not None)
    if reused:
        print(f"resuming: {reused} frames already prepared, {len(tasks)} to go", file=sys.stderr)

    results = iter(())
    pool = None
    if tasks:
        if options.workers > 1:
            ctx = multiprocessing.get_context("spawn")
            pool = ctx.Pool(options.workers, initializer=_init_worker, initargs=(config_dict,))
            results = pool.imap(_process_frame, tasks, chunksize=4)
        else:
            _init_worker(config_dict)
            results = map(_process_frame, tasks)
        if options.progress:
            results = iter(progress(results, desc="prepare", total=len(tasks), unit="frame"))
    try:
        for k in todo:
            plan, frames, name, key, _ = units[k]
            ng = np.empty((len(frames), config.nonground, 3), np.float32)
            g = np.empty((len(frames), config.ground, 3), np.float32)
            counts = np.empty((len(frames), 5), np.int32)
            kept: list[int] = []
            unit_skipped: list[dict] = []
            for f in frames:
                result = next(results)
                path = Path(options.dataset) / "sequences" / plan.id / "velodyne" / f"{f:06d}.bin"
                if result[0] == "error":
                    if not options.skip_bad:
                        raise InputError(result[1] + " (use --skip-bad to skip it)", path)
                    unit_skipped.append({"sequence": plan.id, "frame": f, "file": str(path), "reason": result[1]})
                    continue
                row = len(kept)
                ng[row], g[row], counts[row] = result[1], result[2], result[3]
                kept.append(f)
            n = len(kept)
            write_frame_shard(
                frames_dir / name, plan.id, np.array(kept, np.int32), ng[:n], g[:n], counts[:n],
                np.array([plan.sizes[f] for f in kept], np.int64), np.array([plan.mtimes[f] for f in kept], np.int64),
                key, unit_skipped, storage,
            )
            units[k] = (plan, frames, name, key, {"frame": np.array(kept), "counts": counts[:n], "skipped": unit_skipped})
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()

    names = [u[2] for u in units]
    for old in frames_dir.glob("*.h5"):
        if old.name not in names:
            old.unlink()
    table = {"sequence": [], "frame": [], "shard": [], "row": [], "repeated": [], "counts": []}
    for i, (plan, _, _, _, header) in enumerate(units):
        skipped.extend(header["skipped"])
        kept = [int(f) for f in header["frame"]]
        unique = header["counts"][:, 3:5] if len(kept) else np.zeros((0, 2), np.int32)
        repeated = (unique[:, 0] < config.nonground) | (unique[:, 1] < config.ground)
        for row, f in enumerate(kept):
            table["sequence"].append(plan.id)
            table["frame"].append(f)
            table["shard"].append(i)
            table["row"].append(row)
            table["repeated"].append(bool(repeated[row]))
            table["counts"].append(header["counts"][row])
    return names, table, storage


def _pairs(plans: list[_SequencePlan], kept: dict[str, list[int]]):
    """Consecutive pairs (f, f+1) whose frames are both kept; labels from the velodyne poses."""
    import numpy as np

    from kittiodom.transforms import inverse

    seqs, src, dst, T, labelled = [], [], [], [], []
    for plan in plans:
        frames = kept.get(plan.id, [])
        present = set(frames)
        pose_row = {int(f): k for k, f in enumerate(plan.posed_frames)} if plan.has_poses else {}
        for f in frames:
            if f + 1 not in present:
                continue
            seqs.append(plan.id)
            src.append(f)
            dst.append(f + 1)
            if plan.has_poses:
                Q = plan.poses
                T.append(inverse(Q[pose_row[f + 1]]) @ Q[pose_row[f]])
                labelled.append(True)
            else:
                T.append(np.full((4, 4), np.nan))
                labelled.append(False)
    T = np.array(T, dtype=np.float64).reshape(-1, 4, 4)
    return seqs, np.array(src, np.int64), np.array(dst, np.int64), T, np.array(labelled, bool)


def prepare(options: PrepareOptions) -> dict:
    """Run the whole preparation; returns the manifest written to ``OUT/manifest.json``."""
    import datetime

    import numpy as np

    from kittiodom import __version__
    from kittiodom.dataset import KittiOdometry, parse_sequences
    from kittiodom.errors import InputError
    from kittiodom.rebalance import PAPER_COUNTS, RebalanceConfig, Rebalancing, rebalance
    from kittiodom.sampling import SamplingConfig
    from kittiodom.shards import FORMAT, INDEX, MANIFEST, write_index, write_manifest
    from kittiodom.transforms import to_vector

    config = SamplingConfig.parse(options.sampling, crop=options.crop)
    rebalance_config = RebalanceConfig(options.a, options.D, options.identity_probability, options.rule)
    if options.workers < 1:
        raise InputError(f"--workers must be at least 1, not {options.workers}")
    sequences = parse_sequences(options.sequences)
    train = set(parse_sequences(options.train_sequences))
    dataset = KittiOdometry(options.dataset)
    out = Path(options.out)
    if out.exists() and not out.is_dir():
        raise InputError("output exists and is not a folder", out)

    skipped: list[dict] = []
    plans = [_plan_sequence(dataset, s, options, skipped) for s in sequences]
    out.mkdir(parents=True, exist_ok=True)
    if not options.dry_run:
        # The manifest is the commit point: remove it while shards may change.
        (out / MANIFEST).unlink(missing_ok=True)
        shard_names, frame_table, storage = _sample_frames(plans, config, options, skipped)
        kept: dict[str, list[int]] = {}
        for s, f in zip(frame_table["sequence"], frame_table["frame"], strict=True):
            kept.setdefault(s, []).append(f)
    else:
        shard_names, frame_table, storage = [], None, None
        kept = {plan.id: plan.frames for plan in plans}

    seqs, src, dst, T, labelled = _pairs(plans, kept)
    vectors = np.full((len(T), 6), np.nan)
    if labelled.any():
        vectors[labelled] = to_vector(T[labelled])
    is_train = np.array([s in train for s in seqs], bool) & labelled
    stats_rows = is_train if is_train.any() else labelled
    if stats_rows.any():
        label_stats = {
            "mean": vectors[stats_rows].mean(axis=0).tolist(),
            "std": vectors[stats_rows].std(axis=0).tolist(),
            "pairs": int(stats_rows.sum()),
            "sequences": sorted({s for s, r in zip(seqs, stats_rows, strict=True) if r}),
        }
    else:
        label_stats = {"mean": [0.0] * 6, "std": [1.0] * 6, "pairs": 0, "sequences": []}

    n = len(T)
    rot_copies = np.zeros(n, np.int64)
    trans_copies = np.zeros(n, np.int64)
    both = np.zeros(n, bool)
    identity_of = np.zeros(n, bool)
    reb: Rebalancing | None = None
    if options.augment and is_train.any():
        reb = rebalance(T[is_train], rebalance_config, seed=options.seed)
        rot_copies[is_train] = reb.rotation_copies
        trans_copies[is_train] = reb.translation_copies
        both[is_train] = reb.both
        identity_of[is_train] = reb.identity
    n_identity = int(identity_of.sum())
    repeats = 1 + rot_copies + trans_copies + both.astype(np.int64)
    id_idx = np.flatnonzero(identity_of)
    pair_seq = list(seqs) + [seqs[i] for i in id_idx]
    pair_src = np.concatenate([src, src[id_idx]])
    pair_dst = np.concatenate([dst, src[id_idx]])
    pair_T = np.concatenate([T, np.broadcast_to(np.eye(4), (n_identity, 4, 4))])
    pair_vec = np.concatenate([vectors, np.zeros((n_identity, 6))])
    is_identity = np.concatenate([np.zeros(n, bool), np.ones(n_identity, bool)])

    augmentation = {"rotation": 0, "translation": 0, "both": 0, "identity": 0}
    augmentation_pairs = dict(augmentation)
    if reb is not None:
        augmentation = reb.counts()
        augmentation_pairs = reb.pair_counts()

    per_seq = {}
    for plan in plans:
        per_seq[plan.id] = {
            "has_poses": plan.has_poses,
            "frames": len(kept.get(plan.id, [])),
            "pairs": sum(1 for s in seqs if s == plan.id),
            "train": plan.id in train,
            "Tr": plan.Tr.tolist() if plan.Tr is not None else None,
            "sources": plan.sources,
        }
    manifest = {
        "format": FORMAT,
        "kittiodom_version": __version__,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": sys.argv[1:] if sys.argv and "kittiodom" in sys.argv[0] else None,
        "dry_run": options.dry_run,
        "dataset": str(Path(options.dataset).resolve()),
        "label_frame": "velodyne",
        "label_convention": "T_{i,i+1} = Q_{i+1}^-1 Q_i maps frame-i points into frame i+1; camera: Tr T Tr^-1",
        "vector": ["alpha", "beta", "gamma", "tx", "ty", "tz"],
        "sampling": {
            **config.to_dict(),
            "fps": "fpsample.bucket_fps_kdline_sampling",
            "ground_segmentation": "pypatchworkpp.patchworkpp (fresh instance per frame)",
            "too_few_points": "all points in FPS order, repeated cyclically; counts in frames/counts",
        },
        "seed": options.seed,
        "skip_bad": options.skip_bad,
        "rebalancing": {
            "enabled": options.augment,
            "rule": rebalance_config.rule,
            "a": rebalance_config.a,
            "D": rebalance_config.D,
            "identity_probability": rebalance_config.identity_probability,
            "train_sequences": sorted(train),
            "rotation": {"mean": reb.rotation_stats[0], "std": reb.rotation_stats[1]} if reb else None,
            "translation": {"mean": reb.translation_stats[0], "std": reb.translation_stats[1]} if reb else None,
        },
        "augmentation": augmentation,
        "augmentation_pairs": augmentation_pairs,
        "paper_augmentation": PAPER_COUNTS,
        "label_stats": label_stats,
        "counts": {
            "sequences": len(plans),
            "frames": sum(len(v) for v in kept.values()),
            "pairs": n + n_identity,
            "consecutive_pairs": n,
            "labelled_pairs": int(labelled.sum()),
            "identity_pairs": n_identity,
            "epoch_pairs": int(repeats.sum()) + n_identity,
            "repeated_frames": int(sum(frame_table["repeated"])) if frame_table else 0,
            "skipped_frames": len(skipped),
        },
        "skipped": skipped,
        "sequences": per_seq,
        "storage": storage.to_dict() if storage else None,
        "shards": shard_names,
    }
    if not options.dry_run:
        shard_bytes = {name: (out / "frames" / name).stat().st_size for name in shard_names}
        manifest["shard_bytes"] = shard_bytes
        row_of = {(s, f): k for k, (s, f) in enumerate(zip(frame_table["sequence"], frame_table["frame"], strict=True))}
        pairs = {
            "sequence": np.array(pair_seq, dtype="S2"),
            "source_frame": pair_src.astype(np.int32),
            "target_frame": pair_dst.astype(np.int32),
            "source": np.array([row_of[(s, int(f))] for s, f in zip(pair_seq, pair_src, strict=True)], np.int64),
            "target": np.array([row_of[(s, int(f))] for s, f in zip(pair_seq, pair_dst, strict=True)], np.int64),
            "T": pair_T,
            "vector": pair_vec,
            "has_label": np.concatenate([labelled, np.ones(n_identity, bool)]),
            "identity": is_identity,
            "both": np.concatenate([both, np.zeros(n_identity, bool)]),
            "rotation_copies": np.concatenate([rot_copies, np.zeros(n_identity, np.int64)]).astype(np.int32),
            "translation_copies": np.concatenate([trans_copies, np.zeros(n_identity, np.int64)]).astype(np.int32),
            "repeats": np.concatenate([repeats, np.ones(n_identity, np.int64)]),
        }
        frames = {
            "sequence": np.array(frame_table["sequence"], dtype="S2"),
            "frame": np.array(frame_table["frame"], np.int32),
            "shard": np.array(frame_table["shard"], np.int32),
            "row": np.array(frame_table["row"], np.int32),
            "repeated": np.array(frame_table["repeated"], bool),
            "counts": np.array(frame_table["counts"], np.int32).reshape(-1, 5),
        }
        write_index(out / INDEX, shard_names, frames, pairs)
    write_manifest(out, manifest)
    return manifest


def print_summary(manifest: dict) -> None:
    """Counts, label statistics and the rebalancing counts beside the paper's, on stdout."""
    c = manifest["counts"]
    kind = "dry run: " if manifest["dry_run"] else ""
    print(f"{kind}{c['sequences']} sequences, {c['frames']} frames, {c['consecutive_pairs']} pairs "
          f"({c['labelled_pairs']} labelled), {c['identity_pairs']} identity pairs, {c['epoch_pairs']} pairs per epoch")
    if c["skipped_frames"]:
        print(f"skipped {c['skipped_frames']} bad frames (listed in the manifest)")
    r = manifest["rebalancing"]
    if r["enabled"] and r["rotation"] is None:
        print("rebalancing: no labelled pair of a training sequence, nothing to rebalance")
    elif r["enabled"]:
        print(f"rebalancing: rule {r['rule']}, a = {r['a']:g}, D = {r['D']:g}, "
              f"identity probability {r['identity_probability']:g}; rotation mu = {r['rotation']['mean']:.5f} rad, "
              f"sigma = {r['rotation']['std']:.5f}; translation mu = {r['translation']['mean']:.4f} m, "
              f"sigma = {r['translation']['std']:.4f}")
        print(f"  {'rule':<12} {'added':>8} {'pairs':>8} {'paper (00-08)':>14}")
        for key in ("rotation", "translation", "both", "identity"):
            print(f"  {key:<12} {manifest['augmentation'][key]:>8} {manifest['augmentation_pairs'][key]:>8} "
                  f"{'~' + str(manifest['paper_augmentation'][key]):>14}")
    s = manifest["label_stats"]
    print("label mean " + " ".join(f"{v:+.4g}" for v in s["mean"]) + " | std " + " ".join(f"{v:.4g}" for v in s["std"]))
