"""How far the MoCo key encoder moves in N momentum (EMA) steps under bf16 weights, both ways.

The DeepSpeed recipe (``trainer=deepspeed``) holds every parameter in bf16, the key encoder included, and the
official EMA ``k = m*k + (1-m)*q`` at m = 0.999 then rounds back to ``k`` for most weights. This script runs
``ContrastiveHead._momentum_update`` of the real head ``steps`` times with a fixed query encoder (as in a
validation epoch; ``q - k`` differences of ``--spread`` standard deviations of each weight tensor) for:

* ``fp32 reference``: float32 weights (``official`` and ``fp32_master`` are bit-identical there);
* ``official (bf16)``: bf16 weights, the official arithmetic;
* ``fp32_master (bf16)``: bf16 weights, the EMA on the float32 master, rounded into the bf16 key encoder.

Figures: the relative change ``|k_N - k_0| / |k_0|``, that change as a share of the reference's, the
distance to the reference rounded to bf16 (the closest a bf16 key encoder can be to it) over the
reference's movement, and the share of weights that changed at all; last, fp32_master against the float32
EMA towards the bf16-rounded query encoder (what it computes, so the difference is 0).
It prints the roofline header (``roofline.py``: CPU, flags, torch, matmul peak) first. No timing is measured. ``docs/moco_ema.md`` quotes its output.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from roofline import cpu_model, print_header  # noqa: E402, F401  (cpu_model: the former helper's name)

from gageo.models.heads.contrastive import ContrastiveHead  # noqa: E402


def flat_k(head: ContrastiveHead) -> torch.Tensor:
    return torch.cat([p.detach().float().reshape(-1) for p in head.encoder_k.parameters()])


def make_head(mode: str, in_dim: int, proj_dim: int, spread: float, seed: int) -> ContrastiveHead:
    """A head whose query encoder differs from its key encoder by ``spread`` std of each tensor."""
    torch.manual_seed(seed)
    head = ContrastiveHead(in_dim, proj_dim, queue_size=8, momentum=0.999, key_encoder_ema=mode)
    with torch.no_grad():
        for p_q in head.encoder_q.parameters():
            p_q.add_(spread * p_q.std() * torch.randn_like(p_q))
    return head


def run(mode: str, dtype: torch.dtype, steps: int, **kw) -> tuple[torch.Tensor, torch.Tensor]:
    head = make_head(mode, **kw).to(dtype)
    k0 = flat_k(head)
    for _ in range(steps):
        head._momentum_update()
    return k0, flat_k(head)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--in-dim", type=int, default=512)
    parser.add_argument("--proj-dim", type=int, default=256)
    parser.add_argument("--spread", type=float, default=0.05, help="q - k in std of each weight tensor")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    kw = {"in_dim": args.in_dim, "proj_dim": args.proj_dim, "spread": args.spread, "seed": args.seed}
    print_header(torch.get_num_threads())
    ref0, ref = run("official", torch.float32, args.steps, **kw)
    ref_move = (ref - ref0).norm()
    print(f"key encoder: {ref0.numel()} weights, m = 0.999, {args.steps} EMA steps, fixed q, "
          f"|q - k| = {args.spread} std per tensor")
    ref_bf16 = ref.bfloat16().float()  # the closest a bf16 key encoder can be to the reference
    rows = [("fp32 reference", ref0, ref), ("reference in bf16", ref0.bfloat16().float(), ref_bf16)]
    for name, mode in (("official (bf16)", "official"), ("fp32_master (bf16)", "fp32_master")):
        rows.append((name, *run(mode, torch.bfloat16, args.steps, **kw)))
    print(f"{'case':<20} {'|kN-k0|/|k0|':>13} {'of reference':>13} {'|kN-bf16(ref)|':>15} {'weights changed':>16}")
    for name, k0, kn in rows:
        move = (kn - k0).norm()
        print(f"{name:<20} {float(move / k0.norm()):>13.3e} {float(move / ref_move):>13.1%} "
              f"{float((kn - ref_bf16).norm() / ref_move):>15.1%} {float((kn != k0).float().mean()):>16.1%}")
    print("of reference: |kN - k0| / |ref - ref0|; |kN-bf16(ref)|: distance to the reference rounded to bf16, "
          "over |ref - ref0|")
    # what is left of fp32_master's distance is encoder_q's own bf16 rounding (q is bf16 under DeepSpeed):
    # the float32 EMA towards the bf16-rounded q, rounded to bf16 at the end, is fp32_master bit for bit
    head = make_head("official", **kw)
    with torch.no_grad():
        for p_q in head.encoder_q.parameters():
            p_q.copy_(p_q.bfloat16().float())
    for _ in range(args.steps):
        head._momentum_update()
    diff = (flat_k(head).bfloat16().float() - rows[-1][2]).abs().max()
    print(f"fp32_master against the float32 EMA towards the bf16 q, rounded to bf16: max |difference| = {float(diff):.3g}")

if __name__ == "__main__":
    main()
