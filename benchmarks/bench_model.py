"""Model forward benchmarks: gageo against the official release in the same run, fp32 and bf16.

For each (size preset, resolution, prompt type) the GAGeo forward runs in inference mode, batch 1, in a
fresh process (so peak RSS belongs to that case): fp32, and bf16 (``precision=bf16``: bf16 autocast with
the Linear / Conv weights stored in bf16 once, ``gageo.utils.precision``). For ``large`` the official
implementation (``benchmarks/official.py``; ``GAGEO_OFFICIAL_DIR`` or ``../shared/official``) runs the same
inputs in its own process, fp32 as its evaluator does, and the ratios are printed beside: nothing is
quoted from another day. Times are the minimum over ``--repeats`` calls after one warm-up call, for both.
FLOPs come from ``torch.utils.flop_counter.FlopCounterMode``; the achieved FLOP/s is compared with this
machine's fp32 matmul throughput measured at the start (``bench_matmul``). Also measured: the cost of
three prompt types on one pair with the encoder features reused vs three forwards, and the scaling of
forward time with resolution and batch size.

    python benchmarks/bench_model.py                          # tiny + large at 224 and 518, all prompts
    python benchmarks/bench_model.py --quick                  # skip the large 518 cases
    python benchmarks/bench_model.py --prompts point mask --only-large-518 --repeats 1
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_note, run_isolated, time_call, write_table  # noqa: E402
from official import official_dir, official_forward_case  # noqa: E402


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
                 count_flops: bool = True, precision: str = "fp32") -> dict:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from gageo.models import build_gageo
    from gageo.utils.precision import cast_for_inference, inference_autocast

    torch.manual_seed(0)
    net = cast_for_inference(build_gageo(size=size, image_size=image_size).eval(), precision)
    inputs = _inputs(image_size, batch, prompt)
    with torch.inference_mode(), inference_autocast(precision, "cpu"):
        timing = time_call(lambda: net(inputs), repeats=repeats, warmup=1)
        flops = None
        if count_flops:
            counter = FlopCounterMode(display=False)
            with counter:
                net(inputs)
            flops = counter.get_total_flops()
    params = sum(p.numel() for p in net.parameters())
    return {"latency_s": timing["min_s"], "flops": flops, "params_m": params / 1e6}


def bf16_accuracy_case(size: str, image_size: int, prompt: str) -> dict:
    """Largest |bf16 - fp32| of the box (normalised cxcywh), position (normalised) and rotation entries, and
    of the camera position in pixels, for one forward on the benchmark inputs (same random weights)."""
    import torch

    from gageo.models import build_gageo
    from gageo.utils.precision import cast_for_inference, inference_autocast, outputs_to_float32

    torch.manual_seed(0)
    net = build_gageo(size=size, image_size=image_size).eval()
    inputs = _inputs(image_size, 1, prompt)
    with torch.inference_mode():
        ref = net(inputs)
        cast_for_inference(net, "bf16")
        with inference_autocast("bf16", "cpu"):
            low = outputs_to_float32(net(inputs))
    delta = {k: float((low[k] - ref[k]).abs().max()) for k in ("pred_boxes", "position", "rotation_matrix")}
    return {"box_delta": delta["pred_boxes"], "position_delta": delta["position"],
            "position_delta_px": delta["position"] * image_size, "rotation_delta": delta["rotation_matrix"]}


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
    parser.add_argument("--only-large-518", action="store_true", help="only the large 518 cases (no scaling)")
    parser.add_argument("--prompts", nargs="+", default=["point", "box", "mask"])
    parser.add_argument("--repeats", type=int, default=2, help="timed calls of large after one warm-up")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--matmul-gflops", type=float, default=None,
                        help="measured fp32 matmul GFLOP/s (default: measure now)")
    args = parser.parse_args()

    if args.matmul_gflops is None:
        from bench_matmul import matmul_case

        args.matmul_gflops = run_isolated(matmul_case, threads=args.threads)["gflops"]
    peak = args.matmul_gflops
    official = official_dir()

    cases = [("tiny", 112), ("tiny", 224), ("large", 224)] + ([] if args.quick else [("large", 518)])
    if args.only_large_518:
        cases = [("large", 518)]
    rows = []
    for size, res in cases:
        repeats = args.repeats if size == "large" else 5
        for prompt in args.prompts:
            r = run_isolated(forward_case, threads=args.threads, size=size, image_size=res, prompt=prompt,
                             repeats=repeats)
            row = {"size": size, "res": res, "prompt": prompt, **r}
            if r.get("flops"):
                row["gflop"] = r["flops"] / 1e9
                row["achieved_gflops"] = row["gflop"] / r["latency_s"]
                row["frac_of_matmul"] = row["achieved_gflops"] / peak
            b = run_isolated(forward_case, threads=args.threads, size=size, image_size=res, prompt=prompt,
                             repeats=repeats, count_flops=False, precision="bf16")
            row["bf16_s"], row["bf16_rss_mb"] = b.get("latency_s"), b.get("peak_rss_mb")
            if size == "large" and official is not None:
                off = run_isolated(official_forward_case, threads=args.threads, path=str(official),
                                   image_size=res, prompt=prompt, repeats=repeats)
                row["official_s"], row["official_rss_mb"] = off.get("latency_s"), off.get("peak_rss_mb")
                if off.get("latency_s") and r.get("latency_s"):
                    row["fp32_vs_official"] = r["latency_s"] / off["latency_s"]
                    row["rss_vs_official"] = r["peak_rss_mb"] / off["peak_rss_mb"]
                    if b.get("latency_s"):
                        row["bf16_speedup_vs_official_fp32"] = off["latency_s"] / b["latency_s"]
                row["error"] = r.get("error") or b.get("error") or off.get("error")
            else:
                row["error"] = r.get("error") or b.get("error")
            rows.append(row)
    write_table("model_forward", rows,
                ["size", "res", "prompt", "params_m", "latency_s", "official_s", "fp32_vs_official", "bf16_s",
                 "bf16_speedup_vs_official_fp32", "peak_rss_mb", "official_rss_mb", "rss_vs_official",
                 "bf16_rss_mb", "gflop", "achieved_gflops", "frac_of_matmul", "error"],
                f"GAGeo forward, batch 1, {args.threads} threads ({machine_note()}); latency_s = gageo fp32, "
                f"official_s = official fp32 in the same run"
                + ("" if official else " (official release not found: gageo only)")
                + f"; fp32 matmul peak {peak:.1f} GFLOP/s")
    if ("large", 518) in cases:
        acc_rows = []
        for prompt in args.prompts:
            r = run_isolated(bf16_accuracy_case, threads=args.threads, size="large", image_size=518, prompt=prompt)
            acc_rows.append({"case": f"large 518 {prompt}", **r})
        write_table("bf16_accuracy", acc_rows, ["case", "box_delta", "position_delta", "position_delta_px",
                                                "rotation_delta", "error"],
                    "bf16 against fp32, large 518, random weights (max |delta|)")
    if args.only_large_518:
        return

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
