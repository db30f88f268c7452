"""Compose the project's Hydra configs from Python (tests, notebooks) exactly as the entry points do.

``compose_config("train", ["backbone=vggt"], output_dir=tmp)`` returns the composed config with the
``hydra`` node, registers it as the current HydraConfig (so ``${hydra:...}`` interpolations resolve) and
points the run folder at ``output_dir``. ``config_groups()`` lists every group and its options.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, open_dict

CONF_DIR = Path(__file__).resolve().parents[3] / "conf"


def compose_config(config_name: str = "train", overrides: Sequence[str] = (),
                   output_dir: str | Path | None = None, conf_dir: str | Path = CONF_DIR) -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` with ``overrides``; set HydraConfig; optional run folder."""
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
