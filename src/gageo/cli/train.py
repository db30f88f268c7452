"""``gageo-train`` / ``python src/train.py``: Hydra around ``gageo.engine.run.train`` (see ``conf/train.yaml``);
returns ``cfg.optimized_metric`` for sweepers."""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from gageo.engine.run import metric_value, train
from gageo.utils.config import register_resolvers

register_resolvers()  # before Hydra resolves the run folder (conf/hydra/default.yaml)


@hydra.main(version_base="1.3", config_path="../conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    metrics = train(cfg)
    return metric_value(metrics, cfg.get("optimized_metric"))
