"""Compose the project's Hydra configs from Python (tests, notebooks) exactly as the entry points do.

``compose_config("train", ["backbone=vggt"], output_dir=tmp)`` returns the composed config with the
``hydra`` node, registers it as the current HydraConfig (so ``${hydra:...}`` interpolations resolve) and
points the run folder at ``output_dir``. ``config_groups()`` lists every group and its options.
``register_resolvers()`` adds the project's OmegaConf resolvers (``${gageo_preset:NAME,SIZE,BACKBONE}``: a
value of ``gageo.models.presets``; ``${gageo_run_name:NAME}``: a checked run-folder name; ``${gageo_device_count:DEVICES}``: processes per node); the entry points,
importing ``gageo.engine.run`` and ``compose_config`` call it.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf, open_dict

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"  # inside the package: found from any install


def _preset(name: str, size: str, backbone: str = "pi3"):
    from gageo.models.presets import preset_value

    value = preset_value(str(name), str(size), str(backbone))
    # a container, so that in-place OmegaConf.resolve (and `--cfg job --resolve`) accepts a list
    return OmegaConf.create(value) if isinstance(value, (list, dict)) else value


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


def register_resolvers() -> None:
    """Register (idempotent) ``gageo_preset`` (``${gageo_preset:supervision_layers,${.size},${.backbone}}``
    is the preset's value for that size and backbone variant) and ``gageo_run_name`` (``run_name``)."""
    if not OmegaConf.has_resolver("gageo_preset"):
        OmegaConf.register_new_resolver("gageo_preset", _preset)
    if not OmegaConf.has_resolver("gageo_run_name"):
        OmegaConf.register_new_resolver("gageo_run_name", run_name)
    if not OmegaConf.has_resolver("gageo_device_count"):
        OmegaConf.register_new_resolver("gageo_device_count", device_count)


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
    with open_dict(cfg):
        cfg.hydra.runtime.output_dir = str(Path(output_dir).resolve()) if output_dir is not None else cfg.hydra.run.dir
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
