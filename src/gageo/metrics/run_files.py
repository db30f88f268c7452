"""One run folder as ``report`` reads it (``RunRecord``, ``read_run``; ``gageo.metrics.sweep_report`` collects
them), and the checks applied to its files first: a file that is not what gageo writes makes its run
``unreadable`` with an error naming the file and what is wrong, so one broken job is a marked row of the
report instead of a crash of the whole report (status.json holding a list, a results row without its
``setup``, a metric that is a string: each used to stop ``report`` with a bare AttributeError / KeyError /
ValueError naming no file)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gageo.metrics.results import RESULTS_FILE, STATUS_FILE

__all__ = ["RunFileError", "RunRecord", "check_overrides", "check_rows", "read_json_object", "read_run"]

ROW_KEYS = ("model", "split", "setup", "prompt")


class RunFileError(ValueError):
    """A run file that is not what gageo writes; the message names the file and the problem."""


def read_json_object(path: Path) -> dict[str, Any]:
    """``path`` parsed as a JSON object, else ``RunFileError`` naming it."""
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise RunFileError(f"{path.name}: not valid JSON ({err})") from err
    if not isinstance(value, dict):
        raise RunFileError(f"{path.name}: expected a JSON object, got {type(value).__name__}")
    return value


def check_overrides(value: Any, path: Path) -> list[str]:
    """A run's overrides (``.hydra/overrides.yaml`` or ``status.json``'s) as a list of strings."""
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, (str, int, float)) for v in value):
        raise RunFileError(f"{path.parent.name}/{path.name}: expected a list of overrides, got {value!r:.80}")
    return [str(v) for v in value]


def check_rows(rows: Any, path: Path) -> list[dict[str, Any]]:
    """``results.json``'s rows: objects with string ``model`` / ``split`` / ``setup`` / ``prompt`` and a
    ``metrics`` object of numbers or nulls (NaN is written as null)."""
    if not isinstance(rows, list):
        raise RunFileError(f"{path.name}: 'rows' must be a list, got {type(rows).__name__}")
    for i, row in enumerate(rows):
        if not isinstance(row, dict):
            raise RunFileError(f"{path.name}: row {i} is not an object ({type(row).__name__})")
        missing = [k for k in ROW_KEYS if not isinstance(row.get(k), str)]
        if missing:
            raise RunFileError(f"{path.name}: row {i} has no string {', '.join(repr(k) for k in missing)}")
        metrics = row.get("metrics")
        if not isinstance(metrics, dict):
            raise RunFileError(f"{path.name}: row {i} ({row['model']} {row['split']} {row['setup']}): 'metrics' "
                               "must be an object")
        bad = {k: v for k, v in metrics.items()
               if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)))}
        if bad:
            raise RunFileError(f"{path.name}: row {i} ({row['model']} {row['split']} {row['setup']}): metrics "
                               f"that are not numbers: {dict(list(bad.items())[:3])}")
    return rows


@dataclass
class RunRecord:
    """One run folder: where it is, its status, its overrides and (when finished) its results rows."""

    path: Path
    status: str
    overrides: list[str] = field(default_factory=list)
    error: str | None = None
    rows: list[dict[str, Any]] = field(default_factory=list)
    label: str = ""
    # an evaluation of a checkpoint that a gageo training run wrote: that run's folder and overrides
    trained_run: Path | None = None
    trained_overrides: list[str] | None = None

    @property
    def finished(self) -> bool:
        return self.status == "finished" and bool(self.rows)


def _read_overrides(run: Path, status: dict) -> list[str]:
    """The run's overrides; ``RunFileError`` naming the file when it is not a list of them."""
    path = run / ".hydra" / "overrides.yaml"
    if path.is_file():
        from omegaconf import OmegaConf

        try:
            loaded = OmegaConf.to_container(OmegaConf.load(path))
        except Exception as err:  # noqa: BLE001 - yaml's parser errors: this file is unreadable
            raise RunFileError(f".hydra/overrides.yaml: not valid YAML ({str(err).splitlines()[0]})") from err
        return check_overrides(loaded, path)
    return check_overrides(status.get("overrides", []), run / STATUS_FILE)


def _trained_run(overrides: Sequence[str]) -> Path | None:
    """The folder of the gageo training run whose checkpoint ``ckpt_path=`` names (it holds
    ``checkpoints/<file>``; a relative path is taken from the current folder, as the CLI took it); None
    when there is no such override or the checkpoint's folder is not a run folder."""
    value = next((o.split("=", 1)[1] for o in overrides if o.lstrip("+~").startswith("ckpt_path=")), None)
    if not value:
        return None
    ckpt = Path(value.strip("'\""))
    run = ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent
    return run if (run / ".hydra" / "overrides.yaml").is_file() or (run / STATUS_FILE).is_file() else None


def _read_status(run: Path) -> dict[str, Any]:
    """The run's ``status.json`` ({} when absent; status "unreadable" with the error when broken)."""
    if not (run / STATUS_FILE).is_file():
        return {}
    try:
        return read_json_object(run / STATUS_FILE)
    except RunFileError as err:
        return {"status": "unreadable", "error": str(err)}


def _run_overrides(run: Path) -> list[str]:
    try:
        return _read_overrides(run, _read_status(run))
    except RunFileError:
        return []  # the training run behind an evaluation: its own report row says what is wrong


def read_run(run: Path) -> RunRecord:
    """Read one run folder (status, overrides, results); never raises on a broken run."""
    status = _read_status(run)
    state = str(status.get("status", "unfinished"))
    if state == "running":
        state = "unfinished"  # killed, or still running
    error = status.get("error")
    try:
        overrides = _read_overrides(run, status)
    except RunFileError as err:
        overrides, state, error = [], "unreadable", str(err)
    trained = _trained_run(overrides)
    record = RunRecord(path=run, status=state, overrides=overrides, error=None if error is None else str(error),
                       trained_run=trained, trained_overrides=_run_overrides(trained) if trained is not None else None)
    results = run / RESULTS_FILE
    if results.is_file() and state != "unreadable":
        try:
            record.rows = check_rows(read_json_object(results).get("rows", []), results)
        except RunFileError as err:
            record.status, record.error = "unreadable", str(err)
    elif state == "finished":
        record.status, record.error = "no results", "finished without results.json (test: false?)"
    return record
