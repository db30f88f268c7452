"""Train GAGeo: ``python src/train.py [group=option ...] [key=value ...]`` (see conf/train.yaml).

With no arguments it runs the main laptop job: tiny GAGeo on SynthCity (generated on first use),
validation every epoch, test on the seen and unseen splits beside the mean-box baseline, tables in the
run folder. ``python src/train.py +experiment=ablation_loss -m`` runs a sweep. Returns
``cfg.optimized_metric`` for sweepers.
"""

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


if __name__ == "__main__":
    main()
