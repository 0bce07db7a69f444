"""Markdown tables, as the recipes print and save their results."""

from __future__ import annotations


def markdown_table(header: list[str], rows: list[list]) -> str:
    """A Markdown table; floats are written with three decimals.

    Examples:
        >>> print(markdown_table(["task", "success"], [["petri", 0.9], ["tip", 1]]))
        | task | success |
        |---|---|
        | petri | 0.900 |
        | tip | 1 |
    """
    if any(len(row) != len(header) for row in rows):
        raise ValueError(f"every row needs {len(header)} cells")
    cells = [[f"{value:.3f}" if isinstance(value, float) else str(value) for value in row] for row in rows]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in cells])
