"""Provenance: how every figure of a report was made (commands, configurations, versions, data).

Each producer's record is read for its provenance header (:func:`kittiodom.provenance.read_header`);
paths are shown as the user gave them (a RESULT_DIR as typed, a model folder as the estimator
named it) and recorded absolute paths below the working directory relative to it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from kittiodom.app.report.document import Bullets, Code, Heading, Paragraph, Table, code
from kittiodom.app.report.runs import EstimatorResult
from kittiodom.errors import InputError
from kittiodom.estimators.deep.runfolder import RunFolder
from kittiodom.provenance import command_line, read_header
from kittiodom.shards import read_manifest


def display_path(path: str | os.PathLike) -> str:
    """A recorded path as shown: relative ones as they are, absolute ones below the working
    directory relative to it, others as recorded."""
    p = Path(path)
    if not p.is_absolute():
        return str(path)
    cwd = Path.cwd().resolve()
    return str(p.relative_to(cwd)) if p.is_relative_to(cwd) else str(p)


def recorded_header(record: dict, path: Path) -> dict:
    """The provenance header of a producer's record; empty when it has none (an older output)."""
    try:
        return read_header(record, path)
    except InputError:
        return {}


def provenance_blocks(
    results: list[EstimatorResult], sequences: list[str], training: list[RunFolder], header: dict,
) -> list:
    """The report's Provenance section; ``header`` is the report's own provenance header."""
    blocks: list = [Heading("Provenance")]
    blocks.append(Paragraph(f"Report written {header['created']} by {code(command_line(header['command']))}."))
    blocks.append(Table(header=["package", "version (report)"], rows=[[k, v] for k, v in header["versions"].items()],
                        align=["l", "l"]))

    first = results[0]
    root = first.dataset.get("root")
    seq_info = first.dataset.get("sequences") or {}
    rows = []
    for s in sequences:
        info = seq_info.get(s) or {}
        sha = first.ground_truth_sha256(s)
        rows.append([s, str(info.get("frames", first.value(s, "frames") or "—")), f"{code(sha)}" if sha else "—"])
    shown = display_path(root) if root else "—"
    blocks.append(Paragraph(f"Dataset {code(shown)} (every result was checked to use the same ground truth):"))
    blocks.append(Table(header=["sequence", "frames", "ground truth sha256"], rows=rows, align=["l", "r", "l"]))

    groups: dict[str, list[EstimatorResult]] = {}
    for r in results:
        groups.setdefault(r.source, []).append(r)
    for source, members in groups.items():
        first = members[0]
        head = recorded_header(first.run, first.run_path)
        blocks.append(Heading(f"Evaluation {code(source)}", 3))
        items = [f"evaluated {head.get('created', '—')} with kittiodom {head.get('version', '—')}, "
                 f"alignment {code(first.align)}" + (f", frames {code(first.run['frames'])}" if first.run.get("frames") else "")]
        if head.get("versions"):
            items.append("versions: " + ", ".join(f"{k} {v}" for k, v in head["versions"].items()))
        blocks.append(Bullets(items))
        commands = list(dict.fromkeys(command_line(recorded_header(r.run, r.run_path).get("command"))
                                      for r in members))
        blocks.append(Code("\n".join("$ " + c for c in commands), "console"))
        rows = []
        for r in members:
            est = r.estimator
            params = json.dumps(est.get("params") or {}, default=str)
            config = json.dumps(est.get("config") or {}, default=str)
            rows.append([r.label, f"{code(est.get('spec', r.name))}", f"{code(params)}", f"{code(config)}"])
        blocks.append(Table(header=["estimator", "spec", "--param", "configuration"], rows=rows,
                            align=["l", "l", "l", "l"]))

    for run in training:
        blocks.append(Heading(f"Training run {run.shown}", 3))
        command = recorded_header(run.summary, run.record).get("command")
        if command:
            blocks.append(Code("$ " + command_line(command), "console"))
        blocks.append(Paragraph(f"Full record: {code(f'{run.shown}/{run.record.name}')}."))
        blocks.append(Code(json.dumps(run.compact(), indent=2, default=str), "json"))
        for role, shards in run.shards().items():
            blocks += _manifest_blocks(role, shards)
    return blocks


def _manifest_blocks(role: str, shards: str) -> list:
    """What a training run's shards were made from: the prepare command and source checksums."""
    shown = display_path(shards)
    try:
        manifest = read_manifest(shards)
    except InputError:
        return [Paragraph(f"{role}: {code(shown)} (manifest not readable)")]
    head = recorded_header(manifest, Path(shards))
    counts = manifest.get("counts") or {}
    sampling = (manifest.get("sampling") or {}).get("name", "—")
    dataset = manifest.get("dataset")
    items = [
        f"{role}: {code(shown)}, prepared {head.get('created', '—')} from {code(display_path(dataset) if dataset else '—')}",
        f"sampling {code(sampling)}, {counts.get('frames', '—')} frames, {counts.get('pairs', '—')} pairs, "
        f"augmentation {json.dumps(manifest.get('augmentation', {}))}",
    ]
    if head.get("command"):
        items.append(f"command: {code(command_line(head['command']))}")
    rows = []
    for seq, info in sorted((manifest.get("sequences") or {}).items()):
        for kind, src in sorted(((info or {}).get("sources") or {}).items()):
            if isinstance(src, dict) and src.get("sha256"):
                rows.append([seq, kind, f"{code(src['sha256'])}"])
    blocks: list = [Bullets(items)]
    if rows:
        blocks.append(Table(header=["sequence", "source", "sha256"], rows=rows, align=["l", "l", "l"]))
    return blocks
