"""The ``evaluate`` job: run (or read) estimators over sequences, score, and write results.

Results of each (estimator, sequence) are kept in a staging folder beside ``OUT_DIR`` as they
complete, so an interrupted run resumes; ``OUT_DIR`` appears only when everything is written.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import re
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kittiodom import __version__, kitti
from kittiodom.atomic import read_json, write_json
from kittiodom.dataset import KittiOdometry, Sequence, parse_sequences
from kittiodom.errors import InputError, KittiodomError
from kittiodom.trajectory import Trajectory

RUN_KIND = "kittiodom-evaluate"
COMPARISON_KIND = "kittiodom-comparison"


@dataclass
class EvaluateRequest:
    """What ``kittiodom evaluate`` was asked to do."""

    estimators: list[tuple[str, dict[str, str]]]
    dataset: str
    sequences: list[str]
    out: str
    align: str = "none"
    frames: str | None = None
    keep_going: bool = False
    plots: bool = True
    progress: bool = True
    command: list[str] = field(default_factory=lambda: list(sys.argv))


def _labels(specs: list[str]) -> list[str]:
    labels: list[str] = []
    for spec in specs:
        name, sep, arg = spec.partition(":")
        base = name if not sep else f"{name}-{Path(arg.rstrip('/')).name or 'arg'}"
        base = re.sub(r"[^A-Za-z0-9_.+-]", "_", base)
        label, n = base, 2
        while label in labels:
            label, n = f"{base}-{n}", n + 1
        labels.append(label)
    return labels


def _parse_frames(spec: str | None) -> tuple[int, int] | None:
    if spec is None:
        return None
    m = re.fullmatch(r"(\d*):(\d*)", spec)
    if not m:
        raise InputError(f"--frames expects A:B, got {spec!r}")
    lo = int(m.group(1) or 0)
    hi = int(m.group(2)) if m.group(2) else 1 << 62
    if hi <= lo + 1:
        raise InputError(f"--frames {spec}: need at least two frames")
    return lo, hi


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise InputError("output path exists and is not a folder", out)
    if out.is_dir() and any(out.iterdir()):
        if not ((out / "run.json").is_file() or (out / "comparison.json").is_file()):
            raise InputError("output folder is not empty and holds no earlier evaluation; refusing to replace it", out)


def _gt_info(seq: Sequence) -> dict:
    if not seq.has_poses:
        return {"ground_truth_sha256": None, "frames": len(seq)}
    from kittiodom.eval.results import sha256_file

    return {"ground_truth_sha256": sha256_file(seq.poses_file), "frames": len(seq.ground_truth)}


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": sys.version.split()[0], "kittiodom": __version__}
    for pkg in ("numpy", "scipy", "open3d", "kiss-icp", "torch"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            pass
    return out


def _obtain(estimator, label: str, seq: Sequence, frames, request: EvaluateRequest, cache: Path):
    """The estimate of ``seq``: from the staging cache, or by running/reading the estimator."""
    from kittiodom.estimators.runner import run_sequence

    if getattr(estimator, "input_kind", "raw") == "none":  # files: read them afresh, exactly
        return run_sequence(estimator, seq).trajectory, None, []
    traj_file = cache / f"{seq.id}.txt"
    meta_file = cache / f"{seq.id}.json"
    if traj_file.is_file() and meta_file.is_file():
        meta = read_json(meta_file, "cached run")
        traj = kitti.read_poses(traj_file)
        timings = np.array(meta["timings"]) if meta.get("timings") is not None else None
        return traj, timings, meta["failures"]
    if not seq.has_scans:
        raise InputError(f"sequence {seq.id} has no scans for estimator {label!r}", seq.velodyne_dir)
    sel = seq.scan_frames
    if frames is not None:
        sel = sel[(sel >= frames[0]) & (sel < frames[1])]
        if len(sel) < 2:
            raise InputError(f"sequence {seq.id}: fewer than two scans in frames {request.frames}", seq.velodyne_dir)
    result = run_sequence(estimator, seq, sel, keep_going=request.keep_going, show_progress=request.progress)
    timings = np.stack([result.trajectory.frames, result.step_seconds, result.load_seconds], axis=1)
    kitti.write_poses(traj_file, result.trajectory, with_index=True)
    write_json(meta_file, {"timings": timings.tolist(), "failures": result.failures, "gaps": result.gaps})
    return kitti.read_poses(traj_file), timings, result.failures


def _check_estimate(est: Trajectory, seq: Sequence, source: Path | None) -> None:
    gt = seq.ground_truth
    where = source if source is not None else seq.poses_file
    if source is not None and est.is_dense and len(est) != len(gt):
        raise InputError(f"estimate has {len(est)} poses but the ground truth {seq.poses_file} has {len(gt)}", where)
    if len(est) and est.frames[-1] >= len(gt):
        raise InputError(f"estimate has frame {int(est.frames[-1])}; the ground truth has {len(gt)} frames", where)
    if len(est) < 2:
        raise InputError("estimate needs at least two poses", where)


def evaluate(request: EvaluateRequest) -> dict[str, dict]:
    """Run the request; returns ``{label: metrics document}``. Raises :class:`KittiodomError`."""
    from kittiodom.estimators import registry

    out = Path(request.out).resolve()
    _check_out(out)
    dataset = KittiOdometry(request.dataset)
    seq_ids = parse_sequences(request.sequences)
    sequences = [dataset.sequence(s) for s in seq_ids]
    frames = _parse_frames(request.frames)
    estimators = [registry.create(spec, params) for spec, params in request.estimators]
    labels = _labels([spec for spec, _ in request.estimators])
    for seq in sequences:  # read every ground truth up front: a bad file fails before any work
        if seq.has_poses:
            _ = seq.ground_truth
    for est in estimators:
        if est.input_kind != "none":
            for seq in sequences:
                _ = seq.Tr
    state = {
        "estimators": [[spec, params] for spec, params in request.estimators],
        "dataset": str(Path(request.dataset).resolve()),
        "frames": request.frames,
        "keep_going": request.keep_going,
    }
    key = hashlib.sha256(json.dumps(state, sort_keys=True).encode()).hexdigest()[:16]
    staging = out.parent / f".{out.name}.partial-{key}"
    for old in out.parent.glob(f".{out.name}.partial-*"):
        if old != staging:
            shutil.rmtree(old, ignore_errors=True)
    staging.mkdir(parents=True, exist_ok=True)
    build = staging / "build"
    shutil.rmtree(build, ignore_errors=True)
    docs: dict[str, dict] = {}
    multi = len(estimators) > 1
    for est, label, (spec, params) in zip(estimators, labels, request.estimators, strict=True):
        folder = build / label if multi else build
        docs[label] = _evaluate_one(
            est, label, spec, params, sequences, frames, request, staging / "cache" / label, folder
        )
    if multi:
        _write_comparison(build, docs, sequences, request)
    from kittiodom.eval.results import format_table

    if out.exists():  # move the earlier evaluation aside first, so `out` is never half-written
        aside = staging / "previous"
        out.rename(aside)
    build.rename(out)
    shutil.rmtree(staging, ignore_errors=True)
    print(format_table(docs))
    print(f"results written to {out}")
    return docs


def _evaluate_one(est, label, spec, params, sequences, frames, request, cache, folder) -> dict:
    from kittiodom.eval.metrics import evaluate_sequence
    from kittiodom.eval.results import write_metrics, write_sequence_tables

    cache.mkdir(parents=True, exist_ok=True)
    folder.mkdir(parents=True, exist_ok=True)
    per_seq: dict[str, dict] = {}
    pooled_t, pooled_r = [], []
    all_failures = []
    scored: dict[str, tuple] = {}
    for seq in sequences:
        traj, timings, failures = _obtain(est, label, seq, frames, request, cache)
        source = est.trajectory_file(seq.id) if est.input_kind == "none" else None
        all_failures += [{"sequence": seq.id, **f} for f in failures]
        kitti.write_poses(folder / f"{seq.id}.txt", traj)
        extra = {
            "runtime_ms_per_frame": None,
            "fps": None,
            "failed_frames": len({f["frame"] for f in failures}),
        }
        if timings is not None and len(timings) > 1:
            step = timings[1:, 1]  # the first frame only initializes
            extra["runtime_ms_per_frame"] = float(step.mean() * 1000.0)
            extra["fps"] = float(1.0 / step.mean()) if step.mean() > 0 else None
            import pandas as pd

            from kittiodom.eval.results import write_csv

            write_csv(
                folder / f"{seq.id}_timings.csv",
                pd.DataFrame(timings, columns=["frame", "step_s", "load_s"]).astype({"frame": int}),
            )
        if not seq.has_poses:
            from kittiodom.eval.metrics import METRIC_KEYS

            per_seq[seq.id] = {**dict.fromkeys(METRIC_KEYS), "ground_truth": False, "frames": len(traj), **extra}
            continue
        _check_estimate(traj, seq, source)
        try:
            m = evaluate_sequence(seq.ground_truth, traj, request.align)
        except ValueError as exc:
            raise InputError(str(exc), source or seq.poses_file) from None
        per_seq[seq.id] = {**m.values, **extra, "ground_truth": True}
        pooled_t.append(m.segments.t_err)
        pooled_r.append(m.segments.r_err)
        (folder / "gt").mkdir(exist_ok=True)
        kitti.write_poses(folder / "gt" / f"{seq.id}.txt", seq.ground_truth)
        write_sequence_tables(folder, seq.id, m)
        scored[seq.id] = (m, traj)
        if request.plots:
            from kittiodom.eval.plots import plot_drift, plot_trajectories

            plots = folder / "plots"
            plot_trajectories(
                plots / f"{seq.id}_trajectory.png", seq.id, m.gt_aligned.poses, {label: m.est_aligned.poses}
            )
            plot_drift(plots / f"{seq.id}_drift_length.png", seq.id, {label: m.segments.by_length()}, "length")
            plot_drift(plots / f"{seq.id}_drift_speed.png", seq.id, {label: m.segments.by_speed()}, "speed")
    if all_failures:
        write_json(folder / "failures.json", all_failures)
    t = np.concatenate(pooled_t) if pooled_t else np.zeros(0)
    r = np.concatenate(pooled_r) if pooled_r else np.zeros(0)
    pooled = {
        "t_rel_pct": float(t.mean() * 100) if len(t) else None,
        "r_rel_deg_per_100m": float(np.degrees(r.mean()) * 100) if len(r) else None,
    }
    doc = write_metrics(folder, label, request.align, per_seq, pooled)
    write_json(
        folder / "run.json",
        {
            "kind": RUN_KIND,
            "version": __version__,
            "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "command": request.command,
            "estimator": {
                "name": est.name,
                "label": label,
                "spec": spec,
                "params": params,
                "config": est.describe_config(),
            },
            "align": request.align,
            "frames": request.frames,
            "dataset": {
                "root": str(Path(request.dataset).resolve()),
                "sequences": {s.id: _gt_info(s) for s in sequences},
            },
            "versions": _versions(),
        },
    )
    doc["_scored"] = scored
    return doc


def _write_comparison(build: Path, docs: dict[str, dict], sequences: list[Sequence], request: EvaluateRequest) -> None:
    import pandas as pd

    from kittiodom.eval.results import ALL_KEYS, write_csv

    rows = []
    for label, doc in docs.items():
        for seq, values in [*doc["sequences"].items(), ("mean", doc["mean"])]:
            rows.append({"estimator": label, "sequence": seq, **{k: values.get(k) for k in ALL_KEYS}})
    write_csv(build / "comparison.csv", pd.DataFrame(rows, columns=["estimator", "sequence", *ALL_KEYS]))
    best = {}
    for seq in [s.id for s in sequences] + ["mean"]:
        vals = {
            lab: (d["mean"] if seq == "mean" else d["sequences"].get(seq, {})).get("t_rel_pct")
            for lab, d in docs.items()
        }
        vals = {k: v for k, v in vals.items() if v is not None}
        if vals:
            best[seq] = min(vals, key=vals.get)
    write_json(
        build / "comparison.json",
        {
            "kind": COMPARISON_KIND,
            "version": __version__,
            "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "command": request.command,
            "estimators": list(docs),
            "sequences": [s.id for s in sequences],
            "align": request.align,
            "best_t_rel": best,
            "mean": {label: d["mean"] for label, d in docs.items()},
        },
    )
    if request.plots:
        from kittiodom.eval.plots import plot_drift, plot_trajectories

        for seq in sequences:
            have = {lab: d["_scored"][seq.id] for lab, d in docs.items() if seq.id in d.get("_scored", {})}
            if not have:
                continue
            gt = next(iter(have.values()))[0].gt_aligned.poses
            plot_trajectories(
                build / "plots" / f"{seq.id}_trajectory.png",
                seq.id,
                gt,
                {lab: m.est_aligned.poses for lab, (m, _) in have.items()},
            )
            plot_drift(
                build / "plots" / f"{seq.id}_drift_length.png",
                seq.id,
                {lab: m.segments.by_length() for lab, (m, _) in have.items()},
                "length",
            )
            plot_drift(
                build / "plots" / f"{seq.id}_drift_speed.png",
                seq.id,
                {lab: m.segments.by_speed() for lab, (m, _) in have.items()},
                "speed",
            )


__all__ = ["EvaluateRequest", "evaluate", "KittiodomError"]
