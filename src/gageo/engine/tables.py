"""Results tables of a test / eval run: ``GAGeoLitModule.test_rows`` (one per model x split x setup x
prompt) turned into ``gageo.metrics.results.ResultsTable`` and written as ``results.{md,csv,json}``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from gageo.metrics.results import ResultsTable

RESULTS_STEM = "results"


def results_table(rows: Sequence[dict[str, Any]]) -> ResultsTable:
    table = ResultsTable()
    for r in rows:
        table.add(r["metrics"], model=r["model"], split=r["split"], setup=r["setup"], prompt=r["prompt"])
    return table


def write_tables(rows: Sequence[dict[str, Any]], out_dir: str | Path, title: str | None = None,
                 show: bool = True) -> dict[str, Path]:
    """Write Markdown (paper layouts), CSV (long) and JSON (every metric) into ``out_dir``; print them."""
    out_dir = Path(out_dir)
    table = results_table(rows)
    paths = {kind: out_dir / f"{RESULTS_STEM}.{kind}" for kind in ("md", "csv", "json")}
    header = f"# {title}\n\n" if title else ""
    paths["md"].write_text(header + table.to_markdown(), encoding="utf-8")
    table.to_csv(paths["csv"])
    table.to_json(paths["json"])
    if show:
        table.print(title=title)
    return paths
