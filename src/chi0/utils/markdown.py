"""The one markdown table writer every report in chi0 uses (eval report, recipe report, evidence pages)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

ALIGN = {"left": "---", "right": "---:", "center": ":---:"}


def markdown_table(header: Sequence[Any], rows: Iterable[Sequence[Any]], *,
                   align: Sequence[str] | None = None) -> list[str]:
    """The lines of a GitHub markdown table: header, separator, one line per row.

    Cells are `str()`-ed and a `|` inside one is escaped (it would split the cell). `align` gives each
    column's "left" (default), "right" or "center". A row of another width than the header is refused.
    """
    head = [str(h) for h in header]
    marks = [ALIGN[a] for a in (align or ["left"] * len(head))]
    if len(marks) != len(head):
        raise ValueError(f"markdown table: {len(marks)} alignments for {len(head)} columns")
    lines = [_line(head), "|" + "|".join(marks) + "|"]
    for i, row in enumerate(rows):
        cells = [str(c) for c in row]
        if len(cells) != len(head):
            raise ValueError(f"markdown table: row {i} has {len(cells)} cells, the header {len(head)} ({head})")
        lines.append(_line(cells))
    return lines


def _line(cells: Sequence[str]) -> str:
    return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"
