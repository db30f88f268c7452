"""Evaluate a trained checkpoint: ``python src/eval.py ckpt_path=<run>/checkpoints/last.ckpt``.

Rebuilds the model from the config embedded in the checkpoint, evaluates each split x setup x prompt
type beside the mean-box baseline, prints the table and writes it (Markdown / CSV / JSON) into the run
folder. ``+experiment=zeroshot_g2d`` evaluates SynthCity's ground->drone triplets.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from gageo.engine.run import evaluate
from gageo.utils.config import register_resolvers

register_resolvers()  # before Hydra resolves the run folder (conf/hydra/default.yaml)


@hydra.main(version_base="1.3", config_path="../conf", config_name="eval")
def main(cfg: DictConfig) -> dict[str, float]:
    return evaluate(cfg)


if __name__ == "__main__":
    main()
