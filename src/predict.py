"""Predict on your own pairs: ``python src/predict.py ckpt_path=CKPT query=Q reference=R prompt.point=[x,y]``.

Also ``prompt.box=[x,y,w,h]`` / ``prompt.mask=PNG``, or ``pairs=list.json|csv`` for many pairs (see
``conf/predict.yaml``). Writes JSON / JSONL results, overlays and mask PNGs into the run folder; bad input
(missing image, prompt outside the query, checkpoint that does not fit) ends with a one-line error.
"""

from __future__ import annotations

import sys

import hydra
from omegaconf import DictConfig

from gageo.inference.cli import run_predict
from gageo.inference.errors import PredictError
from gageo.utils.config import register_resolvers

register_resolvers()  # before Hydra resolves the run folder (conf/hydra/default.yaml)


@hydra.main(version_base="1.3", config_path="../conf", config_name="predict")
def main(cfg: DictConfig) -> None:
    try:
        run_predict(cfg)
    except PredictError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
