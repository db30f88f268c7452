"""The project's one config module: its OmegaConf resolvers and composing its Hydra configs from Python.

``register_resolvers()`` adds the resolvers the configs use (``${gageo_run_name:NAME}``: a checked run-folder name;
``${gageo_device_count:DEVICES}``: processes per node; ``${gageo_new_dir:PATH}``: a run or sweep folder of its
own, created atomically, ``PATH`` or ``PATH_1``, ``PATH_2``, ... when another run took it first;
``${gageo_synthcity_dir:DATA_DIR,VERSION}``: the default folder of a SynthCity dataset version, so that each
version has its own). Nothing registers them as a side effect of an import
elsewhere: the entry points (``gageo.cli.*``, whose module bodies a launcher's worker also runs when it
unpickles the task function), ``compose_config`` and the engine's jobs call it, and it is idempotent.
``compose_config("train", ["backbone=vggt"], output_dir=tmp)`` returns the composed config with the
``hydra`` node exactly as the entry points compose it, registers it as the current HydraConfig (so
``${hydra:...}`` interpolations resolve) and points the run folder at ``output_dir``. ``config_groups()``
lists every group and its options.
"""

from __future__ import annotations

import contextvars
import os
import re
from collections.abc import Sequence
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf, open_dict

CONF_DIR = Path(__file__).resolve().parent / "conf"  # inside the package: found from any install


_RUN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._=,+-]*")


def run_name(name: str) -> str:
    """``task_name`` as one folder name under ``outputs/``; a path (``../x``, ``a/b``, absolute) is refused
    before Hydra creates any folder, so no run writes outside ``outputs/``."""
    name = str(name)
    if not _RUN_NAME.fullmatch(name) or ".." in name:
        raise ValueError(f"task_name={name!r}: must be one folder name (letters, digits and . _ = , + -, "
                         "not starting with . and without '..' or '/'); runs are written to outputs/<task_name>/")
    return name


def device_count(devices: object) -> int:
    """``trainer.devices`` as a number of processes per node (an int, a list of device ids, or a count as a
    string); ``auto`` / ``-1`` cannot size an allocation and are refused with what to set."""
    if isinstance(devices, (list, tuple)) or OmegaConf.is_list(devices):
        return len(devices)  # type: ignore[arg-type]
    try:
        count = int(str(devices))
    except ValueError:
        count = -1
    if count < 1:
        raise ValueError(f"trainer.devices={devices!r}: the SLURM launcher needs a number of devices per node "
                         "(e.g. trainer.devices=8) to request tasks and GPUs per node")
    return count


# False while compose_config picks a folder nobody runs in (it then names the folder without creating it)
_CLAIM_RUN_DIRS: contextvars.ContextVar[bool] = contextvars.ContextVar("gageo_claim_run_dirs", default=True)


def new_dir(base: str) -> str:
    """Create and return ``base``, or ``base_1``, ``base_2``, ... if it exists: runs started in the same second
    (same timestamp) each get a folder of their own. ``os.mkdir`` fails when the folder exists, so of two
    processes racing for a name exactly one gets it. The resolver is cached per config, and Hydra copies a
    sweep's cache into each job's config (as it does for ``${now:...}``), so one run or sweep claims one folder."""
    base = str(base)
    if not _CLAIM_RUN_DIRS.get():
        return base
    Path(base).parent.mkdir(parents=True, exist_ok=True)
    for n in range(100_000):
        candidate = base if n == 0 else f"{base}_{n}"
        try:
            os.mkdir(candidate)
        except FileExistsError:
            continue
        return candidate
    raise FileExistsError(f"{base}: no free run folder name left (_1 .. _99999 exist)")


def synthcity_dir(data_dir: str, version: object) -> str:
    """``DATA_DIR/synthcity`` for SynthCity dataset version 1 (the folder it always had), ``DATA_DIR/synthcity_vN``
    for version N >= 2 (``gageo.synthcity.settings.default_folder``)."""
    from gageo.synthcity.settings import default_folder  # lazy: composing a config needs no generator

    return f"{data_dir}/{default_folder(version)}"


def register_resolvers() -> None:
    """Register (idempotent) ``gageo_run_name`` (``run_name``), ``gageo_device_count`` (``device_count``),
    ``gageo_new_dir`` (``new_dir``) and ``gageo_synthcity_dir`` (``synthcity_dir``)."""
    if not OmegaConf.has_resolver("gageo_run_name"):
        OmegaConf.register_new_resolver("gageo_run_name", run_name)
    if not OmegaConf.has_resolver("gageo_device_count"):
        OmegaConf.register_new_resolver("gageo_device_count", device_count)
    if not OmegaConf.has_resolver("gageo_new_dir"):
        OmegaConf.register_new_resolver("gageo_new_dir", new_dir, use_cache=True)
    if not OmegaConf.has_resolver("gageo_synthcity_dir"):
        OmegaConf.register_new_resolver("gageo_synthcity_dir", synthcity_dir)


def compose_config(config_name: str = "train", overrides: Sequence[str] = (),
                   output_dir: str | Path | None = None, conf_dir: str | Path = CONF_DIR) -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` with ``overrides``; set HydraConfig; optional run folder."""
    register_resolvers()
    overrides = list(overrides)
    if output_dir is not None:
        overrides.append(f"hydra.run.dir={Path(output_dir).as_posix()}")
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(Path(conf_dir).resolve()), version_base="1.3"):
        cfg = compose(config_name=config_name, overrides=overrides, return_hydra_config=True)
    # composing names the run and sweep folders but creates neither (no job runs in them): read here with
    # claiming off, they stay in the config's resolver cache, so later reads do not create them either
    token = _CLAIM_RUN_DIRS.set(False)
    try:
        str(cfg.hydra.sweep.dir)
        run_dir = str(Path(output_dir).resolve()) if output_dir is not None else str(cfg.hydra.run.dir)
    finally:
        _CLAIM_RUN_DIRS.reset(token)
    with open_dict(cfg):
        cfg.hydra.runtime.output_dir = run_dir
        cfg.hydra.job.num = 0
        cfg.hydra.job.id = "0"
    HydraConfig.instance().set_config(cfg)
    return cfg


def config_groups(conf_dir: str | Path = CONF_DIR) -> dict[str, list[str]]:
    """Every config group under ``conf_dir`` (nested groups as ``a/b``) and its option names."""
    conf_dir = Path(conf_dir)
    groups: dict[str, list[str]] = {}
    for path in sorted(conf_dir.rglob("*.yaml")):
        rel = path.relative_to(conf_dir)
        if len(rel.parts) == 1:
            continue  # primary configs
        groups.setdefault(rel.parent.as_posix(), []).append(rel.stem)
    return groups


# ---------------------------------------------------------------------- configs written by earlier versions
_GROUNDING_TERMS = ("loss_bbox", "loss_giou", "loss_class", "loss_mask_bce", "loss_mask_dice")
_OLD_CRITERION_SWITCHES = ("use_deep_supervision", "use_contrastive_loss", "use_rot_pos_supervision",
                           "use_heatmap_loss", "supervision_layers")


def upgrade_net_settings(settings: dict) -> dict:
    """A checkpoint's ``model.net`` node as an earlier gageo stored it, in a form that loads today:
    ``deep_supervision=False`` is ``supervision_layers=[]``. The earlier flat node (``_target_:
    gageo.models.build_gageo`` + flat settings) stays flat: the factory still builds it, with the same
    names; today's node (``_target_: gageo.models.GAGeo``, its parts and ``settings``) is left as it is.
    (A folder's ``gageo_config.json`` settings are upgraded by ``gageo.models.presets.upgrade_settings``.)"""
    settings = dict(settings)
    if "deep_supervision" in settings:
        if not settings.pop("deep_supervision"):
            settings["supervision_layers"] = []
    return settings


def upgrade_model_config(model: dict) -> dict:
    """A ``model`` node embedded in a checkpoint by an earlier gageo in today's form: the criterion's
    switches and ``weight_*`` become its list of terms and weight per term (the same objective) and the
    supervision weights are tied to the layers they were given for. A node in today's form is returned
    unchanged."""
    model = dict(model)
    if isinstance(model.get("net"), dict):
        model["net"] = upgrade_net_settings(model["net"])
    criterion = dict(model.get("criterion") or {})
    if any(key in criterion for key in _OLD_CRITERION_SWITCHES) or any(k.startswith("weight_") for k in criterion):
        pose = criterion.pop("use_rot_pos_supervision", True)
        heatmap = criterion.pop("use_heatmap_loss", True)
        contrastive = criterion.pop("use_contrastive_loss", True)
        terms = list(_GROUNDING_TERMS) + (["loss_heatmap"] if pose and heatmap else []) + \
            (["loss_rotation"] if pose else []) + (["loss_contrastive"] if contrastive else [])
        weights = {f"loss_{k[len('weight_'):]}": criterion.pop(k) for k in list(criterion) if k.startswith("weight_")}
        layers = criterion.pop("supervision_layers", None)
        criterion.pop("use_deep_supervision", None)
        supervision = criterion.get("supervision_weights")
        if layers and isinstance(supervision, (list, tuple)) and len(layers) == len(supervision):
            criterion["supervision_weights"] = {int(layer): float(w) for layer, w in zip(layers, supervision)}
        criterion.update(terms=terms, weights=weights)
        model["criterion"] = criterion
    return model


_OLD_STYLES = {"eval": "official_test", "crossview": "official_train"}


def upgrade_data_config(data: dict) -> dict:
    """A ``data`` node embedded by an earlier gageo in today's form: the loader styles ``eval`` /
    ``crossview`` are ``official_test`` / ``official_train``."""
    data = dict(data)
    for key in ("style", "train_style", "val_style"):
        if data.get(key) in _OLD_STYLES:
            data[key] = _OLD_STYLES[data[key]]
    return data
