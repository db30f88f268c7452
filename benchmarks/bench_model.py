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

The roofline header (``roofline.py``: CPU, flags, torch, threads, fp32 / bf16 matmul peak measured now)
comes first; each row gives the forward's FLOPs and the achieved fraction of the peak of its precision, and
for the first prompt of each (size, resolution) a profile table says where the time goes (``torch.profiler``
self CPU time by group: matmul / attention / norm / activation / copy-cast / other), gageo fp32 and bf16 and,
for ``large``, the official fp32 forward beside, with the ratios. Two floors say which ratio is reachable at
all on this machine: ``floor_vs_official`` (gageo's FLOPs at the fp32 matmul peak, against the official time)
and ``weights_vs_official`` (gageo's fp32 weights alone, against the official peak RSS).
``ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2`` in the environment runs an AVX2-only CPU's kernels
(``GAGEO_EMULATE_BF16=1`` beside it lets the bf16 rows run, emulated); the header and titles say so.

    python benchmarks/bench_model.py                          # tiny + large at 224 and 518, all prompts
    python benchmarks/bench_model.py --quick                  # skip the large 518 cases
    python benchmarks/bench_model.py --sizes tiny small       # tiny 112 / 224 and small 224
    python benchmarks/bench_model.py --prompts point mask --only-large-518 --repeats 1
    python benchmarks/bench_model.py --smoke                  # tiny 112, point, one call: seconds (the tests)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_note, run_isolated, time_call, write_profile_table, write_table  # noqa: E402
from official import official_dir, official_forward_case  # noqa: E402
from roofline import achieved, count_flops, peak_rss_mb, print_header, profile_groups  # noqa: E402

# resolutions measured per size preset: tiny at its CPU default 112 and at 224, small at 224 (DINOv2 ViT-S/14's
# own training resolution), large at 224 and at the official 518
CASES = {"tiny": (112, 224), "small": (224,), "base": (224,), "large": (224, 518)}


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
                 count_flops: bool = True, precision: str = "fp32", profile: bool = False) -> dict:
    import torch

    from gageo.inference.network import INFERENCE_ONLY_SETTINGS
    from gageo.models import build_gageo
    from gageo.utils.precision import cast_for_inference, inference_autocast

    torch.manual_seed(0)
    # the network as predict / search / the demo load it: without the deep-supervision parts
    net = cast_for_inference(build_gageo(size=size, image_size=image_size, **INFERENCE_ONLY_SETTINGS).eval(),
                             precision)
    inputs = _inputs(image_size, batch, prompt)
    with torch.inference_mode(), inference_autocast(precision, "cpu"):
        timing = time_call(lambda: net(inputs), repeats=repeats, warmup=1)
        flops = count_flops_of(lambda: net(inputs)) if count_flops else None
        rss = peak_rss_mb()
        prof = profile_groups(lambda: net(inputs)) if profile else None
    params = sum(p.numel() for p in net.parameters())
    return {"latency_s": timing["min_s"], "flops": flops, "params_m": params / 1e6, "profile": prof, "peak_rss_mb": rss}


count_flops_of = count_flops  # forward_case's argument count_flops shadows the helper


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
    parser.add_argument("--sizes", nargs="+", default=["tiny", "large"], choices=sorted(CASES),
                        help="size presets (resolutions per size: CASES)")
    parser.add_argument("--prompts", nargs="+", default=["point", "box", "mask"])
    parser.add_argument("--repeats", type=int, default=2, help="timed calls of large after one warm-up")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--matmul-gflops", type=float, default=None,
                        help="fp32 matmul GFLOP/s to compare with (default: the roofline header's, measured now)")
    parser.add_argument("--no-profile", action="store_true", help="skip the where-the-time-goes tables")
    parser.add_argument("--smoke", action="store_true",
                        help="tiny 112, point prompt, one timed call, no official, short scaling (seconds)")
    args = parser.parse_args()

    roof = print_header(args.threads)
    peak = args.matmul_gflops or roof["fp32_gflops"]
    bf16_peak = roof["bf16_gflops"]
    official = None if args.smoke else official_dir()

    cases = [(size, res) for size in args.sizes for res in CASES[size]
             if not (args.quick and (size, res) == ("large", 518))]
    if args.only_large_518:
        cases = [("large", 518)]
    if args.smoke:
        cases, args.prompts = [("tiny", 112)], args.prompts[:1]
    rows = []
    profiles: dict[tuple[str, int], dict] = {}
    for size, res in cases:
        repeats = 1 if args.smoke else (args.repeats if size == "large" else 5)
        for prompt in args.prompts:
            profile = not args.no_profile and prompt == args.prompts[0]
            r = run_isolated(forward_case, threads=args.threads, size=size, image_size=res, prompt=prompt,
                             repeats=repeats, profile=profile)
            row = {"size": size, "res": res, "prompt": prompt, **r}
            got = achieved(r.get("flops"), r.get("latency_s"), peak)
            if got:
                row.update(gflop=got["gflop"], achieved_gflops=got["achieved_gflops"], frac_of_matmul=got["frac_of_peak"])
            b = run_isolated(forward_case, threads=args.threads, size=size, image_size=res, prompt=prompt,
                             repeats=repeats, count_flops=False, precision="bf16", profile=profile)
            row["bf16_s"], row["bf16_rss_mb"] = b.get("latency_s"), b.get("peak_rss_mb")
            got = achieved(r.get("flops"), b.get("latency_s"), bf16_peak)
            if got:
                row["bf16_frac_of_bf16_matmul"] = got["frac_of_peak"]
            off: dict = {}
            if size == "large" and official is not None:
                off = run_isolated(official_forward_case, threads=args.threads, path=str(official),
                                   image_size=res, prompt=prompt, repeats=repeats, profile=profile)
                row["official_s"], row["official_rss_mb"] = off.get("latency_s"), off.get("peak_rss_mb")
                got = achieved(off.get("flops"), off.get("latency_s"), peak)
                if got:
                    row["official_gflop"], row["official_frac_of_matmul"] = got["gflop"], got["frac_of_peak"]
                    if row.get("gflop"):
                        row["gflop_vs_official"] = row["gflop"] / got["gflop"]
                if off.get("latency_s") and r.get("latency_s"):
                    row["fp32_vs_official"] = r["latency_s"] / off["latency_s"]
                    row["rss_vs_official"] = r["peak_rss_mb"] / off["peak_rss_mb"]
                    # the ratios that even a forward at the floors would reach: every FLOP at the fp32
                    # matmul peak measured now, and nothing in memory but the fp32 weights
                    if row.get("gflop"):
                        row["floor_vs_official"] = row["gflop"] / peak / off["latency_s"]
                    if r.get("params_m"):
                        row["weights_vs_official"] = 4 * r["params_m"] * 1e6 / 2**20 / off["peak_rss_mb"]
                    if b.get("latency_s"):
                        row["bf16_speedup_vs_official_fp32"] = off["latency_s"] / b["latency_s"]
            row["error"] = r.get("error") or b.get("error") or off.get("error")
            if profile:
                profiles[(size, res)] = {"gageo_fp32": r.get("profile"), "gageo_bf16": b.get("profile"),
                                         "official_fp32": off.get("profile")}
            rows.append(row)
    write_table("model_forward", rows,
                ["size", "res", "prompt", "params_m", "latency_s", "official_s", "fp32_vs_official",
                 "floor_vs_official", "bf16_s", "bf16_speedup_vs_official_fp32", "peak_rss_mb", "official_rss_mb",
                 "rss_vs_official", "weights_vs_official",
                 "bf16_rss_mb", "gflop", "official_gflop", "gflop_vs_official", "achieved_gflops", "frac_of_matmul",
                 "official_frac_of_matmul", "bf16_frac_of_bf16_matmul", "error"],
                f"GAGeo forward, batch 1, {args.threads} threads ({machine_note()}); latency_s = gageo fp32, "
                f"official_s = official fp32 in the same run"
                + ("" if official else " (official release not found or --smoke: gageo only)")
                + f"; fp32 matmul peak {peak:.1f} GFLOP/s, bf16 {bf16_peak:.1f} GFLOP/s (frac_of_matmul: fp32 "
                "against the fp32 peak; bf16_frac_of_bf16_matmul: bf16 against the bf16 peak)")
    for (size, res), prof in profiles.items():
        write_profile_table(f"model_profile_{size}_{res}", prof,
                            f"Where the forward's time goes, {size} {res}, {args.prompts[0]} prompt",
                            ratio_to=[("gageo_fp32", "official_fp32"), ("gageo_bf16", "gageo_fp32")])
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
    reps = 1 if args.smoke else 5
    for res in (112,) if args.smoke else (112, 224, 336):
        r = run_isolated(forward_case, threads=args.threads, size="tiny", image_size=res, prompt="point",
                         repeats=reps, count_flops=False)
        scale_rows.append({"case": f"tiny res {res}", "tokens_per_view": (res // 14) ** 2, **r})
    for batch in (1, 2) if args.smoke else (1, 4, 16):
        r = run_isolated(forward_case, threads=args.threads, size="tiny", image_size=112, prompt="point",
                         batch=batch, repeats=reps, count_flops=False)
        r["per_pair_s"] = r.get("latency_s", float("nan")) / batch
        scale_rows.append({"case": f"tiny batch {batch}", "tokens_per_view": 64, **r})
    write_table("model_scaling", scale_rows, ["case", "tokens_per_view", "latency_s", "per_pair_s", "peak_rss_mb",
                                              "error"], "Forward-time scaling with resolution and batch size")

    mp_rows = []
    mp_cases = [("tiny", 112)] if args.smoke else [("tiny", 112)] + [(s, 224) for s in args.sizes if s != "tiny"]
    for size, res in mp_cases:
        r = run_isolated(multi_prompt_case, threads=args.threads, size=size, image_size=res,
                         repeats=1 if args.smoke or size == "large" else 3)
        mp_rows.append({"case": f"{size} {res}", **r})
    write_table("multi_prompt", mp_rows, ["case", "independent_s", "reused_s", "ratio", "peak_rss_mb", "error"],
                "Three prompt types on one pair: encoder features reused vs three forwards")


if __name__ == "__main__":
    main()
