"""Model forward benchmarks: latency, peak memory, FLOPs and achieved FLOP/s, side by side.

For each (size preset, resolution, prompt type) the GAGeo forward runs in inference mode, batch 1 by
default, fp32, in a fresh process (so peak RSS belongs to that case). FLOPs come from
``torch.utils.flop_counter.FlopCounterMode``; the achieved FLOP/s is compared with this machine's
measured fp32 matmul throughput (``bench_matmul``). Also measured: the cost of evaluating three prompt
types on the same pair with the encoder features reused vs three independent forwards, and the
scaling of forward time with resolution (tokens) and batch size. The official implementation's
figures on this machine (issue 10) are printed beside ours where they exist.

    python benchmarks/bench_model.py                 # tiny + large at 224 and 518, all prompts
    python benchmarks/bench_model.py --quick         # skip the large 518 cases
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_note, run_isolated, time_call, write_table  # noqa: E402

# Official GAGeo (release f6585cb) on this 2-core machine, fp32, 2 threads, batch 1 (issue 10).
OFFICIAL = {("large", 518, "point"): (56.0, 5.4 * 1024), ("large", 518, "mask"): (65.0, None)}


def _inputs(image_size: int, batch: int, prompt: str):
    import torch

    g = torch.Generator().manual_seed(0)
    s = image_size
    inputs = {
        "query_image": torch.rand(batch, 3, s, s, generator=g),
        "reference_image": torch.rand(batch, 3, s, s, generator=g),
        "prompt_type": prompt,
        "prompt_point": torch.full((batch, 2), s * 0.4),
        "prompt_box": torch.tensor([[s * 0.3, s * 0.3, s * 0.25, s * 0.2]]).repeat(batch, 1),
        "prompt_mask": torch.zeros(batch, 1, s, s),
    }
    inputs["prompt_mask"][:, :, s // 3 : s // 2, s // 3 : s // 2] = 1.0
    return inputs


def forward_case(size: str, image_size: int, prompt: str, batch: int = 1, repeats: int = 2,
                 count_flops: bool = True) -> dict:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from gageo.models import build_gageo

    torch.manual_seed(0)
    net = build_gageo(size=size, image_size=image_size).eval()
    inputs = _inputs(image_size, batch, prompt)
    with torch.inference_mode():
        timing = time_call(lambda: net(inputs), repeats=repeats, warmup=1)
        flops = None
        if count_flops:
            counter = FlopCounterMode(display=False)
            with counter:
                net(inputs)
            flops = counter.get_total_flops()
    params = sum(p.numel() for p in net.parameters())
    return {"latency_s": timing["median_s"], "flops": flops, "params_m": params / 1e6}


def multi_prompt_case(size: str, image_size: int, repeats: int = 2) -> dict:
    """Three prompt types on one pair: encoder reused vs three independent forwards."""
    import torch

    from gageo.models import build_gageo

    torch.manual_seed(0)
    net = build_gageo(size=size, image_size=image_size).eval()
    base = _inputs(image_size, 1, "point")

    def independent():
        for p in ("point", "box", "mask"):
            net({**base, "prompt_type": p})

    def reused():
        feats = net.encode(base["query_image"], base["reference_image"])
        for p in ("point", "box", "mask"):
            net({**base, "prompt_type": p, "encoder_features": feats})

    with torch.inference_mode():
        t_ind = time_call(independent, repeats=repeats)["median_s"]
        t_re = time_call(reused, repeats=repeats)["median_s"]
    return {"independent_s": t_ind, "reused_s": t_re, "ratio": t_re / t_ind}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="skip the large 518 cases")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--matmul-gflops", type=float, default=None,
                        help="measured fp32 matmul GFLOP/s (default: measure now)")
    args = parser.parse_args()

    if args.matmul_gflops is None:
        from bench_matmul import matmul_case

        args.matmul_gflops = run_isolated(matmul_case, threads=args.threads)["gflops"]
    peak = args.matmul_gflops

    cases = [("tiny", 112), ("tiny", 224), ("large", 224)] + ([] if args.quick else [("large", 518)])
    rows = []
    for size, res in cases:
        for prompt in ("point", "box", "mask"):
            r = run_isolated(forward_case, threads=args.threads, size=size, image_size=res, prompt=prompt,
                             repeats=1 if size == "large" else 5)
            row = {"size": size, "res": res, "prompt": prompt, **r}
            if "flops" in r and r["flops"]:
                row["gflop"] = r["flops"] / 1e9
                row["achieved_gflops"] = row["gflop"] / r["latency_s"]
                row["frac_of_matmul"] = row["achieved_gflops"] / peak
            off = OFFICIAL.get((size, res, prompt))
            if off:
                row["official_s"] = off[0]
                row["vs_official"] = r.get("latency_s", float("nan")) / off[0]
                row["official_rss_mb"] = off[1]
            rows.append(row)
    write_table("model_forward", rows,
                ["size", "res", "prompt", "params_m", "latency_s", "official_s", "vs_official", "peak_rss_mb",
                 "official_rss_mb", "gflop", "achieved_gflops", "frac_of_matmul", "error"],
                f"GAGeo forward, batch 1, fp32, {args.threads} threads ({machine_note()}); "
                f"matmul peak {peak:.1f} GFLOP/s")

    scale_rows = []
    for res in (112, 224, 336):
        r = run_isolated(forward_case, threads=args.threads, size="tiny", image_size=res, prompt="point",
                         repeats=5, count_flops=False)
        scale_rows.append({"case": f"tiny res {res}", "tokens_per_view": (res // 14) ** 2, **r})
    for batch in (1, 4, 16):
        r = run_isolated(forward_case, threads=args.threads, size="tiny", image_size=112, prompt="point",
                         batch=batch, repeats=5, count_flops=False)
        r["per_pair_s"] = r.get("latency_s", float("nan")) / batch
        scale_rows.append({"case": f"tiny batch {batch}", "tokens_per_view": 64, **r})
    write_table("model_scaling", scale_rows, ["case", "tokens_per_view", "latency_s", "per_pair_s", "peak_rss_mb",
                                              "error"], "Forward-time scaling with resolution and batch size")

    mp_rows = []
    for size, res in [("tiny", 112)] + ([("large", 224)]):
        r = run_isolated(multi_prompt_case, threads=args.threads, size=size, image_size=res,
                         repeats=3 if size == "tiny" else 1)
        mp_rows.append({"case": f"{size} {res}", **r})
    write_table("multi_prompt", mp_rows, ["case", "independent_s", "reused_s", "ratio", "peak_rss_mb", "error"],
                "Three prompt types on one pair: encoder features reused vs three forwards")


if __name__ == "__main__":
    main()
