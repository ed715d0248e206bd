"""The ``prepare`` pipeline: sample frames, label and rebalance pairs, write HDF5 shards (``docs/prepare.md``).

>>> from kittiodom.prepare import PrepareRequest, prepare
>>> manifest = prepare(PrepareRequest(dataset="KITTI_ROOT", out="SHARDS_DIR", sequences=["00-08"]))

Steps: :func:`~kittiodom.prepare.plan.plan_sequence` checks a sequence's files and lists its
frames; :func:`~kittiodom.prepare.frames.sample_frames` samples them (in worker processes) into
frame shards, reusing complete unchanged ones; :func:`~kittiodom.prepare.pairs.label_pairs` labels
and rebalances the pairs; :func:`prepare` writes the index and, last, the manifest (their format
beside its reader, :mod:`kittiodom.shards`). h5py, Patchwork++ and fpsample are imported only
where they are used.
"""

from __future__ import annotations

from pathlib import Path

from kittiodom.atomic import claim_output_dir, discard_if_unused, mark_output_dir, output_kind, output_lock
from kittiodom.dataset import parse_sequences
from kittiodom.executor import check_workers, scheduled
from kittiodom.folder_dataset import PREFIX, FolderDataset, dataset_root, open_dataset, select_sequences
from kittiodom.prepare.frames import FPS_SEED, sample_frames
from kittiodom.prepare.pairs import LabelledPairs, consecutive_pairs, label_pairs, rebalancing_record
from kittiodom.prepare.plan import PrepareRequest, SequencePlan, plan_sequence
from kittiodom.provenance import header, invoked_as_kittiodom
from kittiodom.rebalance import RebalanceConfig
from kittiodom.sampling import SamplingConfig
from kittiodom.shards import (
    FRAMES_DIR,
    INDEX,
    MANIFEST,
    index_columns,
    manifest_record,
    write_index,
    write_manifest,
)
from kittiodom.validate import MAX_SEED, check_number

__all__ = ["OUTPUT_KIND", "PrepareRequest", "prepare", "summary"]

OUTPUT_KIND = "prepare"
"""The ``kind`` of a shards folder (:func:`kittiodom.atomic.claim_output_dir`)."""
PROVENANCE_KIND = "kittiodom-shards"
"""The ``kind`` of the manifest's provenance header (:func:`kittiodom.provenance.header`)."""


def prepare(request: PrepareRequest) -> dict:
    """Prepare shards as ``request`` says (see :func:`_prepare`), one run at a time per ``--out``."""
    with output_lock(Path(request.out), "--out"), discard_if_unused(request.out):
        check_workers(request.workers, request.scheduler)
        if request.dry_run:
            return _prepare(request)
        out = Path(request.out).resolve()
        shared = {"--dataset": (dataset_root(request.dataset), "dir"),
                  "--out (write)": (out if out.is_dir() else out.parent, "dir")}
        with scheduled(request.scheduler, shared) as client:
            return _prepare(request, client)


def _configs(request: PrepareRequest) -> tuple[SamplingConfig, RebalanceConfig]:
    """The checked sampling and rebalancing configurations of ``request`` (one-line errors)."""
    check_number("--crop", request.crop, 0.01, 1000.0)
    config = SamplingConfig.parse(request.sampling, crop=request.crop)
    rebalance_config = RebalanceConfig(request.a, request.D, request.identity_probability, request.rule)
    check_number("--seed", request.seed, 0, MAX_SEED, integer=True)
    check_number("--max-shard-mb", request.max_shard_mb, 0.001, 65536.0)
    for name, value in (("--a", request.a), ("--D", request.D), ("--identity-probability", request.identity_probability)):
        check_number(name, value)
    return config, rebalance_config


def _prepare(request: PrepareRequest, client=None) -> dict:
    """Run the whole preparation; returns the manifest written (last) to ``OUT/manifest.json``.

    Raises :class:`InputError` for bad input, and for an ``OUT`` that is not a shards folder
    (:func:`kittiodom.atomic.claim_output_dir`: nothing of anyone else's is deleted or replaced);
    an interrupted or changed run resumes, reusing every complete frame shard whose inputs are
    unchanged.
    """
    config, rebalance_config = _configs(request)
    dataset = open_dataset(request.dataset)
    folder = isinstance(dataset, FolderDataset)
    sequences = select_sequences(dataset, request.sequences if request.sequences or folder else ["00-08"])
    train = set(parse_sequences(request.train_sequences))
    out = Path(request.out)
    claim_output_dir(out, OUTPUT_KIND, inputs=[dataset_root(request.dataset)])

    skipped: list[dict] = []
    plans = [plan_sequence(dataset.sequence(s), skipped, request.dry_run, request.skip_bad) for s in sequences]
    out.mkdir(parents=True, exist_ok=True)
    if output_kind(out) != OUTPUT_KIND:
        mark_output_dir(out, OUTPUT_KIND)
    shard_names, frame_table, storage = [], None, None
    kept = {plan.id: plan.frames for plan in plans}
    if not request.dry_run:
        (out / MANIFEST).unlink(missing_ok=True)  # the manifest is the commit point: none while shards may change
        shard_names, frame_table, storage = sample_frames(plans, config, request, skipped, client)
        kept = {}
        for s, f in zip(frame_table["sequence"], frame_table["frame"], strict=True):
            kept.setdefault(s, []).append(f)

    labelled = label_pairs(consecutive_pairs(plans, kept), train, rebalance_config, request.augment, request.seed)
    head = {
        "provenance": header(PROVENANCE_KIND, None if invoked_as_kittiodom() else []),  # [] from Python
        "dry_run": request.dry_run,
        "dataset": f"{PREFIX}{dataset.root.resolve()}" if folder else str(Path(request.dataset).resolve()),
    }
    body = {
        "seed": request.seed,
        "skip_bad": request.skip_bad,
        **rebalancing_record(labelled, rebalance_config, request.augment, train),
        "label_stats": labelled.label_stats,
        "counts": _counts(plans, kept, labelled, frame_table, skipped),
        "skipped": skipped,
        "sequences": {plan.id: _sequence_record(plan, kept, labelled, train) for plan in plans},
        "storage": storage.to_dict() if storage else None,
        "shards": shard_names,
    }
    manifest = manifest_record(head, {**config.to_dict(), "fps_seed": FPS_SEED}, body)
    if not request.dry_run:
        manifest["shard_bytes"] = {name: (out / FRAMES_DIR / name).stat().st_size for name in shard_names}
        write_index(out / INDEX, shard_names,
                    *index_columns(frame_table, labelled.pairs, labelled.vectors, labelled.rebalanced))
    write_manifest(out, manifest)
    return manifest


def _counts(plans: list[SequencePlan], kept: dict[str, list[int]], labelled: LabelledPairs, frame_table: dict | None,
            skipped: list[dict]) -> dict:
    """The manifest's ``counts``."""
    n, n_identity = len(labelled.pairs.T), labelled.identity_pairs
    return {
        "sequences": len(plans),
        "frames": sum(len(v) for v in kept.values()),
        "pairs": n + n_identity,
        "consecutive_pairs": n,
        "labelled_pairs": int(labelled.pairs.labelled.sum()),
        "identity_pairs": n_identity,
        "epoch_pairs": int(labelled.rebalanced["repeats"].sum()) + n_identity,
        "repeated_frames": int(sum(frame_table["repeated"])) if frame_table else 0,
        "skipped_frames": len(skipped),
    }


def _sequence_record(plan: SequencePlan, kept: dict[str, list[int]], labelled: LabelledPairs, train: set[str]) -> dict:
    """The manifest's entry of one sequence: its frames, pairs, ``Tr`` and source files."""
    return {
        "has_poses": plan.has_poses,
        "frames": len(kept.get(plan.id, [])),
        "pairs": sum(1 for s in labelled.pairs.sequence if s == plan.id),
        "train": plan.id in train,
        "Tr": plan.Tr.tolist() if plan.Tr is not None else None,
        "sources": plan.sources,
    }


def summary(manifest: dict) -> str:
    """Counts, label statistics and the rebalancing counts beside the paper's (several lines)."""
    c = manifest["counts"]
    kind = "dry run: " if manifest["dry_run"] else ""
    lines = [f"{kind}{c['sequences']} sequences, {c['frames']} frames, {c['consecutive_pairs']} pairs "
             f"({c['labelled_pairs']} labelled), {c['identity_pairs']} identity pairs, "
             f"{c['epoch_pairs']} pairs per epoch"]
    if c["skipped_frames"]:
        lines.append(f"skipped {c['skipped_frames']} bad frames (listed in the manifest)")
    r = manifest["rebalancing"]
    if r["enabled"] and r["rotation"] is None:
        lines.append("rebalancing: no labelled pair of a training sequence, nothing to rebalance")
    elif r["enabled"]:
        lines.append(f"rebalancing: rule {r['rule']}, a = {r['a']:g}, D = {r['D']:g}, "
                     f"identity probability {r['identity_probability']:g}; rotation mu = {r['rotation']['mean']:.5f} "
                     f"rad, sigma = {r['rotation']['std']:.5f}; translation mu = {r['translation']['mean']:.4f} m, "
                     f"sigma = {r['translation']['std']:.4f}")
        lines.append(f"  {'rule':<12} {'added':>8} {'pairs':>8} {'paper (00-08)':>14}")
        for key in ("rotation", "translation", "both", "identity"):
            lines.append(f"  {key:<12} {manifest['augmentation'][key]:>8} {manifest['augmentation_pairs'][key]:>8} "
                         f"{'~' + str(manifest['paper_augmentation'][key]):>14}")
    s = manifest["label_stats"]
    lines.append("label mean " + " ".join(f"{v:+.4g}" for v in s["mean"])
                 + " | std " + " ".join(f"{v:.4g}" for v in s["std"]))
    return "\n".join(lines)
