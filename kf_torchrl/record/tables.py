"""Markdown tables, as the recipes print and save their results."""

from __future__ import annotations

import json
from pathlib import Path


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


def save_results(directory: str | Path, name: str, table: str, results) -> Path:
    """Writes ``name.md`` (the table) and ``name.json`` (the full results) into ``directory``; returns the table's path.

    Examples:
        >>> import json, tempfile
        >>> path = save_results(tempfile.mkdtemp(), "scores", markdown_table(["a"], [[1]]), {"a": 1})
        >>> path.name, json.loads(path.with_suffix(".json").read_text())
        ('scores.md', {'a': 1})
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / f"{name}.json").write_text(json.dumps(results, indent=2))
    path = directory / f"{name}.md"
    path.write_text(table + "\n")
    return path
