"""Smoke check of the camera read-out options: a few optimizer steps of the tiny network per
``camera_readout`` option on a tiny SynthCity set, printing each option's own position term on a fixed
validation batch before and after, and its mean over the first and last training steps (Markdown).

    python scripts/camera_readout_smoke.py [--steps 40] [--root ...] [--alone] [--overfit] [--clip]
        [--warmup-steps N] [--seeds 0 1 2] [--trace] [overrides ...]

``--alone`` trains on the option's position term only (``model.criterion.terms=[<term>]``): whether the
term can be lowered by its own gradient, without the grounding terms pulling the shared backbone.
``--overfit`` trains on the fixed batch itself (the classic wiring check: a term connected to what it
trains falls on the batch it is fitted to). ``--clip`` clips the gradient norm as the Lightning trainer does
(``trainer.gradient_clip_val`` / ``gradient_clip_algorithm`` of the composed config, 1.0 / norm at laptop
scale), ``--warmup-steps N`` ramps every LR linearly over the first N steps (the trainer's warm-up is 0.5
epoch, 100 steps, at laptop scale). ``--seeds`` repeats each option per seed (the network's initial
weights), ``--trace`` prints every step of the final outputs' heatmap: the position term, the range (max -
min) of the P x P logits, the largest softmax mass of one upsampled pixel (``peak``) and the gradient norm
before clipping. The summary table adds the fixed batch's logit range and peak before and after, and the largest logit
range of the training steps.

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


def heatmap_stats(outputs: dict) -> tuple[float, float]:
    """(mean over the batch of the P x P logit map's max - min, mean largest softmax mass of one pixel of
    the upsampled map) of the final outputs."""
    logits = outputs["heatmap_logits"].detach().flatten(1)
    peak = outputs["heatmap"].detach().flatten(1).max(dim=1).values
    return float((logits.max(1).values - logits.min(1).values).mean()), float(peak.mean())


def smoke(readout: str, root: Path, steps: int, overrides: Sequence[str], alone: bool = False,
          overfit: bool = False, clip: bool = False, warmup_steps: int = 0, seed: int = 0) -> dict:
    """{"term", "fixed_before", "fixed_after", "train_first", "train_last", "range_before", "range_after",
    "peak_before", "peak_after", "trace"} of one read-out option; ``trace`` holds (term, logit range, peak,
    gradient norm) of every training step."""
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
    torch.manual_seed(seed)
    lit = build_lit_module(cfg.model)
    dm = build_datamodule(cfg)
    dm.setup("fit")
    fixed = next(iter(dm.val_dataloader()[0]))
    net, criterion = lit.net, lit.criterion
    optimizer = build_adamw(net, dict(cfg.model.optimizer))
    peak_lrs = [group["lr"] for group in optimizer.param_groups]
    clip_value = float(cfg.trainer.gradient_clip_val or 0.0) if clip else 0.0
    clip_norm = str(cfg.trainer.get("gradient_clip_algorithm", "norm")) == "norm"

    def fixed_eval() -> tuple[float, float, float]:
        net.eval()
        with torch.no_grad():
            outputs = net(lit.net_inputs(fixed, "point"))
            value = float(criterion(outputs, fixed)[term])
        net.train()
        return (value, *heatmap_stats(outputs))

    (before, range_before, peak_before), seen, trace = fixed_eval(), [], []
    while len(seen) < steps:
        for batch in ([fixed] * steps if overfit else dm.train_dataloader()):
            if warmup_steps:  # as WarmupCosine over the first steps: step k runs at k / warmup_steps
                for group, lr in zip(optimizer.param_groups, peak_lrs):
                    group["lr"] = lr * min(1.0, len(seen) / warmup_steps)
            outputs = net(lit.net_inputs(batch, "point"))
            losses = criterion(outputs, batch)
            optimizer.zero_grad()
            losses["loss"].backward()
            params = [p for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
            grad_norm = float(torch.nn.utils.get_total_norm([p.grad for p in params]))
            if clip_value and clip_norm:
                torch.nn.utils.clip_grad_norm_(params, clip_value)
            elif clip_value:
                torch.nn.utils.clip_grad_value_(params, clip_value)
            optimizer.step()
            seen.append(float(losses[term].detach()))
            trace.append((seen[-1], *heatmap_stats(outputs), grad_norm))
            if len(seen) == steps:
                break
    window = max(1, steps // 5)
    after, range_after, peak_after = fixed_eval()
    return {"term": term, "fixed_before": before, "fixed_after": after,
            "train_first": sum(seen[:window]) / window, "train_last": sum(seen[-window:]) / window,
            "range_before": range_before, "range_after": range_after, "peak_before": peak_before,
            "peak_after": peak_after, "trace": trace}


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--root", type=Path, default=Path("/tmp/synthcity_tiny"))
    parser.add_argument("--readouts", nargs="*", default=list(READOUTS))
    parser.add_argument("--alone", action="store_true", help="train on the position term only")
    parser.add_argument("--overfit", action="store_true", help="train on the fixed validation batch itself")
    parser.add_argument("--clip", action="store_true", help="clip gradients as the trainer does")
    parser.add_argument("--warmup-steps", type=int, default=0, help="linear LR warm-up over this many steps")
    parser.add_argument("--seeds", type=int, nargs="*", default=[0], help="initial-weight seeds")
    parser.add_argument("--trace", action="store_true", help="print every step's heatmap statistics")
    argv = list(sys.argv[1:] if argv is None else argv)
    # Hydra overrides (key=value) may stand anywhere, also after a list option such as --seeds
    overrides = [a for a in argv if "=" in a and not a.startswith("-")]
    args = parser.parse_args([a for a in argv if a not in overrides])
    import torch

    from helpers.tiny import tiny_dataset

    torch.set_num_threads(1)
    root = tiny_dataset(args.root)
    window = max(1, args.steps // 5)
    header = (f"| read-out | seed | term | fixed val batch: before | after | train, first {window} steps | "
              f"last {window} | logit range: before | after | largest in training | peak: before | after |")
    rows = []
    for readout in args.readouts:
        for seed in args.seeds:
            r = smoke(readout, root, args.steps, overrides, alone=args.alone, overfit=args.overfit,
                      clip=args.clip, warmup_steps=args.warmup_steps, seed=seed)
            if args.trace:
                print(f"\n{readout}, seed {seed}: step | {r['term']} | logit range | peak | grad norm")
                for step, (value, span, peak, grad) in enumerate(r["trace"], 1):
                    print(f"{step:4d} | {value:.4f} | {span:8.2f} | {peak:.3f} | {grad:9.3f}")
            rows.append(f"| {readout} | {seed} | `{r['term']}` | {r['fixed_before']:.4f} | {r['fixed_after']:.4f} | "
                        f"{r['train_first']:.4f} | {r['train_last']:.4f} | {r['range_before']:.1f} | "
                        f"{r['range_after']:.1f} | {max(t[1] for t in r['trace']):.1f} | {r['peak_before']:.3f} | {r['peak_after']:.3f} |")
            print(rows[-1], flush=True)
    print("\n" + header + "\n" + "|---|---:|---|" + "---:|" * 9)
    print("\n".join(rows))


if __name__ == "__main__":
    main()
