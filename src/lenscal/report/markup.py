"""HTML snippets of the report and the formatting of its numbers."""
from __future__ import annotations

import html
import math

import numpy as np

__all__ = []


def _isnum(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and math.isfinite(x)


def _esc(x) -> str:
    return html.escape(str(x), quote=True)


def _f(x, fmt=".4g", unit="") -> str:
    """A number for a table cell; an em dash when missing or not finite."""
    if not _isnum(x):
        return "&mdash;"
    s = format(float(x), fmt)
    return f"{s}&nbsp;{unit}" if unit else s


def _ordinal(n: int) -> str:
    return f"{n}{'th' if 10 <= n % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(n % 10, 'th')}"


def _table(header, rows, *, left=(0,), cls="") -> str:
    """HTML table; cells are pre-formatted HTML (escape text before). Columns ``left`` are
    left-aligned (text), the others right-aligned (numbers). ``header`` None = no header row. The table
    is wrapped in a ``div.tw`` that scrolls sideways when the screen is narrower than the table."""
    def cell(tag, i, c):
        return f'<{tag} class="l">{c}</{tag}>' if i in left else f"<{tag}>{c}</{tag}>"
    head = "" if header is None else \
        "<thead><tr>" + "".join(cell("th", i, h) for i, h in enumerate(header)) + "</tr></thead>"
    body = "".join("<tr>" + "".join(cell("td", i, c) for i, c in enumerate(r)) + "</tr>" for r in rows)
    c = f' class="{cls}"' if cls else ""
    return f'<div class="tw"><table{c}>{head}<tbody>{body}</tbody></table></div>'  # .tw scrolls on a narrow screen


def _note(text, kind="note") -> str:
    return f'<p class="{kind}">{text}</p>'
