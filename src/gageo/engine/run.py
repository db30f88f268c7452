"""The train / evaluate jobs behind ``src/train.py`` and ``src/eval.py``.

``train(cfg)`` validates the config, seeds, builds the datamodule, the GAGeoLitModule (network,
criterion, metrics factory), callbacks, loggers and the Trainer from the composed Hydra config, fits
(resuming exactly from ``cfg.ckpt_path`` when given), tests the best checkpoint on every split x setup x
prompt type beside the mean-box baseline, and writes the results table (Markdown, CSV, JSON) into the
run folder. ``evaluate(cfg)`` rebuilds the model from the config embedded in a checkpoint and runs the
same test. Both are wrapped by ``gageo.engine.jobs.task_wrapper`` (``status.json``, resume).
``build_lit_module(cfg.model)`` instantiates the ``model`` node as it stands; ``load_model(ckpt)``
rebuilds a trained module for notebooks (the network alone: ``gageo.weights.load_network``); both live in
``gageo.engine.loading`` and are handed on here.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import hydra
import lightning.pytorch as pl
import torch
from omegaconf import DictConfig, OmegaConf, open_dict

from gageo.engine.jobs import (
    CONFIG_FILE,
    DATA_REPORT_FILE,
    METRICS_FILE,
    is_rank_zero,
    output_dir_of,
    resume_point,
    task_wrapper,
)
from gageo.engine.loading import build_lit_module, load_model, merge_checkpoint_config
from gageo.engine.resumable import ExactResumeCallback
from gageo.engine.validation import check_training_weights, validate_config
from gageo.utils.instantiate import instantiate_children
from gageo.utils.launch_env import check_single_process_rank
from gageo.utils.logging import get_logger
from gageo.utils.rich_utils import print_config_tree
from gageo.weights import load_torch_file, resolve_checkpoint, verify_checkpoint

log = get_logger(__name__)

# the jobs, and the module builders they use (gageo.engine.loading), which scripts import from here
__all__ = ["build_datamodule", "build_lit_module", "build_trainer", "evaluate", "load_model",
           "merge_checkpoint_config", "metric_value", "resolved_config", "train", "write_results"]



# ---------------------------------------------------------------------------------------------- helpers
def _to_float_dict(metrics: Mapping[str, Any]) -> dict[str, float]:
    out = {}
    for key, value in metrics.items():
        if isinstance(value, torch.Tensor):
            if value.numel() != 1:
                continue
            value = value.item()
        if isinstance(value, (int, float)):
            out[key] = float(value)
    return out


def metric_value(metrics: Mapping[str, float], name: str | None) -> float | None:
    """The value a sweeper optimises (``cfg.optimized_metric``); None (with a warning) when not logged."""
    if not name:
        return None
    if name not in metrics:
        log.warning(f"optimized_metric={name!r} was not logged; available: {sorted(metrics)[:20]} ...")
        return None
    return float(metrics[name])


def resolved_config(cfg: DictConfig) -> dict:
    """The resolved config without the ``hydra`` node (plain containers; embedded in checkpoints)."""
    container = OmegaConf.to_container(cfg, resolve=True)
    container.pop("hydra", None)
    return container


# ---------------------------------------------------------------------------------------------- building
def build_datamodule(cfg: DictConfig) -> pl.LightningDataModule:
    log.info(f"datamodule <{cfg.data._target_}>")
    # exact_resume=false: a plain training loader instead of the resumable one (gageo.data.resumable_loader)
    extra = {} if cfg.get("exact_resume", True) else {"resumable": False}  # (eval.yaml does not train)
    return hydra.utils.instantiate(cfg.data, _convert_="partial", **extra)


def build_trainer(cfg: DictConfig, callbacks: list | None = None, loggers: list | None = None) -> pl.Trainer:
    log.info(f"trainer <{cfg.trainer._target_}>")
    trainer = hydra.utils.instantiate(cfg.trainer, callbacks=callbacks or [], logger=loggers or False,
                                      _convert_="partial")
    check_single_process_rank(trainer.world_size)  # a stale RANK=1 would silently write no run files
    return trainer


# ---------------------------------------------------------------------------------------------- results
def write_results(rows: list[dict[str, Any]], out_dir: Path, title: str = "GAGeo",
                  data_report: Mapping[str, Any] | None = None) -> dict[str, Path]:
    """Write the test rows as ``results.{md,csv,json}`` in ``out_dir`` and print the rich tables; the data
    report (skipped records, unknown fields) goes into the Markdown header and the JSON."""
    if not is_rank_zero() or not rows:
        return {}
    from gageo.engine.tables import write_tables

    return write_tables(rows, out_dir, title=title, data_report=data_report)


def _save_run_metrics(out_dir: Path, metrics: Mapping[str, float]) -> None:
    if is_rank_zero():
        (out_dir / METRICS_FILE).write_text(json.dumps(dict(metrics), indent=2, sort_keys=True))


# ---------------------------------------------------------------------------------------------- jobs
def _start_run(cfg: DictConfig, stage: str) -> Path:
    """What every run does first: validate the config, print it, save it resolved, seed; returns the run folder."""
    if cfg.get("validate_config", True):
        validate_config(cfg, stage=stage)
    if stage == "fit" and cfg.get("train", True):  # not behind validate_config: one explicit opt-in passes it
        check_training_weights(cfg)
    out_dir = output_dir_of(cfg)
    if cfg.get("print_config", False):
        print_config_tree(cfg)
    if is_rank_zero():
        (out_dir / CONFIG_FILE).write_text(OmegaConf.to_yaml(resolved_config(cfg)))
    pl.seed_everything(int(cfg.seed), workers=True)
    return out_dir


@task_wrapper
def train(cfg: DictConfig, extra_callbacks: Sequence[pl.Callback] = ()) -> dict[str, float]:
    """Train (and test) as configured; returns every logged metric as floats. ``extra_callbacks`` join the
    configured ones (for Python callers that observe a run, e.g. ``benchmarks/profile_epoch.py``)."""
    out_dir = _start_run(cfg, stage="fit")

    datamodule = build_datamodule(cfg)
    model = build_lit_module(cfg.model)
    model.run_config = resolved_config(cfg)
    callbacks = [*instantiate_children(cfg.get("callbacks"), "callbacks"), *extra_callbacks]
    loggers = instantiate_children(cfg.get("logger"), "logger")
    if not loggers:  # LearningRateMonitor refuses to run without a logger
        callbacks = [cb for cb in callbacks if not isinstance(cb, pl.callbacks.LearningRateMonitor)]
    if cfg.get("exact_resume", True):
        callbacks.append(ExactResumeCallback())
    trainer = build_trainer(cfg, callbacks, loggers)
    for lg in loggers:
        lg.log_hyperparams(resolved_config(cfg))

    # every checkpoint this job reads is read safely (weights_only=True, whatever the environment says);
    # allow_pickle=true is the one opt-in, for files the user trusts
    allow_pickle = bool(cfg.get("allow_pickle", False))
    metrics: dict[str, float] = {}
    if cfg.get("train", True):
        resume = cfg.get("ckpt_path")
        if not resume and cfg.get("resume", False):
            resume = resume_point(cfg, out_dir)
        if resume:
            verify_checkpoint(resume, allow_pickle=allow_pickle)
        log.info("fitting" + (f" (resuming from {resume})" if resume else ""))
        trainer.fit(model=model, datamodule=datamodule, ckpt_path=resume, weights_only=not allow_pickle)
        metrics.update(_to_float_dict(trainer.callback_metrics))
        if model.nonfinite.total:
            log.warning(f"{model.nonfinite.total} training step(s) were skipped for non-finite loss / gradient")
        metrics["train/nonfinite_steps"] = float(model.nonfinite.total)

    if cfg.get("test", True):
        if cfg.get("train", True):
            ckpt = _best_checkpoint(trainer)
        else:
            ckpt = str(resolve_checkpoint(cfg.ckpt_path)) if cfg.get("ckpt_path") else None
        if ckpt:
            verify_checkpoint(ckpt, allow_pickle=allow_pickle)
        log.info(f"testing {'checkpoint ' + str(ckpt) if ckpt else 'the current weights'}")
        trainer.test(model=model, datamodule=datamodule, ckpt_path=ckpt, weights_only=not allow_pickle,
                     verbose=False)
        metrics.update(_to_float_dict(trainer.callback_metrics))
    data_report = _record_data_report(datamodule, out_dir, metrics)
    if cfg.get("test", True):
        write_results(model.test_rows, out_dir, title=f"{cfg.task_name}: test", data_report=data_report)
    _save_run_metrics(out_dir, metrics)
    return metrics


def _record_data_report(datamodule: pl.LightningDataModule, out_dir: Path, metrics: dict[str, float]) -> dict:
    """The datamodule's account of records skipped (``data.on_bad_record=skip``) and unknown record fields:
    written to ``data_report.json`` (``status.json`` takes it over), its totals added to the metrics."""
    report = datamodule.data_report() if hasattr(datamodule, "data_report") else {}
    skipped = sum(int(f["skipped"]) for f in report.get("skipped_records", {}).values())  # records, not problems
    unknown = sum(int(f["count"]) for fields in report.get("unknown_fields", {}).values() for f in fields.values())
    metrics["data/skipped_records"] = float(skipped)
    metrics["data/unknown_fields"] = float(unknown)
    if is_rank_zero():
        (out_dir / DATA_REPORT_FILE).write_text(json.dumps(report, indent=2, sort_keys=True))
    return report


def _best_checkpoint(trainer: pl.Trainer) -> str | None:
    cb = trainer.checkpoint_callback
    best = getattr(cb, "best_model_path", "") if cb is not None else ""
    if best and Path(best).exists():  # a file, or a folder of shards (DeepSpeed)
        return best
    log.warning("no best checkpoint was written (no checkpoint callback or no validation); "
                "testing the current weights")
    return None


@task_wrapper
def evaluate(cfg: DictConfig) -> dict[str, float]:
    """Evaluate ``cfg.ckpt_path`` on every split x setup x prompt type; returns the logged metrics."""
    if OmegaConf.is_missing(cfg, "ckpt_path") or not cfg.ckpt_path:
        from gageo.engine.validation import ConfigError

        raise ConfigError("ckpt_path: give the checkpoint to evaluate, e.g. "
                          "ckpt_path=outputs/train/runs/<timestamp>/checkpoints/last.ckpt")
    ckpt_path = resolve_checkpoint(str(cfg.ckpt_path))  # a run folder stands for its best checkpoint
    if ckpt_path.is_dir():
        raise FileNotFoundError(f"ckpt_path: {ckpt_path} is a folder (a DeepSpeed checkpoint of shards?); convert it "
                                "to one file first with lightning.pytorch.utilities.deepspeed."
                                "convert_zero_checkpoint_to_fp32_state_dict(folder, file)")
    if not ckpt_path.is_file():
        raise FileNotFoundError(f"ckpt_path: no checkpoint file at {ckpt_path}")
    # Safe by default: a checkpoint is tensors, dicts and plain values; only `allow_pickle=true` (for a
    # checkpoint you trust that holds other Python objects) unpickles arbitrary objects.
    checkpoint = load_torch_file(ckpt_path, allow_pickle=bool(cfg.get("allow_pickle", False)))
    if cfg.get("use_checkpoint_config", True):
        cfg = merge_checkpoint_config(cfg, checkpoint, ckpt_path)
    cfg = apply_eval_precision(cfg)
    out_dir = _start_run(cfg, stage="test")

    datamodule = build_datamodule(cfg)
    with open_dict(cfg):
        cfg.model.weights = None  # the checkpoint carries the trained weights
    model = build_lit_module(cfg.model)
    model.run_config = resolved_config(cfg)
    loggers = instantiate_children(cfg.get("logger"), "logger")
    callbacks = instantiate_children(cfg.get("callbacks"), "callbacks")
    trainer = build_trainer(cfg, callbacks, loggers)
    model.load_state_dict(checkpoint["state_dict"], strict=True)
    trainer.test(model=model, datamodule=datamodule, verbose=False)
    metrics = _to_float_dict(trainer.callback_metrics)
    data_report = _record_data_report(datamodule, out_dir, metrics)
    write_results(model.test_rows, out_dir, title=f"{cfg.task_name}: {ckpt_path.name}", data_report=data_report)
    _save_run_metrics(out_dir, metrics)
    return metrics


def apply_eval_precision(cfg: DictConfig) -> DictConfig:
    """``precision=fp32`` evaluates in float32 with no autocast (the official evaluator), ``precision=bf16``
    under the trainer's bf16 autocast (``trainer.precision=bf16-mixed``, ``model.test_precision=trainer``);
    null leaves the trainer / model settings as composed."""
    precision = cfg.get("precision")
    if precision is None:
        return cfg
    from gageo.utils.precision import INFERENCE_PRECISIONS

    if precision not in INFERENCE_PRECISIONS:
        from gageo.engine.validation import ConfigError

        raise ConfigError(f"precision={precision!r} is not one of {INFERENCE_PRECISIONS} (or null)")
    cfg = cfg.copy()
    with open_dict(cfg):
        cfg.model.test_precision = "32-true" if precision == "fp32" else "trainer"
        if precision == "bf16":
            cfg.trainer.precision = "bf16-mixed"
    return cfg
