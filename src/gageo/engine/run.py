"""The train / evaluate jobs behind ``src/train.py`` and ``src/eval.py``.

``train(cfg)`` validates the config, seeds, builds the datamodule, the GAGeoLitModule (network,
criterion, metrics factory), callbacks, loggers and the Trainer from the composed Hydra config, fits
(resuming exactly from ``cfg.ckpt_path`` when given), tests the best checkpoint on every split x setup x
prompt type beside the mean-box baseline, and writes the results table (Markdown, CSV, JSON) into the
run folder. ``evaluate(cfg)`` rebuilds the model from the config embedded in a checkpoint and runs the
same test. Both are wrapped by ``gageo.engine.jobs.task_wrapper`` (``status.json``, resume).
``build_lit_module(cfg.model)`` instantiates the ``model`` node as it stands; ``load_model(ckpt)``
rebuilds a trained module for notebooks (the network alone: ``gageo.weights.load_network``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import hydra
import lightning.pytorch as pl
import torch
from omegaconf import DictConfig, OmegaConf, open_dict

from gageo.config import register_resolvers, upgrade_data_config, upgrade_model_config
from gageo.engine.jobs import (
    CONFIG_FILE,
    DATA_REPORT_FILE,
    METRICS_FILE,
    is_rank_zero,
    job_overrides,
    output_dir_of,
    resume_point,
    task_wrapper,
)
from gageo.engine.lit_module import GAGeoLitModule
from gageo.engine.resumable import ExactResumeCallback
from gageo.engine.validation import validate_config
from gageo.utils.instantiate import instantiate_children
from gageo.utils.launch_env import check_single_process_rank
from gageo.utils.logging import get_logger
from gageo.utils.rich_utils import print_config_tree
from gageo.weights import load_pretrained, load_torch_file, resolve_checkpoint, verify_checkpoint

log = get_logger(__name__)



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


def build_lit_module(model_cfg: DictConfig) -> GAGeoLitModule:
    """Instantiate the ``model`` node as it stands (GAGeoLitModule with its network, criterion and metrics
    factory; every key but ``weights``), then load the official weights it names into the network."""
    register_resolvers()
    node = OmegaConf.to_container(model_cfg, resolve=True)
    weights = node.pop("weights", None)
    module = hydra.utils.instantiate(node, _convert_="partial")
    load_configured_weights(module.net, weights)
    return module


def _plain(node: Any) -> dict:
    if node is None:
        return {}
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else dict(node)


WEIGHT_FILE_KEYS = {"encoder": "encoder_weights", "backbone": "backbone_weights", "sam2": "sam2_weights",
                    "gageo": "checkpoint"}


def load_configured_weights(net: torch.nn.Module, weights: Mapping[str, Any] | None) -> None:
    """Load the official weight files named in ``model.weights`` (local paths; nothing is downloaded)
    with ``gageo.weights.load_pretrained``: encoder, backbone variant, SAM2 prompt encoder, then a
    whole GAGeo checkpoint; each load is strict and reports missing / unexpected keys."""
    weights = dict(weights or {})
    unknown = sorted(set(weights) - set(WEIGHT_FILE_KEYS) - {"allow_pickle", "load_camera_head"})
    if unknown:  # a misspelled key would otherwise load nothing without a word
        raise KeyError(f"model.weights: unknown key(s) {unknown}; known: {sorted(WEIGHT_FILE_KEYS)} + "
                       "allow_pickle, load_camera_head")
    files = {WEIGHT_FILE_KEYS[k]: v for k, v in weights.items() if k in WEIGHT_FILE_KEYS and v}
    if not files:
        return
    options = {k: bool(weights[k]) for k in ("allow_pickle", "load_camera_head") if k in weights}
    for report in load_pretrained(net, **files, **options):
        log.info(str(report))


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
    out_dir = output_dir_of(cfg)
    if cfg.get("print_config", False):
        print_config_tree(cfg)
    if is_rank_zero():
        (out_dir / CONFIG_FILE).write_text(OmegaConf.to_yaml(resolved_config(cfg)))
    pl.seed_everything(int(cfg.seed), workers=True)
    return out_dir


@task_wrapper
def train(cfg: DictConfig) -> dict[str, float]:
    """Train (and test) as configured; returns every logged metric as floats."""
    out_dir = _start_run(cfg, stage="fit")

    datamodule = build_datamodule(cfg)
    model = build_lit_module(cfg.model)
    model.run_config = resolved_config(cfg)
    callbacks = instantiate_children(cfg.get("callbacks"), "callbacks")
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


def merge_checkpoint_config(cfg: DictConfig, checkpoint: Mapping[str, Any], ckpt_path: Path) -> DictConfig:
    """Take the ``model`` node (and, unless overridden, the data settings the model depends on) from the
    config embedded in the checkpoint; the eval config keeps trainer / logger / paths / test data."""
    embedded = checkpoint.get("gageo_config")
    if embedded is None:
        raise KeyError(f"{ckpt_path}: no embedded 'gageo_config' (not written by gageo's train job?); "
                       "pass use_checkpoint_config=false and the model groups instead")
    embedded = OmegaConf.create({**embedded, "model": upgrade_model_config(dict(embedded["model"])),
                                 **({"data": upgrade_data_config(dict(embedded["data"]))} if "data" in embedded else {})})
    cfg = cfg.copy()
    with open_dict(cfg):
        cfg.model = embedded.model
        if cfg.get("inherit_data_from_checkpoint", True) and "data" in embedded:
            # evaluation must see the data the model was trained for (image size, dataset root), but
            # test-time keys given in the eval config (e.g. a zero-shot set) replace the embedded ones.
            merged = embedded.data.copy()
            for key, value in _explicit_data_overrides(cfg).items():
                OmegaConf.update(merged, key, value, merge=False, force_add=True)
            cfg.data = merged
    return cfg


def _explicit_data_overrides(cfg: DictConfig) -> dict[str, Any]:
    """Data keys (dotted) set on the command line (``data.*``) or by an eval experiment
    (``eval_data_overrides``), resolved against the eval config."""
    keys: dict[str, Any] = {}
    extra = cfg.get("eval_data_overrides")
    if extra is not None:
        keys.update(OmegaConf.to_container(extra, resolve=True))
    for override in job_overrides():
        name = override.lstrip("+~").split("=", 1)[0]
        if name.startswith("data."):
            value = OmegaConf.select(cfg, name)
            keys[name[len("data."):]] = OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value
    return keys


def load_model(ckpt_path: str | Path, map_location: str | torch.device = "cpu",
               allow_pickle: bool = False) -> GAGeoLitModule:
    """Rebuild a trained GAGeoLitModule from a checkpoint's embedded config (for notebooks / scripts).

    The file (or a run folder's best checkpoint) is read with ``weights_only=True`` unless ``allow_pickle``
    (trusted files only)."""
    checkpoint = load_torch_file(resolve_checkpoint(ckpt_path), allow_pickle=allow_pickle, map_location=map_location)
    embedded = checkpoint.get("gageo_config")
    if embedded is None:
        raise KeyError(f"{ckpt_path}: no embedded 'gageo_config'")
    cfg = OmegaConf.create({**embedded, "model": upgrade_model_config(dict(embedded["model"]))})
    with open_dict(cfg):
        cfg.model.weights = None
    model = build_lit_module(cfg.model)
    model.load_state_dict(checkpoint["state_dict"], strict=True)
    model.run_config = embedded
    return model.eval()

