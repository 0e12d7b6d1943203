"""A static HTML page from plain parts: headings, tables, figures; inline CSS, relative image paths, no script.

Nothing on the page loads from the network: it opens from a file (or a copied directory) anywhere.
"""

from __future__ import annotations

import html
from collections.abc import Sequence
from typing import Any

from flows.analysis.report import fmt

CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 2rem auto; max-width: 1500px;
       padding: 0 1rem; color: #222; }
h1 { font-size: 1.6rem; } h2 { font-size: 1.25rem; margin-top: 2.2rem; border-bottom: 1px solid #ddd; }
h3 { font-size: 1.05rem; }
table { border-collapse: collapse; margin: 0.6rem 0 1rem; font-size: 0.88rem; }
th, td { border: 1px solid #ccc; padding: 0.25rem 0.6rem; text-align: right; }
th { background: #f2f2f2; } td:first-child, th:first-child { text-align: left; }
caption { caption-side: top; text-align: left; font-weight: 600; padding-bottom: 0.3rem; }
figure { margin: 1rem 0 2rem; } figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { font-size: 0.85rem; color: #555; }
dl { display: grid; grid-template-columns: max-content auto; gap: 0.15rem 1rem; font-size: 0.9rem; }
dt { font-weight: 600; } dd { margin: 0; font-family: ui-monospace, monospace; }
.note { color: #555; font-size: 0.85rem; }
nav a { margin-right: 1rem; }
"""


def esc(value: Any) -> str:
    """HTML-escaped text of a cell value (floats to 4 decimals, None/NaN as '-')."""
    return html.escape(fmt(value))


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]], caption: str | None = None, table_id: str | None = None) -> str:
    """An HTML table (header row, then one row per entry)."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{esc(c)}</td>" for c in row) + "</tr>" for row in rows)
    cap = f"<caption>{html.escape(caption)}</caption>" if caption else ""
    ident = f' id="{html.escape(table_id)}"' if table_id else ""
    return f"<table{ident}>{cap}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def figure(src: str, caption: str, alt: str | None = None) -> str:
    """An image (a path relative to the page) with its caption."""
    return (f'<figure><img src="{html.escape(src)}" alt="{html.escape(alt or caption)}" loading="eager">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def definitions(items: Sequence[tuple[str, Any]]) -> str:
    """A definition list of (name, value)."""
    return "<dl>" + "".join(f"<dt>{html.escape(k)}</dt><dd>{html.escape(str(v))}</dd>" for k, v in items) + "</dl>"


def section(anchor: str, title: str, *parts: str) -> str:
    """A titled section with an anchor for the page's navigation."""
    return f'<section id="{html.escape(anchor)}"><h2>{html.escape(title)}</h2>{"".join(parts)}</section>'


def paragraph(text: str, note: bool = False) -> str:
    """A paragraph of escaped text."""
    return f'<p{" class=note" if note else ""}>{html.escape(text)}</p>'


def page(title: str, sections: Sequence[tuple[str, str, str]]) -> str:
    """The whole document: title, a navigation bar over the sections (anchor, title, html), the sections."""
    nav = "".join(f'<a href="#{html.escape(a)}">{html.escape(t)}</a>' for a, t, _ in sections)
    body = "".join(h for _, _, h in sections)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><title>{html.escape(title)}</title>"
            f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1><nav>{nav}</nav>{body}</body></html>\n")
