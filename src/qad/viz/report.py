"""A run report: ``report.md`` (images linked relative) and a self-contained ``report.html``.

The HTML embeds every image as a base64 data URI and renders a small markdown subset in section
text: paragraphs, ``-``/``*`` bullet lists, ``#`` headings, fenced code blocks, inline
`code`, ``**bold**``, ``*italic*`` and ``[links](url)``.
"""

from __future__ import annotations

import base64
import html
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import DataError
from ..paths import atomic_write_text

IMAGE_TYPES = {
    ".png": "image/png",
    ".svg": "image/svg+xml",
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
    ".gif": "image/gif",
}

CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; max-width: 980px;
       margin: 2em auto; padding: 0 1em; color: #222; line-height: 1.5; }
h1 { border-bottom: 2px solid #ddd; padding-bottom: .3em; }
h2 { border-bottom: 1px solid #eee; padding-bottom: .2em; margin-top: 1.8em; }
table { border-collapse: collapse; margin: 1em 0; font-size: .92em; }
th, td { border: 1px solid #ccc; padding: .3em .7em; text-align: left; }
th { background: #f3f3f3; }
tr:nth-child(even) td { background: #fafafa; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
code, pre { background: #f5f5f5; border-radius: 3px; font-size: .9em; }
code { padding: .1em .3em; }
pre { padding: .7em; overflow-x: auto; }
figure { margin: 1em 0; }
figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { color: #666; font-size: .85em; }
"""


@dataclass
class Section:
    """One report section: a heading, markdown ``text``, tables (each a list of dict rows; the
    columns are the keys in order of first appearance) and image files shown below them."""

    heading: str
    text: str = ""
    tables: list[list[dict]] = field(default_factory=list)
    images: list[str | os.PathLike] = field(default_factory=list)


def format_cell(value) -> str:
    """A table cell: floats to 4 significant digits (thousands separated when large), None blank."""
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:,.0f}" if abs(value) >= 1e4 else f"{value:.4g}"
    if isinstance(value, int) and not isinstance(value, bool):
        return f"{value:,}" if abs(value) >= 1e4 else str(value)
    return str(value)


def _columns(rows: list[dict]) -> list[str]:
    return list(dict.fromkeys(k for row in rows for k in row))


def markdown_table(rows: list[dict]) -> str:
    cols = _columns(rows)

    def cell(v):
        return format_cell(v).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(cell(c) for c in cols) + " |", "|" + "|".join(" --- " for _ in cols) + "|"]
    lines += ["| " + " | ".join(cell(row.get(c)) for c in cols) + " |" for row in rows]
    return "\n".join(lines)


def html_table(rows: list[dict]) -> str:
    cols = _columns(rows)

    def td(v):
        numeric = isinstance(v, (int, float)) and not isinstance(v, bool)
        cls = ' class="num"' if numeric else ""
        return f"<td{cls}>{html.escape(format_cell(v))}</td>"

    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in cols)
    body = "\n".join("<tr>" + "".join(td(row.get(c)) for c in cols) + "</tr>" for row in rows)
    return f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n{body}\n</tbody>\n</table>"


SAFE_SCHEMES = ("http", "https", "mailto")  # links of any other scheme (javascript:, data:, vbscript:) stay text


def safe_href(url: str) -> bool:
    """Whether ``url`` may be a link: a relative path or anchor, or one of ``SAFE_SCHEMES`` (the scheme read as a
    browser reads it: case, whitespace and control characters ignored)."""
    bare = re.sub(r"[\x00-\x20\x7f]+", "", html.unescape(url)).lower()
    scheme = re.match(r"^([a-z][a-z0-9+.-]*):", bare)
    return scheme is None or scheme[1] in SAFE_SCHEMES


def _link(m: re.Match) -> str:
    """A markdown link ``[text](url)`` (already escaped) as HTML, or as its text when the url is not safe."""
    return f'<a href="{html.escape(html.unescape(m[2]))}">{m[1]}</a>' if safe_href(m[2]) else m[0]


def _inline(text: str) -> str:
    """Escape ``text`` and render inline code, bold, italic and links."""
    parts = re.split(r"(`[^`]+`)", text)
    out = []
    for part in parts:
        if part.startswith("`") and part.endswith("`") and len(part) > 1:
            out.append(f"<code>{html.escape(part[1:-1])}</code>")
            continue
        s = html.escape(part, quote=False)
        s = re.sub(r"\[([^\]]+)\]\(([^)\s]+)\)", _link, s)
        s = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", s)
        s = re.sub(r"(?<![\w*])\*(?!\s)(.+?)(?<!\s)\*(?![\w*])", r"<em>\1</em>", s)
        out.append(s)
    return "".join(out)


def markdown_to_html(text: str) -> str:
    """The markdown subset described in the module docstring, as HTML blocks."""
    blocks: list[str] = []
    para: list[str] = []
    items: list[str] = []
    code: list[str] | None = None

    def flush():
        if para:
            blocks.append(f"<p>{_inline(' '.join(para))}</p>")
            para.clear()
        if items:
            blocks.append("<ul>" + "".join(f"<li>{_inline(i)}</li>" for i in items) + "</ul>")
            items.clear()

    for line in text.splitlines():
        stripped = line.strip()
        if code is not None:
            if stripped.startswith("```"):
                blocks.append(f"<pre><code>{html.escape(chr(10).join(code))}</code></pre>")
                code = None
            else:
                code.append(line)
        elif stripped.startswith("```"):
            flush()
            code = []
        elif not stripped:
            flush()
        elif m := re.match(r"(#{1,4})\s+(.*)", stripped):
            flush()
            level = min(len(m[1]) + 2, 6)  # section text sits below the report's h1 and the section's h2
            blocks.append(f"<h{level}>{_inline(m[2])}</h{level}>")
        elif m := re.match(r"[-*]\s+(.*)", stripped):
            if para:
                flush()
            items.append(m[1])
        elif items and line[:1].isspace():
            items[-1] += " " + stripped
        else:
            if items:
                flush()
            para.append(stripped)
    if code is not None:
        blocks.append(f"<pre><code>{html.escape(chr(10).join(code))}</code></pre>")
    flush()
    return "\n".join(blocks)


def _data_uri(image: Path, heading: str) -> str:
    mime = IMAGE_TYPES.get(image.suffix.lower())
    if mime is None:
        raise DataError(
            image,
            f"cannot embed {image.suffix or 'a file without suffix'} in HTML; use one of {', '.join(IMAGE_TYPES)}",
            record=heading,
        )
    try:
        payload = image.read_bytes()
    except OSError as exc:
        raise DataError(image, f"cannot read image: {exc.strerror or exc}", record=heading) from None
    return f"data:{mime};base64,{base64.b64encode(payload).decode('ascii')}"


def write_report(run_dir: str | os.PathLike, title: str, sections: list[Section]) -> tuple[Path, Path]:
    """Write ``run_dir/report.md`` and ``run_dir/report.html``; returns both paths.

    Relative image paths are taken relative to ``run_dir``. Both documents are built (every image
    read) before either is written, and each is written atomically, so a bad image leaves no
    partial report.
    """
    run_dir = Path(run_dir)
    md = [f"# {title}", ""]
    body = [f"<h1>{html.escape(title)}</h1>"]
    for section in sections:
        md += [f"## {section.heading}", ""]
        body.append(f"<section>\n<h2>{html.escape(section.heading)}</h2>")
        if section.text.strip():
            md += [section.text.strip(), ""]
            body.append(markdown_to_html(section.text))
        for rows in section.tables:
            if rows:
                md += [markdown_table(rows), ""]
                body.append(html_table(rows))
        for image in section.images:
            image = Path(image)
            resolved = image if image.is_absolute() else run_dir / image
            uri = _data_uri(resolved, section.heading)
            rel = Path(os.path.relpath(resolved.resolve(), run_dir.resolve())).as_posix()
            md += [f"![{resolved.stem}]({rel})", ""]
            body.append(
                f'<figure><img src="{uri}" alt="{html.escape(resolved.stem)}">'
                f"<figcaption>{html.escape(resolved.name)}</figcaption></figure>"
            )
        body.append("</section>")
    page = (
        f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>{html.escape(title)}</title>\n<style>{CSS}</style>\n</head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )
    md_path, html_path = run_dir / "report.md", run_dir / "report.html"
    atomic_write_text(md_path, "\n".join(md).rstrip() + "\n")
    atomic_write_text(html_path, page)
    return md_path, html_path
