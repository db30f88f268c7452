"""``gageo-eval`` / ``python src/eval.py ckpt_path=...``: Hydra around ``gageo.engine.run.evaluate``."""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from gageo.engine.run import evaluate
from gageo.utils.config import register_resolvers

register_resolvers()  # before Hydra resolves the run folder (conf/hydra/default.yaml)


@hydra.main(version_base="1.3", config_path="../conf", config_name="eval")
def main(cfg: DictConfig) -> dict[str, float]:
    return evaluate(cfg)
