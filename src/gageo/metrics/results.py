"""ResultsTable: evaluation results keyed by (model, split, setup, prompt), rendered in the paper's layouts.

Rows hold the flat dicts of ``GeoLocMetrics.compute()`` (overall and grouped keys). The paper's tables put
the setups side by side: detection = mAcc / Acc@75 / Acc@50, segmentation = mIoU / mDice / AAE / ME,
plus the pose columns (rotation error in degrees, position error in pixels). ``model`` lets an
evaluation print a baseline (e.g. the mean training box) beside the network. Output formats: a rich
``Table``, Markdown (the paper's wide layout), CSV (one row per key, long format) and JSON (every metric,
readable back with ``ResultsTable.from_json``). Ratios are shown in percent, as in the paper. The cell
formatting, setup ordering, side-by-side spreading and Markdown / CSV writers are module functions shared
with the sweep report (``gageo.metrics.sweep_report``), as are the names of a run folder's files.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# the files of a run folder: written by gageo.engine.run / gageo.engine.tables, read by the sweep report
STATUS_FILE = "status.json"
RESULTS_STEM = "results"   # results.{md,csv,json}
RESULTS_FILE = f"{RESULTS_STEM}.json"

# layout -> (metric key, column title, ratio shown in percent, decimals)
LAYOUTS: dict[str, tuple[tuple[str, str, bool, int], ...]] = {
    "detection": (("macc", "mAcc", True, 2), ("acc75", "Acc@75", True, 2), ("acc50", "Acc@50", True, 2)),
    "segmentation": (("mask_miou", "mIoU", True, 2), ("mdice", "mDice", True, 2), ("aae", "AAE", False, 1),
                     ("me", "ME", False, 2)),
    "pose": (("rot_err", "RotErr°", False, 2), ("pos_err", "PosErr px", False, 1)),
}
LAYOUTS["all"] = LAYOUTS["detection"] + LAYOUTS["segmentation"] + LAYOUTS["pose"]
PAPER_TABLES = ("detection", "segmentation", "pose")
# The camera diagnostics (gageo.metrics.camera_diagnostics) beside the official pose columns: the model's
# read-outs, the trivial predictors and the oracles of pose_bounds, the heatmap's cell accuracy and
# calibration, the rotation split. Not part of "all" (the paper's columns); tables.write_tables adds them.
LAYOUTS["camera_position"] = (
    ("pos_err", "PosErr px", False, 1), ("pos_err_argmax", "argmax px", False, 1),
    ("pos_err_centre", "centre px", False, 1), ("pos_err_given_target", "oracle target px", False, 1),
    ("pos_err_given_target_heading", "oracle target+heading px", False, 1), ("cell_acc", "cell %", True, 1),
    ("cell_acc1", "±1 cell %", True, 1), ("peak_prob", "peak p %", True, 1), ("true_cell_prob", "true-cell p %", True, 1),
)
LAYOUTS["camera_rotation"] = (
    ("rot_err", "RotErr°", False, 2), ("rot_err_identity", "identity°", False, 1),
    ("rot_err_best_constant", "best one°", False, 1), ("rot_err_given_heading", "oracle heading°", False, 1),
    ("rot_within15", "≤15° %", True, 1), ("rot_near90", "~90° %", True, 1), ("rot_near180", "~180° %", True, 1),
)
CAMERA_TABLES = ("camera_position", "camera_rotation")
SETUP_TITLES = {"d2s": "D→S", "g2s": "G→S", "g2d": "G→D"}
SETUP_ORDER = ("d2s", "g2s", "g2d")
KEY_FIELDS = ("model", "split", "setup", "prompt")
Column = tuple[str, str, bool, int]   # (metric key, column title, ratio shown in percent, decimals)


@dataclass
class ResultRow:
    """One evaluation: its key and the metrics dict (``GeoLocMetrics.compute()`` output)."""

    model: str
    split: str
    setup: str
    prompt: str
    metrics: dict[str, float] = field(default_factory=dict)

    @property
    def key(self) -> tuple[str, str, str, str]:
        return (self.model, self.split, self.setup, self.prompt)


# ---------------------------------------------------------------------- rendering shared with the sweep report
def format_value(value: Any, percent: bool, decimals: int = 2) -> str:
    """One table cell: ``–`` for a missing or NaN value, else the value (x 100 when ``percent``)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    value = float(value) * (100.0 if percent else 1.0)
    return f"{value:.{decimals}f}"


def order_setups(present: Iterable[str]) -> list[str]:
    """The setups in the paper's order (D->S, G->S, G->D), any other after them, sorted."""
    present = set(present)
    return [s for s in SETUP_ORDER if s in present] + sorted(present - set(SETUP_ORDER))


def setup_header(setups: Sequence[str], columns: Sequence[Column]) -> list[str]:
    """Column titles of the setups side by side: ``D→S mAcc``, ``D→S Acc@75``, ..., ``G→S mAcc``, ..."""
    return [f"{SETUP_TITLES.get(setup, setup)} {column[1]}" for setup in setups for column in columns]


def put_metrics(line: list[str], offset: int, columns: Sequence[Column], metrics: Mapping[str, Any],
                prefix: str = "") -> None:
    """Write the formatted ``columns`` of ``metrics`` into ``line`` from position ``offset`` on."""
    for i, (key, _, percent, decimals) in enumerate(columns):
        line[offset + i] = format_value(metrics.get(prefix + key), percent, decimals)


def spread_setups(entries: Iterable[tuple[Sequence[str], str, Mapping[str, Any]]], setups: Sequence[str],
                  columns: Sequence[Column], prefix: str = "") -> list[list[str]]:
    """Entries (leading cells, setup, metrics) as lines, one per distinct leading cells in first-seen
    order: the leading cells, then the ``columns`` of every setup of ``setups`` side by side (``–`` where
    no entry has that setup). ``prefix`` selects grouped metrics (``"size/small/"``)."""
    lines: dict[tuple[str, ...], list[str]] = {}
    for lead, setup, metrics in entries:
        line = lines.setdefault(tuple(lead), [*lead] + ["–"] * (len(setups) * len(columns)))
        put_metrics(line, len(lead) + setups.index(setup) * len(columns), columns, metrics, prefix)
    return list(lines.values())


def markdown_table(header: Sequence[Any], lines: Sequence[Sequence[Any]], right_from: int | None = None) -> str:
    """A Markdown table; columns from ``right_from`` on are right-aligned (None: no alignment marks)."""
    align = ["---:" if right_from is not None and i >= right_from else "---" for i in range(len(header))]
    out = ["| " + " | ".join(str(x) for x in header) + " |", "|" + "|".join(align) + "|"]
    out += ["| " + " | ".join(str(x) for x in line) + " |" for line in lines]
    return "\n".join(out) + "\n"


def csv_text(header: Sequence[Any], lines: Iterable[Sequence[Any]]) -> str:
    """CSV (``\\n`` line ends) of a header and its lines."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(lines)
    return buffer.getvalue()


class ResultsTable:
    """Collects evaluation rows and renders them (see the module docstring)."""

    def __init__(self, rows: Iterable[ResultRow] = ()):
        self._rows: dict[tuple[str, str, str, str], ResultRow] = {}
        for row in rows:
            self._rows[row.key] = row

    # ------------------------------------------------------------------ collecting
    def add(self, metrics: Mapping[str, float], *, model: str = "gageo", split: str = "test",
            setup: str = "g2s", prompt: str = "point") -> ResultRow:
        """Add (or replace) the row (model, split, setup, prompt) with ``metrics``."""
        clean = {}
        for name, value in metrics.items():
            if hasattr(value, "item"):
                value = value.item()
            if not isinstance(value, (int, float)):
                raise TypeError(f"ResultsTable.add: metric {name!r} must be a number, got {type(value).__name__}")
            clean[str(name)] = value
        row = ResultRow(str(model), str(split), str(setup), str(prompt), clean)
        self._rows[row.key] = row
        return row

    @property
    def rows(self) -> list[ResultRow]:
        return list(self._rows.values())

    def __len__(self) -> int:
        return len(self._rows)

    def get(self, model: str, split: str, setup: str, prompt: str) -> dict[str, float]:
        return self._rows[(model, split, setup, prompt)].metrics

    def _setups(self) -> list[str]:
        return order_setups(row.setup for row in self._rows.values())

    @staticmethod
    def _columns(layout: str) -> tuple[tuple[str, str, bool, int], ...]:
        if layout not in LAYOUTS:
            raise ValueError(f"unknown layout {layout!r}; choose one of {sorted(LAYOUTS)}")
        return LAYOUTS[layout]

    # ------------------------------------------------------------------ the paper's wide layout
    def wide(self, layout: str = "all", group: str | None = None) -> tuple[list[str], list[list[str]]]:
        """Header and formatted rows: one row per (model, split, prompt), the setups side by side.

        ``group`` selects grouped metrics (e.g. ``"size/small"``) instead of the overall ones.
        """
        columns, setups = self._columns(layout), self._setups()
        header = ["model", "split", "prompt"] + setup_header(setups, columns)
        entries = (((row.model, row.split, row.prompt), row.setup, row.metrics) for row in self._rows.values())
        return header, spread_setups(entries, setups, columns, prefix=f"{group}/" if group else "")

    def to_markdown(self, layout: str | None = None, group: str | None = None) -> str:
        """Markdown of one layout, or (``layout=None``) the detection, segmentation and pose tables in turn."""
        if layout is None:
            return "\n".join(f"### {name.capitalize()}\n\n" + self.to_markdown(name, group)
                             for name in PAPER_TABLES)
        header, lines = self.wide(layout, group)
        return markdown_table(header, lines, right_from=3)

    def to_rich(self, layout: str = "all", group: str | None = None, title: str | None = None):
        """A ``rich.table.Table`` of the wide layout (print it with ``rich.print``)."""
        from rich.table import Table

        header, lines = self.wide(layout, group)
        table = Table(title=title or f"GAGeo results ({layout}{', ' + group if group else ''})")
        for i, name in enumerate(header):
            table.add_column(name, justify="left" if i < 3 else "right")
        for line in lines:
            table.add_row(*line)
        return table

    def print(self, layouts: Iterable[str] = ("detection", "segmentation", "pose"), group: str | None = None,
              title: str | None = None, console=None) -> None:
        """Print the paper's tables (one rich table per layout) to ``console`` (default: stdout)."""
        from rich.console import Console

        console = console or Console()
        for layout in layouts:
            name = f"{title} — {layout}" if title else None
            console.print(self.to_rich(layout, group, title=name))

    # ------------------------------------------------------------------ machine-readable
    def to_csv(self, path: str | Path | None = None, layout: str | None = None) -> str:
        """Long format: one line per row key with the raw metric values (all keys when ``layout`` is None)."""
        if layout is None:
            names = sorted({name for row in self._rows.values() for name in row.metrics})
        else:
            names = [key for key, _, _, _ in self._columns(layout)] + ["count"]
        text = csv_text([*KEY_FIELDS, *names],
                        ([*row.key, *(row.metrics.get(name, "") for name in names)] for row in self._rows.values()))
        if path is not None:
            Path(path).write_text(text, encoding="utf-8")
        return text

    def to_json(self, path: str | Path | None = None) -> str:
        """Every row with every metric; ``from_json`` reads it back (NaN is written as null)."""
        payload = {"rows": [
            {**dict(zip(KEY_FIELDS, row.key)),
             "metrics": {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.metrics.items()}}
            for row in self._rows.values()
        ]}
        text = json.dumps(payload, indent=2, ensure_ascii=False)
        if path is not None:
            Path(path).write_text(text, encoding="utf-8")
        return text

    @classmethod
    def from_rows(cls, rows: Iterable[Mapping[str, Any]]) -> ResultsTable:
        """A table of plain rows ``{"model", "split", "setup", "prompt", "metrics"}`` (``test_rows``)."""
        table = cls()
        for row in rows:
            table.add(row["metrics"], **{k: row[k] for k in KEY_FIELDS})
        return table

    @classmethod
    def from_json(cls, source: str | Path) -> ResultsTable:
        """Read a table written by ``to_json`` (a path or the JSON text itself)."""
        text = str(source)
        if not text.lstrip().startswith("{"):
            text = Path(source).read_text(encoding="utf-8")

        def rows():   # checked one at a time, as they are added
            for index, entry in enumerate(json.loads(text).get("rows", [])):
                missing = [k for k in (*KEY_FIELDS, "metrics") if k not in entry]
                if missing:
                    raise ValueError(f"results JSON row {index} lacks {missing}")
                yield {**entry, "metrics": {k: (float("nan") if v is None else v) for k, v in entry["metrics"].items()}}

        return cls.from_rows(rows())
