"""Command line: convert an official GAGeo checkpoint into gageo's own checkpoint format.

``python -m gageo.models.convert SRC DST [--allow-pickle] [--overwrite] [--no-check]
[--num-object-tokens QB] [--num-position-tokens QH]``

SRC is the official file (``mp_rank_00_model_states.pt``, ``pytorch_model.bin``, ``model.safetensors``) or a
directory searched in the official order; DST is a directory that receives ``model.safetensors`` (the
canonical fp32 state dict without the ``backbone.masked_blocks.*`` aliases) and ``gageo_config.json`` (model
settings read off the weights, plus what the conversion did). The split of the task tokens into object
and position tokens, which no weight shape tells, comes from ``--num-object-tokens`` /
``--num-position-tokens`` (one is enough: the weights give the total), else from the official run's
``config.yaml`` beside SRC. Unless ``--no-check`` is given, the weights
are first checked strictly against a GAGeo network built on the meta device (no memory, no compute).
The work is done by :func:`gageo.weights.convert_gageo_checkpoint`.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from torch import nn

from gageo.weights import WeightsError, convert_gageo_checkpoint


def build_network_for_settings(settings: dict[str, Any]) -> nn.Module:
    """A meta-device GAGeo network (no memory, no compute) built from converted ``settings``."""
    import torch

    from gageo.models.build import build_gageo
    from gageo.models.presets import upgrade_settings

    with torch.device("meta"):
        return build_gageo(**upgrade_settings(settings["gageo_kwargs"]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m gageo.models.convert", description=__doc__.split("\n")[0])
    parser.add_argument("src", help="official GAGeo checkpoint file or directory")
    parser.add_argument("dst", help="output directory (model.safetensors + gageo_config.json)")
    parser.add_argument("--allow-pickle", action="store_true",
                        help="unpickle the file fully if weights_only loading refuses it (trusted files only)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing conversion in DST")
    parser.add_argument("--no-check", action="store_true",
                        help="skip the strict check against a meta-device GAGeo network")
    parser.add_argument("--num-object-tokens", type=int, default=None, metavar="QB",
                        help="object (box / mask) task tokens of the checkpoint's run (official "
                             "num_bbox_mask_queries); default: from the run's config.yaml beside SRC")
    parser.add_argument("--num-position-tokens", type=int, default=None, metavar="QH",
                        help="position (heatmap) task tokens of the checkpoint's run (official "
                             "num_heatmap_queries); default: from the run's config.yaml beside SRC")
    args = parser.parse_args(argv)
    try:
        settings = convert_gageo_checkpoint(
            args.src, args.dst, allow_pickle=args.allow_pickle, overwrite=args.overwrite,
            model_factory=None if args.no_check else build_network_for_settings,
            num_object_tokens=args.num_object_tokens, num_position_tokens=args.num_position_tokens,
        )
    except WeightsError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(json.dumps({k: v for k, v in settings.items() if k != "conversion_notes"}, indent=1, default=str))
    for note in settings["conversion_notes"]:
        print(f"note: {note}")
    print(f"wrote {args.dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
