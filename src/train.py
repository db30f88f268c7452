"""Train GAGeo: ``python src/train.py [group=option ...] [key=value ...]`` (see conf/train.yaml).

With no arguments it runs the main laptop job: tiny GAGeo on SynthCity (generated on first use),
validation every epoch, test on the seen and unseen splits beside the mean-box baseline, tables in the
run folder. ``python src/train.py +experiment=ablation_loss -m`` runs a sweep. Installed, the same is
``gageo-train`` (``gageo.cli.train``).
"""

from __future__ import annotations

from gageo.cli.train import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
