"""``gageo-eval`` / ``python src/eval.py ckpt_path=...``: Hydra around ``gageo.engine.run.evaluate``."""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from gageo.cli import command_line
from gageo.config import register_resolvers

# explicit, before Hydra resolves the run folder (conf/hydra/default.yaml); a launcher's worker (submitit)
# imports this module to unpickle the task function below, so they are registered there too
register_resolvers()


def eval_task(cfg: DictConfig) -> dict[str, float]:
    """The Hydra task (module level, so that launchers pickle it by reference to this module)."""
    # the engine (torch, Lightning) is imported when a job runs, so --help and --cfg answer at once
    from gageo.engine.run import evaluate

    return evaluate(cfg)


main = command_line("gageo-eval")(hydra.main(version_base="1.3", config_path="../conf", config_name="eval")(eval_task))
