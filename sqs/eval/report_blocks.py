"""The report as a list of blocks, rendered twice: Markdown that references its figures by relative path, and a
self-contained HTML page with the figures inlined as base64.

A block is a tuple: ("h1" | "h2" | "h3", text), ("p", text), ("table", header, rows), ("img", png path,
caption) or ("mermaid", source). Text may hold the two bits of Markdown both renderings know, `code` and
**bold**.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

# Figures live in `_report/` beside report.md, both in the stage output and in the run root's copy. Stage names
# must start with a letter (sqs.pipeline.graph.NAME), so no stage's output folder can be called that.
FIGURES = "_report"


def to_markdown(blocks: list) -> str:
    lines = []
    for block in blocks:
        kind = block[0]
        if kind in ("h1", "h2", "h3"):
            lines += ["#" * int(kind[1]) + " " + block[1], ""]
        elif kind == "p":
            lines += [block[1], ""]
        elif kind == "table":
            header, rows = block[1], block[2]
            lines.append("| " + " | ".join(header) + " |")
            lines.append("|" + "|".join("---" for _ in header) + "|")
            lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
            lines.append("")
        elif kind == "img":
            lines += [f"![{block[2]}]({FIGURES}/{Path(block[1]).name})", "", f"*{block[2]}*", ""]
        elif kind == "mermaid":
            lines += ["<details><summary>as Mermaid</summary>", "", "```mermaid", block[1].rstrip(), "```", "",
                      "</details>", ""]
    return "\n".join(lines)


def to_html(blocks: list, out: Path, title: str) -> str:
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title><style>"
             "body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}"
             "table{border-collapse:collapse;margin:1em 0;font-size:0.9em}"
             "td,th{border:1px solid #ccc;padding:0.25em 0.6em;text-align:left}th{background:#f2f2f2}"
             "img{max-width:100%;border:1px solid #ddd}code{background:#f6f6f6;padding:0 0.2em}"
             "figcaption{font-style:italic;color:#555;margin-bottom:1.5em}</style></head><body>"]
    for block in blocks:
        kind = block[0]
        if kind in ("h1", "h2", "h3"):
            parts.append(f"<{kind}>{_inline(block[1])}</{kind}>")
        elif kind == "p":
            parts.append(f"<p>{_inline(block[1])}</p>")
        elif kind == "table":
            head = "".join(f"<th>{_inline(h)}</th>" for h in block[1])
            body = "".join("<tr>" + "".join(f"<td>{_inline(str(c))}</td>" for c in row) + "</tr>" for row in block[2])
            parts.append(f"<table><tr>{head}</tr>{body}</table>")
        elif kind == "img":
            data = base64.b64encode(Path(block[1]).read_bytes()).decode()
            parts.append(f"<figure><img src='data:image/png;base64,{data}' alt='{html.escape(block[2])}'>"
                         f"<figcaption>{html.escape(block[2])}</figcaption></figure>")
        elif kind == "mermaid":
            parts.append(f"<details><summary>as Mermaid</summary><pre>{html.escape(block[1])}</pre></details>")
    parts.append("</body></html>")
    return "\n".join(parts)


def _inline(text: str) -> str:
    """The two bits of Markdown the blocks use, `code` and **bold**, as HTML."""
    out, code = [], False
    for i, piece in enumerate(html.escape(text).split("`")):
        if i:
            code = not code
        out.append(f"<code>{piece}</code>" if code else piece.replace("**", "\0"))
    joined = "".join(out)
    while "\0" in joined:  # pair up the bold markers
        joined = joined.replace("\0", "<b>", 1).replace("\0", "</b>", 1)
    return joined
