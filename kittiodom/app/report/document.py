"""A tiny document model rendered both as GitHub-flavoured Markdown and as self-contained HTML.

Inline text supports ``**bold**`` and ```code``` only; everything else is literal (escaped for
HTML, ``|`` escaped inside Markdown tables). Images are files beside the report; the HTML
embeds them as base64 ``data:`` URIs so that it needs neither the files nor a network.
"""

from __future__ import annotations

import base64
import html
import re
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Heading:
    text: str
    level: int = 2


@dataclass
class Paragraph:
    text: str


@dataclass
class Bullets:
    items: list[str]


@dataclass
class Table:
    header: list[str]
    rows: list[list[str]]
    align: list[str] | None = None
    """Per column ``"l"`` or ``"r"``; default: first column left, the rest right."""
    caption: str | None = None
    groups: list[tuple[str, int]] | None = None
    """Optional header row above the columns (HTML only): ``[(label, columns spanned)]``."""
    muted_from: int | None = None
    """Columns from this index on are shown muted (HTML only; e.g. quoted figures)."""


@dataclass
class Image:
    path: str
    """Relative to the report folder."""
    alt: str
    caption: str | None = None


@dataclass
class Code:
    text: str
    language: str = ""


@dataclass
class Document:
    title: str
    blocks: list = field(default_factory=list)

    def add(self, *blocks) -> None:
        self.blocks.extend(blocks)


_INLINE = re.compile(r"\*\*(.+?)\*\*|`([^`]+)`|\*([^*\s][^*]*)\*")


def _inline_html(text: str) -> str:
    out, pos = [], 0
    for m in _INLINE.finditer(text):
        out.append(html.escape(text[pos:m.start()]))
        if m.group(1) is not None:
            out.append(f"<strong>{html.escape(m.group(1))}</strong>")
        elif m.group(2) is not None:
            out.append(f"<code>{html.escape(m.group(2))}</code>")
        else:
            out.append(f"<em>{html.escape(m.group(3))}</em>")
        pos = m.end()
    out.append(html.escape(text[pos:]))
    return "".join(out)


def _md_text(text: str) -> str:
    """Inline text for Markdown: ``&``, ``<`` and ``>`` outside code spans as HTML entities, so that
    text from the inputs (a title, a label) is shown, never run as HTML by a Markdown viewer."""
    out, pos = [], 0
    for m in _INLINE.finditer(text):
        out.append(html.escape(text[pos:m.start()], quote=False))
        out.append(m.group(0) if m.group(2) is not None else html.escape(m.group(0), quote=False))
        pos = m.end()
    out.append(html.escape(text[pos:], quote=False))
    return "".join(out)


def _md_cell(text: str) -> str:
    return _md_text(text).replace("|", "\\|").replace("\n", " ")


def _aligns(table: Table) -> list[str]:
    return table.align or ["l"] + ["r"] * (len(table.header) - 1)


def to_markdown(doc: Document) -> str:
    """The document as GitHub-flavoured Markdown."""
    lines = [f"# {_md_text(doc.title)}", ""]
    for b in doc.blocks:
        if isinstance(b, Heading):
            lines += ["#" * b.level + " " + _md_text(b.text), ""]
        elif isinstance(b, Paragraph):
            lines += [_md_text(b.text), ""]
        elif isinstance(b, Bullets):
            lines += [f"- {_md_text(item)}" for item in b.items] + [""]
        elif isinstance(b, Table):
            if b.caption:
                lines += [_md_text(b.caption), ""]
            lines.append("| " + " | ".join(_md_cell(h) for h in b.header) + " |")
            lines.append("|" + "|".join("---:" if a == "r" else ":---" for a in _aligns(b)) + "|")
            for row in b.rows:
                lines.append("| " + " | ".join(_md_cell(c) for c in row) + " |")
            lines.append("")
        elif isinstance(b, Image):
            lines += [f"![{_md_text(b.alt)}]({b.path})", ""]
            if b.caption:
                lines += [f"*{_md_text(b.caption)}*", ""]
        elif isinstance(b, Code):
            lines += [f"```{b.language}", b.text.rstrip("\n"), "```", ""]
        else:  # pragma: no cover - programming error
            raise TypeError(f"unknown block {b!r}")
    return "\n".join(lines).rstrip("\n") + "\n"


_LATEX_SPECIAL = {"&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{", "}": r"\}",
                  "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "\\": r"\textbackslash{}",
                  "°": r"\textdegree{}", "–": "--", "—": "--"}


def _latex_inline(text: str) -> str:
    def esc(t: str) -> str:
        return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in t)

    out, pos = [], 0
    for m in _INLINE.finditer(text):
        out.append(esc(text[pos:m.start()]))
        if m.group(1) is not None:
            out.append(r"\textbf{" + esc(m.group(1)) + "}")
        elif m.group(2) is not None:
            out.append(r"\texttt{" + esc(m.group(2)) + "}")
        else:
            out.append(r"\emph{" + esc(m.group(3)) + "}")
        pos = m.end()
    out.append(esc(text[pos:]))
    return "".join(out)


def table_to_latex(table: Table, caption: str = "") -> str:
    """A booktabs ``tabular`` of ``table`` (bold kept), ready to paste into a paper."""
    spec = "".join("r" if a == "r" else "l" for a in _aligns(table))
    lines = [r"\begin{table}[t]", r"\centering", r"\begin{tabular}{" + spec + "}", r"\toprule",
             " & ".join(_latex_inline(h) for h in table.header) + r" \\", r"\midrule"]
    lines += [" & ".join(_latex_inline(c) for c in row) + r" \\" for row in table.rows]
    lines += [r"\bottomrule", r"\end{tabular}"]
    if caption:
        lines.append(r"\caption{" + _latex_inline(caption) + "}")
    lines.append(r"\end{table}")
    return "\n".join(lines) + "\n"


_CSS = """
body{font-family:-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#1f2328;line-height:1.45}
h1{border-bottom:1px solid #d0d7de;padding-bottom:.3em}h2{border-bottom:1px solid #d0d7de;padding-bottom:.2em;
margin-top:1.6em}
table{border-collapse:collapse;margin:.6em 0 1.2em;font-size:.92em}
th,td{border:1px solid #d0d7de;padding:4px 9px}th{background:#f6f8fa}tr:nth-child(even) td{background:#fbfcfd}
td.r,th.r{text-align:right}td.l,th.l{text-align:left}td:first-child{white-space:nowrap}
td.q,th.q{color:#57606a;background:#f3f4f6;font-style:italic}th.g{text-align:center;font-weight:600}
figure{margin:1em 0}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-style:italic;color:#57606a;font-size:.9em}
code{background:#f6f8fa;padding:.1em .3em;border-radius:4px;font-size:.9em}
pre{background:#f6f8fa;padding:.8em;overflow-x:auto;font-size:.85em}pre code{background:none;padding:0}
.caption{color:#57606a}
"""

# Everything the page needs is inline; the policy forbids any fetch, so a viewer needs no network.
_CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"


def to_html(doc: Document, root: Path) -> str:
    """The document as one self-contained HTML page; image files are read from ``root``."""
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f'<meta http-equiv="Content-Security-Policy" content="{_CSP}">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{html.escape(doc.title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{_inline_html(doc.title)}</h1>",
    ]
    for b in doc.blocks:
        if isinstance(b, Heading):
            parts.append(f"<h{b.level}>{_inline_html(b.text)}</h{b.level}>")
        elif isinstance(b, Paragraph):
            parts.append(f"<p>{_inline_html(b.text)}</p>")
        elif isinstance(b, Bullets):
            parts.append("<ul>" + "".join(f"<li>{_inline_html(i)}</li>" for i in b.items) + "</ul>")
        elif isinstance(b, Table):
            aligns = _aligns(b)
            if b.caption:
                parts.append(f'<p class="caption">{_inline_html(b.caption)}</p>')
            muted = b.muted_from if b.muted_from is not None else len(b.header)
            classes = [f"{a} q" if i >= muted else a for i, a in enumerate(aligns)]
            head = "".join(f'<th class="{c}">{_inline_html(h)}</th>' for h, c in zip(b.header, classes, strict=True))
            if b.groups:
                head = "</tr><tr>".join([
                    "".join(f'<th colspan="{n}" class="g">{_inline_html(label)}</th>' for label, n in b.groups),
                    head,
                ])
            body = "".join(
                "<tr>" + "".join(f'<td class="{c}">{_inline_html(v)}</td>' for v, c in zip(row, classes, strict=True))
                + "</tr>"
                for row in b.rows
            )
            parts.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
        elif isinstance(b, Image):
            data = base64.b64encode((root / b.path).read_bytes()).decode("ascii")
            cap = f"<figcaption>{_inline_html(b.caption)}</figcaption>" if b.caption else ""
            parts.append(f'<figure><img alt="{html.escape(b.alt)}" src="data:image/png;base64,{data}">{cap}</figure>')
        elif isinstance(b, Code):
            parts.append(f"<pre><code>{html.escape(b.text)}</code></pre>")
        else:  # pragma: no cover - programming error
            raise TypeError(f"unknown block {b!r}")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
