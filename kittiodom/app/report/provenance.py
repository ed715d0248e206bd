"""Provenance: how every figure of a report was made (commands, configurations, versions, data)."""

from __future__ import annotations

import json
from pathlib import Path

from kittiodom.eval.report.document import Bullets, Code, Heading, Paragraph, Table
from kittiodom.eval.report.runs import EstimatorResult
from kittiodom.eval.report.training import TrainingRun
from kittiodom.provenance import command_line, package_versions


def display_path(path: Path) -> str:
    """``path`` relative to the working directory where it lies below it, else absolute."""
    p, cwd = path.resolve(), Path.cwd().resolve()
    return str(p.relative_to(cwd)) if p.is_relative_to(cwd) else str(p)


def provenance_blocks(
    results: list[EstimatorResult], sequences: list[str], training: list[TrainingRun], report_command: str,
    created: str,
) -> list:
    blocks: list = [Heading("Provenance")]
    versions = package_versions()
    blocks.append(Paragraph(f"Report written {created} by `{report_command}`."))
    blocks.append(Table(header=["package", "version (report)"], rows=[[k, v] for k, v in versions.items()],
                        align=["l", "l"]))

    first = results[0]
    root = (first.run.get("dataset") or {}).get("root", "—")
    seq_info = (first.run.get("dataset") or {}).get("sequences") or {}
    rows = []
    for s in sequences:
        info = seq_info.get(s) or {}
        sha = first.ground_truth_sha256(s)
        rows.append([s, str(info.get("frames", first.value(s, "frames") or "—")), f"`{sha}`" if sha else "—"])
    shown = display_path(Path(root)) if root != "—" else root
    blocks.append(Paragraph(f"Dataset `{shown}` (every result was checked to use the same ground truth):"))
    blocks.append(Table(header=["sequence", "frames", "ground truth sha256"], rows=rows, align=["l", "r", "l"]))

    groups: dict[Path, list[EstimatorResult]] = {}
    for r in results:
        groups.setdefault(r.source, []).append(r)
    for source, members in groups.items():
        first = members[0]
        blocks.append(Heading(f"Evaluation `{display_path(source)}`", 3))
        items = [f"evaluated {first.run.get('created', '—')} with kittiodom {first.run.get('version', '—')}, "
                 f"alignment `{first.run.get('align', first.metrics.get('align', '—'))}`"
                 + (f", frames `{first.run['frames']}`" if first.run.get("frames") else "")]
        if first.run.get("versions"):
            items.append("versions: " + ", ".join(f"{k} {v}" for k, v in first.run["versions"].items()))
        blocks.append(Bullets(items))
        commands = list(dict.fromkeys(command_line(r.run.get("command")) for r in members))
        blocks.append(Code("\n".join("$ " + c for c in commands), "console"))
        rows = []
        for r in members:
            est = r.run.get("estimator") or {}
            params = json.dumps(est.get("params") or {}, default=str)
            config = json.dumps(est.get("config") or {}, default=str)
            rows.append([r.label, f"`{est.get('spec', r.name)}`", f"`{params}`", f"`{config}`"])
        blocks.append(Table(header=["estimator", "spec", "--param", "configuration"], rows=rows,
                            align=["l", "l", "l", "l"]))

    for run in training:
        blocks.append(Heading(f"Training run {display_path(run.folder)}", 3))
        summary = {k: v for k, v in run.summary.items() if k not in ("history",)}
        if summary.get("command"):
            blocks.append(Code("$ " + command_line(summary.get("command")), "console"))
        compact = {k: summary[k] for k in ("version", "train_config", "sampling", "complete") if k in summary}
        if isinstance(summary.get("model_config"), dict):
            compact["model"] = summary["model_config"].get("name")
        if isinstance(summary.get("iterations"), list):
            compact["iterations"] = [{k: it.get(k) for k in ("iteration", "best_epoch", "epochs_done")}
                                     for it in summary["iterations"] if isinstance(it, dict)]
        blocks.append(Paragraph(f"Full record: `{display_path(run.folder / 'run.json')}`."))
        blocks.append(Code(json.dumps(compact, indent=2, default=str), "json"))
        for key in ("shards", "val_shards"):
            if isinstance(summary.get(key), str):
                blocks += _manifest_blocks(key, Path(summary[key]))
    return blocks


def _manifest_blocks(role: str, shards: Path) -> list:
    """What a training run's shards were made from: the prepare command and source checksums."""
    try:
        manifest = json.loads((shards / "manifest.json").read_text())
    except (OSError, json.JSONDecodeError):
        return [Paragraph(f"{role}: `{shards}` (manifest not readable)")]
    counts = manifest.get("counts") or {}
    sampling = (manifest.get("sampling") or {}).get("name", "—")
    items = [
        f"{role}: `{shards}`, prepared {manifest.get('created', '—')} from `{manifest.get('dataset', '—')}`",
        f"sampling `{sampling}`, {counts.get('frames', '—')} frames, {counts.get('pairs', '—')} pairs, "
        f"augmentation {json.dumps(manifest.get('augmentation', {}))}",
    ]
    if manifest.get("command"):
        items.append(f"command: `{command_line(['kittiodom', *manifest['command']])}`")
    rows = []
    for seq, info in sorted((manifest.get("sequences") or {}).items()):
        for kind, src in sorted(((info or {}).get("sources") or {}).items()):
            if isinstance(src, dict) and src.get("sha256"):
                rows.append([seq, kind, f"`{src['sha256']}`"])
    blocks: list = [Bullets(items)]
    if rows:
        blocks.append(Table(header=["sequence", "source", "sha256"], rows=rows, align=["l", "l", "l"]))
    return blocks
