"""Print what the camera outputs need on a data set: the errors of the trivial and the partly informed
predictors (``gageo.metrics.pose_bounds``) per evaluation loader, as a Markdown table.

    python scripts/pose_bounds.py [--stage val|test] [train-config overrides ...]
    python scripts/pose_bounds.py --stage test data.root=data/synthcity

The overrides are those of ``src/train.py`` (the data is read exactly as the run reads it: its loader
styles, crops and image size). Reads ground truth only; no network is built.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

COLUMNS = (
    ("rot_identity", "RotErr° identity"), ("rot_best_constant", "best one rotation"),
    ("rot_given_heading", "given the heading"), ("pos_tile_centre", "PosErr px tile centre"),
    ("pos_given_target", "given the target"), ("pos_given_target_heading", "given target + heading"),
    ("offset_px", "target→camera px"),
)


def loader_bounds(overrides: Sequence[str], stage: str = "val") -> dict[str, dict[str, float]]:
    """``{loader name: pose_bounds(...)}`` over every batch of the ``stage`` loaders of the composed run."""
    import numpy as np
    import torch

    from gageo.config import compose_config
    from gageo.engine.run import build_datamodule
    from gageo.metrics.pose_bounds import pose_bounds

    cfg = compose_config("train", ["print_config=false", *overrides])
    dm = build_datamodule(cfg)
    dm.setup("fit" if stage == "val" else "test")
    names, loaders = ((dm.val_loader_names, dm.val_dataloader()) if stage == "val"
                      else (dm.test_loader_names, dm.test_dataloader()))
    out = {}
    for name, loader in zip(names, loaders, strict=True):
        cam, box, rot = [], [], []
        for batch in loader:
            keep = torch.ones(batch["target_box"].shape[0], dtype=torch.bool)
            for flag in ("has_pose", "has_rotation"):  # samples with both ground truths
                if flag in batch:
                    keep &= torch.as_tensor(batch[flag]).bool().reshape(-1)
            cam.append(batch["camera_position"][keep].float())
            box.append(batch["target_box"][keep].float())
            rot.append(batch["rotation"][keep].float())
        if sum(len(c) for c in cam):
            out[name] = pose_bounds(np.concatenate(cam), np.concatenate(box), np.concatenate(rot), dm.image_size)
    return out


def markdown(bounds: dict[str, dict[str, float]]) -> str:
    head = "| loader | n | " + " | ".join(label for _, label in COLUMNS) + " |"
    rule = "|---|---:|" + "---:|" * len(COLUMNS)
    rows = [f"| {name} | {int(v['count'])} | " + " | ".join(f"{v[k]:.1f}" for k, _ in COLUMNS) + " |"
            for name, v in bounds.items()]
    return "\n".join([head, rule, *rows])


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stage", choices=("val", "test"), default="val")
    args, overrides = parser.parse_known_args(argv)
    print(markdown(loader_bounds(overrides, args.stage)))


if __name__ == "__main__":
    main()
