"""Where the results of validation and test go: metric collections, logged names and result rows per loader.

``GAGeoLitModule`` keeps one ``GeoLocMetrics`` per validation loader, and per test loader one per prompt
type the loader supports plus one for the mean-box baseline, under ``metric_key`` (a ``ModuleDict`` key).
A loader the data module did not announce gets a placeholder (``val3``, every prompt type). A validation
loader logs under its setup (``val/d2s/acc50``) when there is one validation split (official), under its
name (``val/seen/d2s/acc50``) with several; a test epoch gives one row per (model, split, setup, prompt)
(``GAGeoLitModule.test_rows``, the results tables' input) and logs ``test/<split>/<setup>/<prompt or
baseline>/<metric>``, per-group entries (a ``/`` in the metric name) only in the tables. Plain functions of
``EvalLoader`` lists; nothing here knows Lightning.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from gageo.constants import PROMPT_TYPES
from gageo.data.loaders import EvalLoader
from gageo.engine.validation import ConfigError

__all__ = ["BASELINE_ROW", "MODEL_ROW", "STAGES", "check_val_prompt", "loader_at", "metric_key",
           "supported_prompts", "test_entries", "test_log_entries", "test_row", "val_log_entries",
           "validation_tag"]

MODEL_ROW = "GAGeo"
BASELINE_ROW = "mean-box"
STAGES: tuple[str, ...] = ("val", "test")


def metric_key(*parts: str) -> str:
    """The ``ModuleDict`` key of a loader's (and prompt's) metrics."""
    # ModuleDict keys cannot contain "."; "/" is fine but keep keys simple
    return "__".join(p.replace("/", "_") for p in parts)


def loader_at(loaders: Sequence[EvalLoader], stage: str, index: int) -> EvalLoader:
    """The loader ``index`` of ``stage``'s ``loaders``; past their end a placeholder (``val3``, every prompt
    type)."""
    if index < len(loaders):
        return loaders[index]
    name = f"{stage}{index}"
    return EvalLoader(name=name, split=stage, setup=name, prompt_types=PROMPT_TYPES)


def supported_prompts(prompts: Sequence[str], loader: EvalLoader) -> tuple[str, ...]:
    """The prompt types of ``prompts`` that the loader's batches support (triplets: point only)."""
    return tuple(p for p in prompts if p in loader.prompt_types)


def check_val_prompt(prompt: str, loader: EvalLoader) -> None:
    """Refuse a validation prompt type the loader's batches do not provide."""
    if prompt not in loader.prompt_types:
        raise ConfigError(f"model.val_prompt={prompt!r}: validation loader {loader.name!r} only "
                          f"provides {list(loader.prompt_types)} prompts")


def validation_tag(loader: EvalLoader, val_loaders: Sequence[EvalLoader]) -> str:
    """The prefix of a validation loader's logged metrics (module docstring)."""
    several = len({x.split for x in val_loaders}) > 1
    return loader.name if several else loader.setup


def val_log_entries(tag: str, values: Mapping[str, Any]) -> dict[str, float]:
    """The logged values of a validation loader's computed metrics, ``val/<tag>/<metric>`` (per-group
    metrics stay in the test tables)."""
    return {f"val/{tag}/{name}": float(value) for name, value in values.items() if "/" not in name}


def test_entries(loader: EvalLoader, prompts: Sequence[str], baseline: bool) -> list[tuple[str, str, str]]:
    """(row model, prompt, metric key) of a test loader: the network per prompt type of ``prompts`` (those
    evaluated on it), then the mean-box baseline (prompt ``-``) when there is one."""
    entries = [(MODEL_ROW, p, metric_key(loader.name, p)) for p in prompts]
    if baseline:
        entries.append((BASELINE_ROW, "-", metric_key(loader.name, "baseline")))
    return entries


def test_row(model: str, loader: EvalLoader, prompt: str, values: Mapping[str, Any]) -> dict[str, Any]:
    """One results row: the computed metric ``values`` as floats."""
    return {"model": model, "split": loader.split, "setup": loader.setup, "prompt": prompt,
            "metrics": {k: float(v) for k, v in values.items()}}


def test_log_entries(row: Mapping[str, Any]) -> dict[str, float]:
    """The logged values of a results row (per-group metrics stay in the tables)."""
    tag = "baseline" if row["model"] == BASELINE_ROW else row["prompt"]
    prefix = f"test/{row['split']}/{row['setup']}/{tag}"
    return {f"{prefix}/{name}": value for name, value in row["metrics"].items() if "/" not in name}
