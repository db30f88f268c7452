"""The train / evaluate jobs behind ``src/train.py`` and ``src/eval.py``.

``train(cfg)`` validates the config, seeds, builds the datamodule, the GAGeoLitModule (network,
criterion, metrics factory), callbacks, loggers and the Trainer from the composed Hydra config, fits
(resuming exactly from ``cfg.ckpt_path`` when given), tests the best checkpoint on every split x setup x
prompt type beside the mean-box baseline, and writes the results table (Markdown, CSV, JSON) into the
run folder. ``evaluate(cfg)`` rebuilds the model from the config embedded in a checkpoint and runs the
same test. Both are wrapped by ``task_wrapper``, which writes ``status.json`` (``running`` ->
``finished`` | ``failed`` with the error) so that ``src/report.py`` can mark failed or unfinished
sweep jobs instead of dropping them. ``load_model(ckpt)`` rebuilds a trained network for notebooks.
"""

from __future__ import annotations

import functools
import json
import os
import time
import traceback
import weakref
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import hydra
import lightning.pytorch as pl
import torch
from omegaconf import DictConfig, OmegaConf, open_dict

from gageo.engine.lit_module import GAGeoLitModule
from gageo.engine.resumable import ExactResumeCallback, wrap_train_dataloader
from gageo.engine.validation import validate_config
from gageo.utils.config import register_resolvers
from gageo.utils.instantiate import instantiate_children
from gageo.utils.logging import get_logger
from gageo.utils.rich_utils import print_config_tree
from gageo.utils.torch_files import load_torch_file, resolve_checkpoint, verify_checkpoint

log = get_logger(__name__)
# the size presets' ${gageo_preset:...}; here too because a launcher's worker process (submitit) imports
# this module to unpickle the task but never runs the entry point's module body
register_resolvers()

STATUS_FILE = "status.json"
METRICS_FILE = "metrics.json"
CONFIG_FILE = "config_resolved.yaml"
DATA_REPORT_FILE = "data_report.json"


# ---------------------------------------------------------------------------------------------- helpers
def output_dir_of(cfg: DictConfig) -> Path:
    """The run folder (``cfg.paths.output_dir``), created if needed."""
    out = Path(str(cfg.paths.output_dir))
    out.mkdir(parents=True, exist_ok=True)
    return out


def _is_rank_zero() -> bool:
    """Global rank 0, the one process that writes run files: Lightning's rank (set by the strategy; before
    that read from RANK / LOCAL_RANK / SLURM_PROCID), and, where only Lightning's own launcher variables
    are set (LOCAL_RANK + NODE_RANK, no global RANK or SLURM_PROCID), node 0 only."""
    from lightning.fabric.utilities.rank_zero import rank_zero_only

    if int(getattr(rank_zero_only, "rank", 0) or 0) != 0:
        return False
    if "RANK" in os.environ or "SLURM_PROCID" in os.environ:
        return True
    return int(os.environ.get("NODE_RANK", os.environ.get("GROUP_RANK", "0"))) == 0


def write_status(out_dir: Path, status: str, **extra: Any) -> None:
    """Write ``status.json`` atomically (rank 0 only)."""
    if not _is_rank_zero():
        return
    payload = {"status": status, "time": time.strftime("%Y-%m-%dT%H:%M:%S"), **extra}
    tmp = out_dir / f".{STATUS_FILE}.tmp"
    tmp.write_text(json.dumps(payload, indent=2, default=str))
    os.replace(tmp, out_dir / STATUS_FILE)


def task_wrapper(task: Callable[[DictConfig], dict]) -> Callable[[DictConfig], dict]:
    """Record the job's fate in ``status.json``; log the error of a failed job and re-raise it.

    In a Hydra multirun the basic launcher runs the remaining jobs and raises the first failure at the
    end, so one failed ablation never hides the others, and ``report.py`` marks it ``failed``.
    """

    @functools.wraps(task)
    def wrapped(cfg: DictConfig) -> dict:
        out_dir = output_dir_of(cfg)
        overrides = _job_overrides()
        if cfg.get("resume", False):
            done = finished_attempt(out_dir, overrides)
            if done is not None:
                log.info(f"resume=true: {out_dir} already finished with these overrides; skipped")
                return done
        write_status(out_dir, "running", task=task.__name__, overrides=overrides)
        started = time.time()
        try:
            result = task(cfg)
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
    or their order differ from the first run's), so a resumed sweep never mixes two sweeps."""
    path = out_dir / STATUS_FILE
    if not path.is_file():
        return None
    try:
        status = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None  # a torn write of a killed run: not finished
    previous = status.get("overrides")
    if previous is not None and _comparable(list(previous)) != _comparable(overrides):
        from gageo.engine.validation import ConfigError

        raise ConfigError(f"resume=true: {out_dir} holds a job with overrides {_comparable(list(previous))}, but this "
                          f"job has {_comparable(overrides)}; rerun the first command unchanged (same sweep values "
                          "in the same order) with hydra.sweep.dir=<its sweep folder> resume=true")
    metrics = out_dir / METRICS_FILE
    if status.get("status") != "finished" or not metrics.is_file():
        return None
    return {k: float(v) for k, v in json.loads(metrics.read_text()).items() if isinstance(v, (int, float))}


def _resume_point(cfg: DictConfig, out_dir: Path) -> str | None:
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
        if _is_rank_zero():
            os.replace(folder, aside)
        log.warning(f"resume=true: no last.ckpt in {folder}; the job starts afresh, its earlier checkpoints were "
                    f"moved to {aside}")
    return None


def _job_overrides() -> list[str]:
    try:
        from hydra.core.hydra_config import HydraConfig

        return list(HydraConfig.get().overrides.task)
    except Exception:  # noqa: BLE001 - no Hydra context (plain function call)
        return []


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
    return hydra.utils.instantiate(cfg.data, _convert_="partial")


def build_lit_module(model_cfg: DictConfig, seed: int = 42) -> GAGeoLitModule:
    """Build the GAGeoLitModule from the ``model`` node: network, criterion and metrics factory are
    instantiated here (never inside the module), then official weights are loaded if configured."""
    net = hydra.utils.instantiate(model_cfg.net, _convert_="partial")
    criterion = hydra.utils.instantiate(model_cfg.criterion, _convert_="partial")
    metrics = hydra.utils.instantiate(model_cfg.metrics, _convert_="partial")
    load_configured_weights(net, model_cfg.get("weights"))
    return GAGeoLitModule(
        net=net,
        criterion=criterion,
        metrics=metrics,
        optimizer=_plain(model_cfg.get("optimizer")),
        scheduler=_plain(model_cfg.get("scheduler")),
        val_prompt=model_cfg.get("val_prompt", "point"),
        test_prompts=list(model_cfg.get("test_prompts", ["point", "box", "mask"])),
        max_consecutive_nonfinite=int(model_cfg.get("max_consecutive_nonfinite", 5)),
        compile=bool(model_cfg.get("compile", False)),
        weights=_plain(model_cfg.get("weights")),
        seed=seed,
        test_precision=str(model_cfg.get("test_precision", "32-true")),
        official_schedule_length=bool(model_cfg.get("official_schedule_length", True)),
    )


def _plain(node: Any) -> dict:
    if node is None:
        return {}
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else dict(node)


WEIGHT_FILE_KEYS = {"encoder": "encoder_weights", "backbone": "backbone_weights", "sam2": "sam2_weights",
                    "gageo": "checkpoint"}


def load_configured_weights(net: torch.nn.Module, weights: Mapping[str, Any] | None) -> None:
    """Load the official weight files named in ``model.weights`` (local paths; nothing is downloaded)
    with ``gageo.models.weights.load_pretrained``: encoder, backbone variant, SAM2 prompt encoder, then a
    whole GAGeo checkpoint; each load is strict and reports missing / unexpected keys."""
    weights = dict(weights or {})
    unknown = sorted(set(weights) - set(WEIGHT_FILE_KEYS) - {"allow_pickle", "load_camera_head"})
    if unknown:  # a misspelled key would otherwise load nothing without a word
        raise KeyError(f"model.weights: unknown key(s) {unknown}; known: {sorted(WEIGHT_FILE_KEYS)} + "
                       "allow_pickle, load_camera_head")
    files = {WEIGHT_FILE_KEYS[k]: v for k, v in weights.items() if k in WEIGHT_FILE_KEYS and v}
    if not files:
        return
    from gageo.models.weights import load_pretrained  # only needed when weights are configured

    options = {k: bool(weights[k]) for k in ("allow_pickle", "load_camera_head") if k in weights}
    for report in load_pretrained(net, **files, **options):
        log.info(str(report))


def build_trainer(cfg: DictConfig, callbacks: list | None = None, loggers: list | None = None) -> pl.Trainer:
    log.info(f"trainer <{cfg.trainer._target_}>")
    return hydra.utils.instantiate(cfg.trainer, callbacks=callbacks or [], logger=loggers or False,
                                   _convert_="partial")


# ---------------------------------------------------------------------------------------------- results
def write_results(rows: list[dict[str, Any]], out_dir: Path, title: str = "GAGeo",
                  data_report: Mapping[str, Any] | None = None) -> dict[str, Path]:
    """Write the test rows as ``results.{md,csv,json}`` in ``out_dir`` and print the rich tables; the data
    report (skipped records, unknown fields) goes into the Markdown header and the JSON."""
    if not _is_rank_zero() or not rows:
        return {}
    from gageo.engine.tables import write_tables

    return write_tables(rows, out_dir, title=title, data_report=data_report)


def _save_run_metrics(out_dir: Path, metrics: Mapping[str, float]) -> None:
    if _is_rank_zero():
        (out_dir / METRICS_FILE).write_text(json.dumps(dict(metrics), indent=2, sort_keys=True))


# ---------------------------------------------------------------------------------------------- jobs
def _start_run(cfg: DictConfig, stage: str) -> Path:
    """What every run does first: validate the config, print it, save it resolved, seed; returns the run folder."""
    if cfg.get("validate_config", True):
        validate_config(cfg, stage=stage)
    out_dir = output_dir_of(cfg)
    if cfg.get("print_config", False):
        print_config_tree(cfg)
    if _is_rank_zero():
        (out_dir / CONFIG_FILE).write_text(OmegaConf.to_yaml(resolved_config(cfg)))
    pl.seed_everything(int(cfg.seed), workers=True)
    return out_dir


@task_wrapper
def train(cfg: DictConfig) -> dict[str, float]:
    """Train (and test) as configured; returns every logged metric as floats."""
    out_dir = _start_run(cfg, stage="fit")

    datamodule = build_datamodule(cfg)
    model = build_lit_module(cfg.model, seed=int(cfg.seed))
    model.run_config = resolved_config(cfg)
    callbacks = instantiate_children(cfg.get("callbacks"), "callbacks")
    loggers = instantiate_children(cfg.get("logger"), "logger")
    if not loggers:  # LearningRateMonitor refuses to run without a logger
        callbacks = [cb for cb in callbacks if not isinstance(cb, pl.callbacks.LearningRateMonitor)]
    if cfg.get("exact_resume", True):
        callbacks.append(ExactResumeCallback())
    trainer = build_trainer(cfg, callbacks, loggers)
    if cfg.get("exact_resume", True):
        # epoch-pinned order, mid-epoch skip on restart, per-sample RNG seeds (gageo.engine.resumable)
        wrap_train_dataloader(datamodule, int(cfg.seed), weakref.ref(trainer))
    for lg in loggers:
        lg.log_hyperparams(resolved_config(cfg))

    # every checkpoint this job reads is read safely (weights_only=True, whatever the environment says);
    # allow_pickle=true is the one opt-in, for files the user trusts
    allow_pickle = bool(cfg.get("allow_pickle", False))
    metrics: dict[str, float] = {}
    if cfg.get("train", True):
        resume = cfg.get("ckpt_path")
        if not resume and cfg.get("resume", False):
            resume = _resume_point(cfg, out_dir)
        if resume:
            verify_checkpoint(resume, allow_pickle=allow_pickle)
        log.info("fitting" + (f" (resuming from {resume})" if resume else ""))
        trainer.fit(model=model, datamodule=datamodule, ckpt_path=resume, weights_only=not allow_pickle)
        metrics.update(_to_float_dict(trainer.callback_metrics))
        if model.nonfinite_total:
            log.warning(f"{model.nonfinite_total} training step(s) were skipped for non-finite loss / gradient")
        metrics["train/nonfinite_steps"] = float(model.nonfinite_total)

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
    if _is_rank_zero():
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
    model = build_lit_module(cfg.model, seed=int(cfg.seed))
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
    embedded = OmegaConf.create(embedded)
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
    for override in _job_overrides():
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
    cfg = OmegaConf.create(embedded)
    with open_dict(cfg):
        cfg.model.weights = None
    model = build_lit_module(cfg.model, seed=int(cfg.get("seed", 42)))
    model.load_state_dict(checkpoint["state_dict"], strict=True)
    model.run_config = embedded
    return model.eval()

