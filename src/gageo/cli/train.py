"""``gageo-train`` / ``python src/train.py``: Hydra around ``gageo.engine.run.train`` (see ``conf/train.yaml``);
returns ``cfg.optimized_metric`` for sweepers."""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from gageo.cli import command_line
from gageo.config import register_resolvers

# explicit, before Hydra resolves the run folder (conf/hydra/default.yaml); a launcher's worker (submitit)
# imports this module to unpickle the task function below, so they are registered there too
register_resolvers()


def train_task(cfg: DictConfig) -> float | None:
    """The Hydra task: train, then the value the sweeper optimises. A module-level function (not the
    decorated ``main``), so that launchers pickle it by reference to this module."""
    # the engine (torch, Lightning) is imported when a job runs, so --help and --cfg answer at once
    from gageo.engine.run import metric_value, train

    metrics = train(cfg)
    return metric_value(metrics, cfg.get("optimized_metric"))


main = command_line("gageo-train")(hydra.main(version_base="1.3", config_path="../conf", config_name="train")(train_task))
