"""The HTML pieces the report's sections share: its style sheet, tables and number format."""

from __future__ import annotations

import html
from collections.abc import Sequence

__all__ = ["STYLE", "fmt", "table"]

STYLE = """
body { font-family: sans-serif; margin: 2em; max-width: 1100px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; font-size: 0.9em; }
th { background: #eef; } img { max-width: 100%; border: 1px solid #ddd; }
.pair img { height: 140px; margin-right: 0.5em; }
.note { color: #555; font-size: 0.9em; }
"""


def table(header: Sequence[str], rows: Sequence[Sequence[object]], table_id: str) -> str:
    """An HTML table with a header row, every cell escaped."""
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f'<table id="{table_id}"><tr>{head}</tr>{body}</table>'


def fmt(value: object) -> str:
    """A number as the page shows it: 4 significant digits, ``–`` for a missing one."""
    if isinstance(value, float):
        return f"{value:.4g}"
    return "–" if value is None else str(value)
