"""Markdown tables of results and the numbers in their cells: one layout for every table the evaluations
print or write (segmentation metrics, policy success rates)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def fmt(value: Any, spec: str = ".3f", *, scale: float = 1.0, missing: str = "n/a") -> str:
    """A number for a table: `format(value * scale, spec)` ("nan" for NaN), `missing` for None."""
    if value is None:
        return missing
    return format(value * scale if scale != 1.0 else value, spec)


def markdown(headers: Sequence[str], rows: Sequence[Sequence[Any]], numeric: Sequence[bool] | None = None
             ) -> str:
    """A Markdown table, one line per row (no trailing newline); `numeric` columns are right-aligned."""
    numeric = numeric or [False] * len(headers)
    if len(numeric) != len(headers) or any(len(row) != len(headers) for row in rows):
        raise ValueError(f"a table of {len(headers)} columns got rows of {sorted({len(r) for r in rows})} "
                         f"cells and {len(numeric)} alignments")
    line = lambda cells: "| " + " | ".join(str(c) for c in cells) + " |"  # noqa: E731
    rule = "|" + "".join("---:|" if right else "---|" for right in numeric)
    return "\n".join([line(headers), rule, *map(line, rows)])
