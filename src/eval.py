"""Evaluate a trained checkpoint: ``python src/eval.py ckpt_path=<run>/checkpoints/last.ckpt`` (or the run
folder). Rebuilds the model from the config embedded in the checkpoint, evaluates each split x setup x
prompt type beside the mean-box baseline and writes the tables into the run folder;
``+experiment=zeroshot_g2d`` evaluates SynthCity's ground->drone triplets. Installed: ``gageo-eval``.
"""

from __future__ import annotations

from gageo.cli.eval import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
