"""Estimate per-rank GPU memory of a training run from its composed config (no GPU needed).

    python scripts/estimate_memory.py                          # the paper run: +experiment=paper trainer=deepspeed
    python scripts/estimate_memory.py +experiment=paper        # the same recipe under DDP bf16-mixed
    python scripts/estimate_memory.py size=small data.image_size=224 --measure-size 224

Arguments are Hydra overrides of the ``train`` config (given any, they replace the default pair). The parameter
counts come from the network built on the meta device; the activations are measured on the CPU on
reduced-depth builds at full width (``gageo.engine.memory_estimate`` explains the model) at
``--measure-size`` (default: the run's image size; at 518 px and width 1024 this takes a few minutes and a
few GB of RAM), in fp32, times the bf16 / fp32 ratio measured at ``--ratio-size`` (default 112). Prints a
markdown table: one column without activation checkpointing and one per ``--checkpointing`` form.
"""

from __future__ import annotations

import argparse
import json
import time

import hydra
import torch
from omegaconf import OmegaConf

from gageo.config import compose_config
from gageo.engine.memory_estimate import (
    GiB,
    activation_profile,
    estimate_rank_memory,
    parameter_counts,
)
from gageo.models.checkpointing import checkpoint_plan


def run_layout(cfg) -> tuple[str, int, bool]:
    """(``ddp`` | ``deepspeed``, ranks, mixed precision) of a composed run config."""
    strategy = cfg.trainer.get("strategy")
    target = str(strategy.get("_target_", "")) if OmegaConf.is_dict(strategy) else str(strategy)
    devices = cfg.trainer.get("devices", 1)
    ranks = int(devices) if str(devices).isdigit() else 1
    mixed = "bf16" in str(cfg.trainer.get("precision", "32"))
    return ("deepspeed" if "DeepSpeed" in target else "ddp"), max(1, ranks), mixed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("overrides", nargs="*", default=["+experiment=paper", "trainer=deepspeed"])
    parser.add_argument("--measure-size", type=int, default=None, help="image size of the activation measurement")
    parser.add_argument("--ratio-size", type=int, default=112, help="image size of the bf16 / fp32 ratio")
    parser.add_argument("--checkpointing", nargs="*", default=["true", '{"every": 2}'],
                        help="activation_checkpointing forms to estimate beside none (JSON)")
    parser.add_argument("--json", default=None, help="also write the numbers here")
    args = parser.parse_args()
    t0 = time.perf_counter()
    cfg = compose_config("train", args.overrides)
    settings = OmegaConf.to_container(cfg.model.net.settings, resolve=True)
    with torch.device("meta"):
        net = hydra.utils.instantiate(cfg.model.net, _convert_="partial")
    counts = parameter_counts(net)
    pairs = net.backbone.num_pair_layers
    strategy, ranks, mixed = run_layout(cfg)
    batch = int(cfg.data.batch_size)
    criterion = hydra.utils.instantiate(cfg.model.criterion, _convert_="partial")
    size = args.measure_size or int(settings["image_size"])
    profiles = {ck: activation_profile(settings, criterion, checkpointing=ck, image_size=size) for ck in (False, True)}
    ratio = 1.0
    if mixed:  # the bf16 run keeps bf16 (DeepSpeed) or mixed (autocast) tensors: measured on a small build
        precision = "bf16-weights" if strategy == "deepspeed" else "bf16-autocast"
        low = activation_profile(settings, criterion, precision=precision, image_size=args.ratio_size)
        high = activation_profile(settings, criterion, image_size=args.ratio_size)
        ratio = low.rest / high.rest
    if size != int(settings["image_size"]):  # activations of the blocks and heads grow with the pixels
        ratio *= (int(settings["image_size"]) / size) ** 2
    profiles = {ck: type(p)(**{k: v * ratio for k, v in vars(p).items()}) for ck, p in profiles.items()}
    columns = {"none": False}
    columns.update({form: json.loads(form) for form in args.checkpointing})
    shape = dict(strategy=strategy, ranks=ranks, batch=batch, pairs=pairs,
                 supervised=len(settings["supervision_layers"]), encoder_blocks=int(settings["encoder_depth"]),
                 mixed_precision=mixed)
    results = {}
    for name, form in columns.items():
        plan = checkpoint_plan(form, pairs)
        results[name] = estimate_rank_memory(counts, profiles, checkpointed_pairs=len(plan.pairs),
                                             checkpoint_encoder=plan.encoder and not settings["freeze_encoder"],
                                             **shape)
    print(f"config: {' '.join(args.overrides)}; {settings['size']} {settings['backbone']} at {settings['image_size']} px, "
          f"batch {batch} per rank, {strategy} over {ranks} ranks, {'bf16' if mixed else 'fp32'}")
    print(f"parameters: {counts['trainable'] / 1e6:.1f} M trainable, {counts['frozen'] / 1e6:.1f} M frozen, "
          f"{counts['buffers'] / 1e6:.1f} M buffer elements; activations measured at {size} px "
          f"(bf16 / fp32 ratio {ratio:.3f}) in "
          f"{time.perf_counter() - t0:.0f} s")
    header = ["GiB per rank", *(f"checkpointing {n}" for n in columns)]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for part in ("weights", "gradients", "optimizer", "activations", "recompute", "workspace", "total"):
        print(f"| {part} | " + " | ".join(f"{results[n][part] / GiB:.1f}" for n in columns) + " |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"overrides": args.overrides, "counts": counts, "ratio": ratio, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
