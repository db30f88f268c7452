"""Smoke check of the camera read-out options: a few optimizer steps of the tiny network per
``camera_readout`` option on a tiny SynthCity set, printing each option's own position term on a fixed
validation batch before and after, and its mean over the first and last training steps (Markdown).

    python scripts/camera_readout_smoke.py [--steps 40] [--root ...] [--alone] [--overfit] [overrides ...]

``--alone`` trains on the option's position term only (``model.criterion.terms=[<term>]``): whether the
term can be lowered by its own gradient, without the grounding terms pulling the shared backbone.
``--overfit`` trains on the fixed batch itself (the classic wiring check: a term connected to what it
trains falls on the batch it is fitted to).

Not a result: 40 steps show that a term is wired to what it trains (it falls), nothing about which
option localises the camera best (that needs the full budget and several seeds; issue 34, item 4).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "tests"))

READOUTS = ("heatmap_focal", "soft_argmax_l1", "soft_argmax_smooth_l1", "spatial_ce", "geometric")


def smoke(readout: str, root: Path, steps: int, overrides: Sequence[str], alone: bool = False,
          overfit: bool = False) -> dict[str, float]:
    """{"term", "fixed_before", "fixed_after", "train_first", "train_last"} of one read-out option."""
    import torch

    from gageo.config import compose_config
    from gageo.engine.loading import build_lit_module
    from gageo.engine.run import build_datamodule
    from gageo.engine.schedule import build_adamw
    from helpers.tiny import tiny_overrides

    cfg = compose_config("train", [*tiny_overrides(root, batch_size=8), f"camera_readout={readout}",
                                   "data.num_workers=0", *overrides])
    term = str(cfg.camera_readout.position_term)
    if alone:
        cfg.model.criterion.terms = [term]
    torch.manual_seed(0)
    lit = build_lit_module(cfg.model)
    dm = build_datamodule(cfg)
    dm.setup("fit")
    fixed = next(iter(dm.val_dataloader()[0]))
    net, criterion = lit.net, lit.criterion
    optimizer = build_adamw(net, dict(cfg.model.optimizer))

    def fixed_term() -> float:
        net.eval()
        with torch.no_grad():
            value = float(criterion(net(lit.net_inputs(fixed, "point")), fixed)[term])
        net.train()
        return value

    before, seen = fixed_term(), []
    while len(seen) < steps:
        for batch in ([fixed] * steps if overfit else dm.train_dataloader()):
            losses = criterion(net(lit.net_inputs(batch, "point")), batch)
            optimizer.zero_grad()
            losses["loss"].backward()
            optimizer.step()
            seen.append(float(losses[term].detach()))
            if len(seen) == steps:
                break
    window = max(1, steps // 5)
    return {"term": term, "fixed_before": before, "fixed_after": fixed_term(),
            "train_first": sum(seen[:window]) / window, "train_last": sum(seen[-window:]) / window}


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--root", type=Path, default=Path("/tmp/synthcity_tiny"))
    parser.add_argument("--readouts", nargs="*", default=list(READOUTS))
    parser.add_argument("--alone", action="store_true", help="train on the position term only")
    parser.add_argument("--overfit", action="store_true", help="train on the fixed validation batch itself")
    args, overrides = parser.parse_known_args(argv)
    import torch

    from helpers.tiny import tiny_dataset

    torch.set_num_threads(1)
    root = tiny_dataset(args.root)
    window = max(1, args.steps // 5)
    print(f"| read-out | term | fixed val batch: before | after | train, first {window} steps | last {window} |")
    print("|---|---|---:|---:|---:|---:|")
    for readout in args.readouts:
        r = smoke(readout, root, args.steps, overrides, alone=args.alone, overfit=args.overfit)
        print(f"| {readout} | `{r['term']}` | {r['fixed_before']:.4f} | {r['fixed_after']:.4f} | "
              f"{r['train_first']:.4f} | {r['train_last']:.4f} |", flush=True)


if __name__ == "__main__":
    main()
