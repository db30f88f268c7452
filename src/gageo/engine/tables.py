"""Results tables of a test / eval run: ``GAGeoLitModule.test_rows`` (one per model x split x setup x
prompt) turned into ``gageo.metrics.results.ResultsTable`` and written as ``results.{md,csv,json}``. What
the data left out (records skipped by ``data.on_bad_record=skip``, unknown record fields) heads the
Markdown and is stored under ``data`` in the JSON, so a table never hides that it was computed on less.
After the paper's tables the Markdown (and the printed tables) carry the camera diagnostics (``CAMERA_TABLES``)
where the rows hold them. The sweep report that reads these files back is ``gageo.metrics.sweep_report``."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from gageo.metrics.results import CAMERA_TABLES, PAPER_TABLES, RESULTS_STEM, ResultsTable


def data_notes(data_report: Mapping[str, Any] | None) -> list[str]:
    """One Markdown line per file that had records skipped or unknown fields (none: no line)."""
    notes = []
    report = data_report or {}
    for file, reasons in sorted(report.get("skipped", {}).items()):
        records = report.get("skipped_records", {}).get(file, {})
        count = records.get("skipped", sum(int(n) for n in reasons.values()))
        of = f" of {records['total']}" if "total" in records else ""
        detail = ", ".join(f"{reason}: {n}" for reason, n in sorted(reasons.items()))
        notes.append(f"> **{count}{of} record(s) skipped** (`data.on_bad_record=skip`) in `{file}` "
                     f"(problems: {detail})")
    for file, fields in sorted(report.get("unknown_fields", {}).items()):
        detail = ", ".join(f"`{name}` x{f['count']}" + (f" (did you mean `{f['nearest']}`?)" if f.get("nearest") else "")
                           for name, f in sorted(fields.items()))
        notes.append(f"> unknown record field(s) ignored in `{file}`: {detail}")
    return notes


TABLE_TITLES = {"camera_position": "Camera position diagnostics", "camera_rotation": "Camera rotation diagnostics"}


def _has_columns(table: ResultsTable, layout: str) -> bool:
    """Whether any row holds a metric of ``layout`` beyond the official pose columns."""
    keys = {key for key, _, _, _ in ResultsTable._columns(layout)} - {"pos_err", "rot_err"}
    return any(keys & set(row.metrics) for row in table.rows)


def write_tables(rows: Sequence[dict[str, Any]], out_dir: str | Path, title: str | None = None,
                 show: bool = True, data_report: Mapping[str, Any] | None = None) -> dict[str, Path]:
    """Write Markdown (paper layouts), CSV (long) and JSON (every metric) into ``out_dir``; print them."""
    out_dir = Path(out_dir)
    table = ResultsTable.from_rows(rows)
    paths = {kind: out_dir / f"{RESULTS_STEM}.{kind}" for kind in ("md", "csv", "json")}
    header = f"# {title}\n\n" if title else ""
    notes = data_notes(data_report)
    if notes:
        header += "\n".join(notes) + "\n\n"
    # the paper's tables, then the camera diagnostics where the rows have them (docs/metrics.md)
    camera = [name for name in CAMERA_TABLES if _has_columns(table, name)]
    diagnostics = "".join(f"\n### {TABLE_TITLES[name]}\n\n" + table.to_markdown(name) for name in camera)
    paths["md"].write_text(header + table.to_markdown() + diagnostics, encoding="utf-8")
    table.to_csv(paths["csv"])
    payload = json.loads(table.to_json())
    if data_report:
        payload["data"] = dict(data_report)
    paths["json"].write_text(json.dumps(payload, indent=2, ensure_ascii=False), encoding="utf-8")
    if show:
        table.print(layouts=(*PAPER_TABLES, *camera), title=title)
    return paths
