"""The building blocks of the report pages: escaped text, tables, images, notes and sections.

Both pages (one run's, ``analysis.report.run_report``; several runs' and the experiments',
``analysis.paper.report``) are made of these, so they look alike and every piece of
text taken from a database is HTML-escaped in one place.
"""

from __future__ import annotations

import html
from collections.abc import Iterable, Sequence

STYLE = """
body { font-family: sans-serif; margin: 1.5em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.5em 0; } td, th { padding: 2px 8px; border: 1px solid #ddd; }
th { background: #f3f3f3; text-align: left; } td.n { text-align: right; font-variant-numeric: tabular-nums; }
img { max-width: 100%; } p.note { color: #555; } h3 { font-size: 1em; margin: 1.2em 0 0.3em; }
div.walks { display: flex; flex-wrap: wrap; gap: 10px; }
figure.walk { margin: 0; width: 360px; } figure.walk img { width: 360px; }
figcaption { font-size: 0.85em; color: #444; }
"""


def escape(value: object) -> str:
    return html.escape(str(value))


def number(value: float | int | None, digits: int = 1) -> str:
    if value is None:
        return "-"
    return f"{value:,}" if isinstance(value, int) else f"{value:,.{digits}f}"


class Markup(str):
    """HTML made here (an image tag), placed in a table cell unescaped."""


def table(headers: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    head = "".join(f"<th>{escape(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(_cell(value) for value in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _cell(value: object) -> str:
    if isinstance(value, Markup):
        return f"<td>{value}</td>"
    numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
    return f'<td class="n">{escape(number(value))}</td>' if numeric else f"<td>{escape(value)}</td>"


def img(name: str, alt: str) -> Markup:
    return Markup(f'<img src="{escape(name)}" alt="{escape(alt)}">')


def note(text: str) -> str:
    return f'<p class="note">{escape(text)}</p>'


def section(title: str, *parts: str) -> str:
    return f"<h2>{escape(title)}</h2>\n" + "\n".join(parts)


def document(title: str, body: str) -> str:
    """A whole page: ``body`` under ``title``, with the style inline and no scripts."""
    return (
        f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>{escape(title)}</title>\n<style>{STYLE}</style>\n</head>\n"
        f"<body>\n{body}\n</body>\n</html>\n"
    )
