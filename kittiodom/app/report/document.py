r"""A tiny document model rendered both as GitHub-flavoured Markdown and as self-contained HTML.

Inline text supports ``**bold**``, ``*emphasis*`` and ```code``` (:func:`code` for any text) only;
everything else is literal: escaped for HTML, and for Markdown kept on one line with ``\``, ``<``,
``>``, ``&`` and the bracket that would close a link escaped (``|`` too inside tables), so that text
from the inputs never becomes a link, a heading, a table or HTML. Images are files beside the report; the HTML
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
    name: str | None = None
    """File stem of the table's CSV and LaTeX in ``tables/`` (``None``: not written on its own)."""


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


_INLINE = re.compile(r"\*\*(?P<bold>.+?)\*\*|`` (?P<code2>.+?) ``|`(?P<code>[^`]+)`|\*(?P<em>[^*\s][^*]*)\*")


def code(text: str) -> str:
    """``text`` as an inline code span (a label, a path, a command), whatever it holds: a text with a
    backtick gets a double-backtick span (CommonMark), line breaks become spaces."""
    text = " ".join(str(text).splitlines())
    return f"`` {text} ``" if "`" in text else f"`{text}`"


def _code_of(m: re.Match) -> str | None:
    return m.group("code2") if m.group("code2") is not None else m.group("code")


def _inline_html(text: str) -> str:
    out, pos = [], 0
    for m in _INLINE.finditer(text):
        out.append(html.escape(text[pos:m.start()]))
        if m.group("bold") is not None:
            out.append(f"<strong>{html.escape(m.group('bold'))}</strong>")
        elif _code_of(m) is not None:
            out.append(f"<code>{html.escape(_code_of(m))}</code>")
        else:
            out.append(f"<em>{html.escape(m.group('em'))}</em>")
        pos = m.end()
    out.append(html.escape(text[pos:]))
    return "".join(out)


_MD_ACTIVE = re.compile(r"(\\|\](?=[(\[]))")


def _md_plain(text: str) -> str:
    """Text outside code spans for Markdown: one line; ``&``, ``<``, ``>`` as entities, backslashes and the
    ``]`` of ``](`` / ``][`` escaped, so that text from the inputs (a title, a label) is shown as written,
    never run as HTML, a link, an image, a heading or a table row by a Markdown viewer."""
    return _MD_ACTIVE.sub(r"\\\1", html.escape(" ".join(text.splitlines()), quote=False))


def _md_text(text: str) -> str:
    """Inline text for Markdown: code spans as they are, everything else through :func:`_md_plain`."""
    out, pos = [], 0
    for m in _INLINE.finditer(text):
        out.append(_md_plain(text[pos:m.start()]))
        if _code_of(m) is not None:
            out.append(" ".join(m.group(0).splitlines()))
        elif m.group("bold") is not None:
            out.append(f"**{_md_plain(m.group('bold'))}**")
        else:
            out.append(f"*{_md_plain(m.group('em'))}*")
        pos = m.end()
    out.append(_md_plain(text[pos:]))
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
            fence = "`" * max(3, 1 + max((len(run) for run in re.findall("`+", b.text)), default=0))
            lines += [f"{fence}{b.language}", b.text.rstrip("\n"), fence, ""]
        else:  # pragma: no cover - programming error
            raise TypeError(f"unknown block {b!r}")
    return "\n".join(lines).rstrip("\n") + "\n"


_LATEX_SPECIAL = {"&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{", "}": r"\}",
                  "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "\\": r"\textbackslash{}",
                  "°": r"\textdegree{}", "–": "--", "—": "--", "±": r"\ensuremath{\pm}", "−": "-",
                  "†": r"\textsuperscript{\dag}"}


def _latex_inline(text: str) -> str:
    def esc(t: str) -> str:
        return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in t)

    out, pos = [], 0
    for m in _INLINE.finditer(text):
        out.append(esc(text[pos:m.start()]))
        if m.group("bold") is not None:
            out.append(r"\textbf{" + esc(m.group("bold")) + "}")
        elif _code_of(m) is not None:
            out.append(r"\texttt{" + esc(_code_of(m)) + "}")
        else:
            out.append(r"\emph{" + esc(m.group("em")) + "}")
        pos = m.end()
    out.append(esc(text[pos:]))
    return "".join(out)


_LATEX_NUMBER = re.compile(r"^(\*\*)?(-?\d+(?:\.\d+)?)(\*\*)?$")
_LATEX_INTERVAL = re.compile(r"^(-?\d+(?:\.\d+)?) (\[[^\]]*\][†]?)$")
_DASHES = ("—", "–", "-", "")
LATEX_PACKAGES = (r"% requires \usepackage{booktabs} and \usepackage{siunitx}; "
                  r"bold numbers: \sisetup{detect-weight=true} (siunitx 2) or "
                  r"\sisetup{reset-text-series=false, text-series-to-math=true, propagate-math-font=true} (siunitx 3)")


def _column_kind(cells: list[str]) -> str:
    """``number`` (every cell a number, maybe bold, or a dash), ``interval`` (``x [lo, hi]``) or ``text``."""
    present = [c for c in cells if c.strip() not in _DASHES]
    if present and all(_LATEX_NUMBER.match(c) for c in present):
        return "number"
    if present and all(_LATEX_INTERVAL.match(c) for c in present):
        return "interval"
    return "text"


def _table_format(numbers: list[str]) -> str:
    """siunitx ``table-format`` of numbers such as ``-12.345``: sign, integer and decimal digits."""
    digits = [n.lstrip("-").split(".") for n in numbers]
    integer = max(len(d[0]) for d in digits)
    decimals = max((len(d[1]) if len(d) > 1 else 0) for d in digits)
    sign = "-" if any(n.startswith("-") for n in numbers) else ""
    return f"{sign}{integer}.{decimals}" if decimals else f"{sign}{integer}"


def _latex_number(cell: str) -> str:
    m = _LATEX_NUMBER.match(cell)
    if not m:
        return "{--}"
    return (r"\bfseries " if m.group(1) else "") + m.group(2)


def table_to_latex(table: Table, caption: str = "") -> str:
    """A booktabs ``tabular`` of ``table``, ready to paste into a paper: number columns as siunitx ``S``
    columns aligned on the decimal point (bold kept), ``x [lo, hi]`` cells as an ``S`` column and the
    interval beside it, other cells as text; the group header row (if any) over booktabs rules."""
    n = len(table.header)
    columns = [[row[j] for row in table.rows] for j in range(n)]
    kinds = ["text"] + [_column_kind(c) for c in columns[1:]]
    spec, head, widths = [], [], []
    for j, (kind, align) in enumerate(zip(kinds, _aligns(table), strict=True)):
        header = _latex_inline(table.header[j])
        if kind == "number":
            numbers = [m.group(2) for c in columns[j] if (m := _LATEX_NUMBER.match(c))]
            spec.append(f"S[table-format={_table_format(numbers)}]")
            head.append("{" + header + "}")
            widths.append(1)
        elif kind == "interval":
            estimates = [m.group(1) for c in columns[j] if (m := _LATEX_INTERVAL.match(c))]
            spec += [f"S[table-format={_table_format(estimates)}]", "l"]
            head += [r"\multicolumn{2}{c}{" + header + "}"]
            widths.append(2)
        else:
            spec.append("r" if align == "r" else "l")
            head.append(header)
            widths.append(1)
    lines = [LATEX_PACKAGES, r"\begin{table}[t]", r"\centering", r"\begin{tabular}{" + "".join(spec) + "}", r"\toprule"]
    if table.groups:
        cells, rules, col = [], [], 1
        j = 0
        for label, span in table.groups:
            width = sum(widths[j:j + span])
            cells.append(r"\multicolumn{" + str(width) + "}{c}{" + _latex_inline(label) + "}" if label else
                         " & ".join([""] * width))
            if label:
                rules.append(r"\cmidrule(lr){" + f"{col}-{col + width - 1}" + "}")
            col += width
            j += span
        lines += [" & ".join(cells) + r" \\", " ".join(rules)]
    lines.append(" & ".join(head) + r" \\")
    lines.append(r"\midrule")
    for row in table.rows:
        out = []
        for kind, cell in zip(kinds, row, strict=True):
            if kind == "number":
                out.append(_latex_number(cell))
            elif kind == "interval":
                m = _LATEX_INTERVAL.match(cell)
                out += [m.group(1), _latex_inline(m.group(2))] if m else ["{--}", ""]
            else:
                out.append(_latex_inline(cell))
        lines.append(" & ".join(out) + r" \\")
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
