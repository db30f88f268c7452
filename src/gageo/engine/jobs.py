"""The run folder's job records: ``status.json`` and the rules that resume a job.

``task_wrapper`` wraps a job (``train`` / ``evaluate``): it writes ``status.json`` (``running`` ->
``finished`` | ``failed`` with the error and traceback), so that ``src/report.py`` marks failed or
unfinished sweep jobs instead of dropping them, and with ``resume=true`` it returns the metrics of a job
that already finished with the same overrides (``finished_attempt``) or lets it continue from its
``last.ckpt`` (``resume_point``). Only global rank 0 writes run files. The overrides recorded are Hydra's
own record of the job (``HydraConfig.get().overrides.task``), the identity of a sweep job.
"""

from __future__ import annotations

import functools
import json
import os
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from gageo.config import register_resolvers
from gageo.metrics.results import STATUS_FILE
from gageo.utils.logging import get_logger

log = get_logger(__name__)

METRICS_FILE = "metrics.json"
CONFIG_FILE = "config_resolved.yaml"
DATA_REPORT_FILE = "data_report.json"


def output_dir_of(cfg: DictConfig) -> Path:
    """The run folder (``cfg.paths.output_dir``), created if needed."""
    out = Path(str(cfg.paths.output_dir))
    out.mkdir(parents=True, exist_ok=True)
    return out


def is_rank_zero() -> bool:
    """Global rank 0, the one process that writes run files: Lightning's rank (set by the strategy; before
    that read from RANK / LOCAL_RANK / SLURM_PROCID), and, where only Lightning's own launcher variables
    are set (LOCAL_RANK + NODE_RANK, no global RANK or SLURM_PROCID), node 0 only."""
    from lightning.fabric.utilities.rank_zero import rank_zero_only

    if int(getattr(rank_zero_only, "rank", 0) or 0) != 0:
        return False
    if "RANK" in os.environ or "SLURM_PROCID" in os.environ:
        return True
    from gageo.utils.launch_env import env_int

    node = env_int("NODE_RANK")  # a clear error naming a non-integer value, not a bare int() one
    return (node if node is not None else env_int("GROUP_RANK") or 0) == 0


def write_status(out_dir: Path, status: str, **extra: Any) -> None:
    """Write ``status.json`` atomically (rank 0 only)."""
    if not is_rank_zero():
        return
    payload = {"status": status, "time": time.strftime("%Y-%m-%dT%H:%M:%S"), **extra}
    tmp = out_dir / f".{STATUS_FILE}.tmp"
    tmp.write_text(json.dumps(payload, indent=2, default=str))
    os.replace(tmp, out_dir / STATUS_FILE)


def task_wrapper(task: Callable[..., dict]) -> Callable[..., dict]:
    """Record the job's fate in ``status.json``; log the error of a failed job and re-raise it.

    In a Hydra multirun the basic launcher runs the remaining jobs and raises the first failure at the
    end, so one failed ablation never hides the others, and ``report.py`` marks it ``failed``.
    """

    @functools.wraps(task)
    def wrapped(cfg: DictConfig, **kwargs: Any) -> dict:  # kwargs: the task's own (Python callers only)
        register_resolvers()  # a job may run where no entry point ran (a Python caller, a launcher's worker)
        from gageo.utils.launch_env import check_distributed_env

        check_distributed_env()  # NODE_RANK=abc: an error naming it before anything runs
        out_dir = output_dir_of(cfg)
        overrides = job_overrides()
        if cfg.get("resume", False):
            done = finished_attempt(out_dir, overrides)
            if done is not None:
                log.info(f"resume=true: {out_dir} already finished with these overrides; skipped")
                return done
        write_status(out_dir, "running", task=task.__name__, overrides=overrides)
        started = time.time()
        try:
            result = task(cfg, **kwargs)
        except BaseException as err:  # noqa: BLE001 - record every failure, then re-raise it
            write_status(out_dir, "failed", task=task.__name__, overrides=overrides,
                         error=f"{type(err).__name__}: {err}", traceback=traceback.format_exc(),
                         seconds=round(time.time() - started, 1))
            log.error(f"{task.__name__} failed in {out_dir}: {type(err).__name__}: {err}")
            raise
        write_status(out_dir, "finished", task=task.__name__, overrides=overrides,
                     seconds=round(time.time() - started, 1), **_status_extra(out_dir))
        return result

    return wrapped


def _status_extra(out_dir: Path) -> dict[str, Any]:
    """What the finished job recorded beside its metrics (the data report) for ``status.json``."""
    path = out_dir / DATA_REPORT_FILE
    if path.is_file():
        return {"data": json.loads(path.read_text())}
    return {}


def _comparable(overrides: list[str]) -> list[str]:
    """A job's overrides without ``resume=...`` (the rerun adds it; it does not change what the job computes)."""
    return sorted(o for o in overrides if o.lstrip("+~").split("=", 1)[0] != "resume")


def finished_attempt(out_dir: Path, overrides: list[str]) -> dict[str, float] | None:
    """The metrics of an earlier attempt of this job in ``out_dir`` if it finished; None if there is none or
    it did not finish. Raises ``ConfigError`` when the folder holds a different job (the rerun's sweep values
    or their order differ from the first run's), so a resumed sweep never mixes two sweeps, and when its
    ``status.json`` or ``metrics.json`` is truncated or not what gageo writes (the error names the file)."""
    from gageo.engine.validation import ConfigError

    path = out_dir / STATUS_FILE
    if not path.is_file():
        return None
    status = _read_record(path, "a JSON object", dict)
    previous = status.get("overrides")
    if previous is not None and not (isinstance(previous, list) and all(isinstance(o, str) for o in previous)):
        raise ConfigError(f"resume=true: {path}: 'overrides' is {previous!r}, not a list of strings; "
                          f"{_UNREADABLE_ADVICE}")
    if previous is not None and _comparable(list(previous)) != _comparable(overrides):
        raise ConfigError(f"resume=true: {out_dir} holds a job with overrides {_comparable(list(previous))}, but this "
                          f"job has {_comparable(overrides)}; rerun the first command unchanged (same sweep values "
                          "in the same order) with hydra.sweep.dir=<its sweep folder> resume=true")
    metrics = out_dir / METRICS_FILE
    if status.get("status") != "finished" or not metrics.is_file():
        return None
    values = _read_record(metrics, "a JSON object of metric values", dict)
    bad = {k: v for k, v in values.items() if isinstance(v, bool) or not isinstance(v, (int, float))}
    if bad:
        raise ConfigError(f"resume=true: {metrics}: values that are not numbers: {dict(list(bad.items())[:5])}; "
                          f"{_UNREADABLE_ADVICE}")
    return {k: float(v) for k, v in values.items()}


_UNREADABLE_ADVICE = ("cannot tell which job this folder holds or what it recorded; move the folder aside (or "
                      "delete its status.json) to run the job again")


def _read_record(path: Path, expected: str, kind: type) -> Any:
    """A run record (``status.json`` / ``metrics.json``) as ``kind``, or a ``ConfigError`` naming the file.

    Both are written whole (``status.json`` atomically), so a torn or foreign file is not a state of a
    job that gageo wrote: resuming past it could mix this job with another one, so it is refused."""
    from gageo.engine.validation import ConfigError

    try:
        value = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"resume=true: {path} is not valid JSON ({err}); {_UNREADABLE_ADVICE}") from err
    if not isinstance(value, kind):
        raise ConfigError(f"resume=true: {path}: expected {expected}, got {type(value).__name__}; "
                          f"{_UNREADABLE_ADVICE}")
    return value


def resume_point(cfg: DictConfig, out_dir: Path) -> str | None:
    """With ``resume=true``: the run folder's ``last.ckpt`` when an earlier attempt left one; otherwise the
    job starts afresh, and checkpoints an earlier attempt left without a ``last.ckpt`` are moved aside (a
    stale best checkpoint must not pass for this attempt's)."""
    folder = out_dir / "checkpoints"
    last = folder / "last.ckpt"
    if last.exists():
        log.info(f"resume=true: continuing the interrupted job from {last}")
        return str(last)
    if folder.is_dir() and any(folder.iterdir()):
        aside = out_dir / f"checkpoints.stale-{time.strftime('%Y%m%d-%H%M%S')}"
        if is_rank_zero():
            os.replace(folder, aside)
        log.warning(f"resume=true: no last.ckpt in {folder}; the job starts afresh, its earlier checkpoints were "
                    f"moved to {aside}")
    return None


def job_overrides() -> list[str]:
    try:
        from hydra.core.hydra_config import HydraConfig

        return list(HydraConfig.get().overrides.task)
    except Exception:  # noqa: BLE001 - no Hydra context (plain function call)
        return []
