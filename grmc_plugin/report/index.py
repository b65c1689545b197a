"""The report's index page: ``index.md`` and a self-contained ``index.html`` tying tables and figures together.

Example::

    >>> from grmc_plugin.report.index import _markdown_to_html
    >>> print(_markdown_to_html("# Demo\\n\\n| a | b |\\n|:--|--:|\\n| 1 | *2* |"))
    <h1>Demo</h1>
    <table>
    <thead><tr><th style="text-align:left">a</th><th style="text-align:right">b</th></tr></thead>
    <tbody>
    <tr><td style="text-align:left">1</td><td style="text-align:right"><em>2</em></td></tr>
    </tbody></table>
"""

from __future__ import annotations

import html
import os
import re
import urllib.parse
from pathlib import Path
from typing import Mapping

from grmc_plugin.io import atomic_write

__all__ = ["write_report_index"]


def _inline(text: str) -> str:
    """Escape HTML, then render `code`, **bold** and *emphasis*."""
    out = html.escape(text, quote=False)
    out = re.sub(r"`([^`]+)`", r"<code>\1</code>", out)
    out = re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", out)
    return re.sub(r"(?<![\w*])\*([^*\s][^*]*)\*(?![\w*])", r"<em>\1</em>", out)


def _cells(line: str) -> list[str]:
    line = line.strip()
    if line.startswith("|"):
        line = line[1:]
    if line.endswith("|") and not line.endswith("\\|"):
        line = line[:-1]
    return [c.strip() for c in re.split(r"(?<!\\)\|", line)]


_SEPARATOR = re.compile(r"^\s*\|?\s*:?-{1,}:?\s*(\|\s*:?-{1,}:?\s*)*\|?\s*$")


def _table_to_html(lines: list[str], i: int) -> tuple[list[str], int]:
    """The pipe table whose header is ``lines[i]`` as HTML lines, and the index of the line after it."""
    header = _cells(lines[i].strip())
    aligns = []
    for spec in _cells(lines[i + 1]):
        left, right = spec.startswith(":"), spec.endswith(":")
        aligns.append("center" if left and right else "right" if right else "left")
    rows = []
    i += 2
    while i < len(lines) and "|" in lines[i] and lines[i].strip():
        rows.append(_cells(lines[i]))
        i += 1

    def cell(tag: str, k: int, value: str) -> str:
        align = aligns[k] if k < len(aligns) else "left"  # a row longer than the header: left, as GitHub does
        return f'<{tag} style="text-align:{align}">{_inline(value)}</{tag}>'

    out = ["<table>"]
    out.append("<thead><tr>" + "".join(cell("th", k, v) for k, v in enumerate(header)) + "</tr></thead>")
    out.append("<tbody>")
    for row in rows:
        out.append("<tr>" + "".join(cell("td", k, v) for k, v in enumerate(row)) + "</tr>")
    out.append("</tbody></table>")
    return out, i


def _markdown_to_html(text: str) -> str:
    """The subset of Markdown the report uses: headings, pipe tables, lists, code fences, paragraphs."""
    lines = text.splitlines()
    out: list[str] = []
    para: list[str] = []

    def flush() -> None:
        if para:
            out.append(f"<p>{_inline(' '.join(para))}</p>")
            para.clear()

    i = 0
    while i < len(lines):
        line = lines[i]
        stripped = line.strip()
        if stripped.startswith("```"):
            flush()
            j = i + 1
            while j < len(lines) and not lines[j].strip().startswith("```"):
                j += 1
            out.append("<pre>" + html.escape("\n".join(lines[i + 1 : j])) + "</pre>")
            i = j + 1
            continue
        heading = re.match(r"^(#{1,6})\s+(.*)$", stripped)
        if heading:
            flush()
            level = len(heading.group(1))
            out.append(f"<h{level}>{_inline(heading.group(2).rstrip('#').strip())}</h{level}>")
        elif "|" in stripped and i + 1 < len(lines) and _SEPARATOR.match(lines[i + 1]):
            flush()
            table, i = _table_to_html(lines, i)
            out.extend(table)
            continue
        elif re.match(r"^[-*]\s+", stripped):
            flush()
            items = []
            while i < len(lines) and re.match(r"^[-*]\s+", lines[i].strip()):
                item = _inline(re.sub(r"^[-*]\s+", "", lines[i].strip()))
                items.append(f"<li>{item}</li>")
                i += 1
            out.append("<ul>" + "".join(items) + "</ul>")
            continue
        elif not stripped:
            flush()
        else:
            para.append(stripped)
        i += 1
    flush()
    return "\n".join(out)


_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; max-width: 1100px; margin: 2em auto;
       padding: 0 1em; color: #222; line-height: 1.45; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.3em 0.7em; font-variant-numeric: tabular-nums; }
thead th { background: #f2f2f2; }
tbody tr:nth-child(even) { background: #fafafa; }
figure { margin: 1.5em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
code, pre { background: #f5f5f5; border-radius: 3px; padding: 0 0.25em; }
pre { padding: 0.6em; overflow-x: auto; }
"""


def _relative_url(target: Path, base: Path) -> str:
    try:
        rel = Path(os.path.relpath(target.resolve(), base.resolve())).as_posix()
    except ValueError:  # another drive on Windows: no relative path exists
        return target.resolve().as_uri()
    return urllib.parse.quote(rel)


def _figure_entries(report_dir: Path, figures: Mapping[str, str | os.PathLike]) -> list[tuple[str, str]]:
    """``[(caption, URL relative to report_dir), ...]``; ``FileNotFoundError`` for a missing figure."""
    entries = []
    for caption, fig_path in figures.items():
        fig_path = Path(fig_path)
        if not fig_path.is_absolute() and not fig_path.exists() and (report_dir / fig_path).exists():
            fig_path = report_dir / fig_path  # given relative to the report
        if not fig_path.is_file():
            raise FileNotFoundError(f"write_report_index: figure {caption!r}: {fig_path} does not exist")
        entries.append((str(caption), _relative_url(fig_path, report_dir)))
    return entries


def _index_markdown(title: str, notes: str, tables_markdown: str, entries: list[tuple[str, str]]) -> str:
    md = [f"# {title}", ""]
    if notes.strip():
        md += [notes.strip(), ""]
    if tables_markdown.strip():
        md += [tables_markdown.strip(), ""]
    if entries:
        md += ["## Figures", ""]
        for caption, url in entries:
            alt = re.sub(r"([\[\]\\])", r"\\\1", caption)  # brackets would end the link text
            md += [f"### {caption}", "", f"![{alt}]({url})", ""]
    return "\n".join(md).rstrip() + "\n"


def _index_html(title: str, notes: str, tables_markdown: str, entries: list[tuple[str, str]]) -> str:
    body = [f"<h1>{html.escape(title)}</h1>"]
    if notes.strip():
        body.append(_markdown_to_html(notes))
    if tables_markdown.strip():
        body.append(_markdown_to_html(tables_markdown))
    if entries:
        body.append("<h2>Figures</h2>")
        for caption, url in entries:
            cap = html.escape(caption)
            body.append(
                f'<h3>{cap}</h3>\n<figure><a href="{html.escape(url)}"><img src="{html.escape(url)}" '
                f'alt="{cap}" loading="lazy"></a></figure>'
            )
    return (
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
        "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
        f"<title>{html.escape(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )


def write_report_index(
    report_dir: str | os.PathLike,
    *,
    title: str,
    tables_markdown: str,
    figures: Mapping[str, str | os.PathLike],
    notes: str = "",
) -> Path:
    """Write ``report_dir/index.md`` and a self-contained ``report_dir/index.html``; return the ``.md`` path.

    The page holds the title, ``notes`` (Markdown), ``tables_markdown`` and then
    the ``figures`` in the dict's order, each under its caption (the key) and
    referenced by a path relative to ``report_dir``. The HTML has inline CSS
    and no scripts or external resources; images are linked, not inlined.
    Raises ``FileNotFoundError`` for a figure that does not exist.
    """
    report_dir = Path(report_dir)
    entries = _figure_entries(report_dir, figures)  # before writing anything: no page with a broken link
    md_text = _index_markdown(title, notes, tables_markdown, entries)
    html_text = _index_html(title, notes, tables_markdown, entries)
    md_path = report_dir / "index.md"
    atomic_write(report_dir / "index.html", lambda p: p.write_text(html_text, encoding="utf-8"))
    atomic_write(md_path, lambda p: p.write_text(md_text, encoding="utf-8"))
    return md_path
