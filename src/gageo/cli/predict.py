"""``gageo-predict`` / ``python src/predict.py ckpt_path=... query=... reference=... prompt.point=[x,y]``:
Hydra around ``gageo.inference.cli.run_predict``; bad input ends with a one-line error and status 2."""

from __future__ import annotations

import sys

import hydra
from omegaconf import DictConfig

from gageo.cli import command_line
from gageo.config import register_resolvers

register_resolvers()  # before Hydra resolves the run folder (conf/hydra/default.yaml)


@command_line("gageo-predict")
@hydra.main(version_base="1.3", config_path="../conf", config_name="predict")
def main(cfg: DictConfig) -> None:
    # the network code (torch, Lightning) is imported when a job runs, so --help and --cfg answer at once
    from gageo.inference.cli import run_predict
    from gageo.inference.errors import PredictError

    try:
        run_predict(cfg)
    except PredictError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
