"""Training step of ``large`` at 224², batch 1: gageo against the official release, in the same run.

Forward + criterion + backward + AdamW step with the paper's frozen / trainable split (DINOv2 encoder and
the SAM prompt encoder's frozen parts frozen; decoder, task tokens and heads trained in the three official
learning-rate groups), point prompt, contrastive head on, deep supervision at pair-layers 4 / 11 / 17, in fp32
and / or bf16 (``--precisions``: bf16 is Lightning's ``bf16-mixed`` on a CPU, the paper's training precision:
fp32 weights, gradients and AdamW state, the forward and criterion under bf16 autocast; both codes run each
precision, and bf16 rows are also put beside the official fp32 step). gageo runs with and without activation
checkpointing (``true`` recomputes every decoder block in the backward pass, ``{every:2}`` every other
pair-layer) and with torch's fused AdamW; each row also gives the step's phases (forward + criterion,
backward, optimizer step; minimum of ``--steps`` each). Each case runs in its own process: time is the
minimum of ``--steps`` steps after one warm-up step; memory is the process's peak RSS (weights, AdamW state
and activations together). The official column needs the release (``GAGEO_OFFICIAL_DIR`` or
``../shared/official``); without it only gageo's rows are printed. The roofline header (``roofline.py``)
comes first; each row gives the step's FLOPs (forward + backward, ``FlopCounterMode``) and the achieved
fraction of the matmul peak of its precision measured in the same run, and two floors that say which ratio
is reachable without doing less work: ``floor_s`` (those FLOPs at that peak) and ``state_mb`` (fp32 weights, gradients and
AdamW moments), each also as a ratio to the official step. (The peak is a short measurement at the start:
on a shared or throttled machine it can read low, and a row's ``frac_of_matmul`` above 1 says so.)
``--rounds N`` runs every case N times, interleaved, and keeps each case's fastest round: on a shared
machine one round's ratios moved by up to ±0.15 (2026-12-24). A profile table (op groups by self CPU time of
one more step) puts gageo's step beside the official one, with the ratios. ``ATEN_CPU_CAPABILITY=avx2
ONEDNN_MAX_CPU_ISA=AVX2`` in the environment runs an AVX2-only CPU's kernels (the header and every title
say so).

    python benchmarks/bench_train_large.py              # ~8 min on a 2-core CPU, ~15 GB peak
    python benchmarks/bench_train_large.py --precisions fp32,bf16   # both; ~25 min
    python benchmarks/bench_train_large.py --precisions fp32,bf16 --rounds 2 --no-profile
    python benchmarks/bench_train_large.py --smoke      # the same code path at size=tiny, 112 px, no official
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_note, run_isolated, time_call, train_autocast, write_profile_table, write_table  # noqa: E402
from official import official_dir, official_train_step_case  # noqa: E402
from roofline import achieved, count_flops, peak_rss_mb, print_header, profile_groups  # noqa: E402


def gageo_train_step_case(image_size: int = 224, batch: int = 1, steps: int = 2,
                          activation_checkpointing: str = "false", size: str = "large",
                          profile: bool = False, fused: bool = False, precision: str = "fp32") -> dict:
    import hydra
    import torch

    from gageo.config import compose_config

    # the paper-scale network and criterion, built from the same config as `scale=paper` at 224 px
    # (`size=tiny` for the smoke run: the same code path on a small network)
    cfg = compose_config("train", ["scale=paper", f"size={size}", f"data.image_size={image_size}",
                                   f"model.net.settings.activation_checkpointing={activation_checkpointing}",
                                   f"model.optimizer.fused={str(fused).lower()}"])
    torch.manual_seed(0)
    net = hydra.utils.instantiate(cfg.model.net, _convert_="partial").train()
    criterion = hydra.utils.instantiate(cfg.model.criterion, _convert_="partial")
    from gageo.engine.schedule import build_adamw

    opt = build_adamw(net, cfg.model.optimizer)
    s = image_size
    g = torch.Generator().manual_seed(0)
    mask = torch.zeros(batch, 1, s, s)
    mask[:, :, s // 3 : s // 2, s // 3 : s // 2] = 1.0
    batch_dict = {
        "query_image": torch.rand(batch, 3, s, s, generator=g),
        "reference_image": torch.rand(batch, 3, s, s, generator=g),
        "prompt_type": "point", "prompt_point": torch.full((batch, 2), s * 0.4),
        "contrastive_query_mask": mask, "contrastive_reference_mask": mask,
        "target_box": torch.tensor([[0.4, 0.4, 0.2, 0.2]]).repeat(batch, 1), "target_mask": mask.clone(),
        "camera_position": torch.rand(batch, 2, generator=g), "rotation": torch.eye(3).repeat(batch, 1, 1),
        "has_pose": torch.ones(batch, dtype=torch.bool), "has_rotation": torch.ones(batch, dtype=torch.bool),
    }

    autocast = train_autocast(precision)

    def forward():
        with autocast():
            return criterion(net(batch_dict), batch_dict)["loss"]

    # the order of the training loops: gageo's (gageo.engine.gradient_release) and the official one free the
    # gradients right after the step, so none is alive during the next forward
    def step():
        loss = forward()
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    timing = time_call(step, repeats=steps, warmup=1)
    # the same step split into its phases (minimum of `steps` each, after the warm-up above)
    import time as _time

    phases: dict[str, float] = {"forward_s": float("inf"), "backward_s": float("inf"), "optimizer_s": float("inf")}
    for _ in range(steps):
        t0 = _time.perf_counter()
        loss = forward()
        t1 = _time.perf_counter()
        loss.backward()
        t2 = _time.perf_counter()
        opt.step()
        opt.zero_grad(set_to_none=True)
        t3 = _time.perf_counter()
        del loss
        for key, dt in (("forward_s", t1 - t0), ("backward_s", t2 - t1), ("optimizer_s", t3 - t2)):
            phases[key] = min(phases[key], dt)
    flops = count_flops(step)
    rss = peak_rss_mb()
    prof = profile_groups(step) if profile else None
    trainable = sum(p.numel() for p in net.parameters() if p.requires_grad)
    params = sum(p.numel() for p in net.parameters())
    return {"step_s": timing["min_s"], **phases, "trainable_m": trainable / 1e6, "params_m": params / 1e6,
            "flops": flops, "profile": prof, "peak_rss_mb": rss}


def merge_rounds(runs: list[dict]) -> dict:
    """One row from a case's rounds: the first round's entries (FLOPs, profile, counts), the least time of
    each phase over the rounds, the largest peak RSS, and ``rounds``; a round with an error is reported."""
    good = [r for r in runs if "error" not in r]
    if not good:
        return {**runs[0], "rounds": len(runs)}
    out = {**good[0], "rounds": len(good)}
    for key in ("step_s", "forward_s", "backward_s", "optimizer_s"):
        if all(key in r for r in good):
            out[key] = min(r[key] for r in good)
    out["peak_rss_mb"] = max(r["peak_rss_mb"] for r in good)
    if len(good) < len(runs):
        out["error"] = next(r["error"] for r in runs if "error" in r)
    return out


def floors(row: dict, peak_gflops: float) -> dict:
    """Lower bounds of this step as it is computed here: ``floor_s``, its FLOPs at the matmul peak measured
    in this run (every FLOP at full rate; attention and the rest count as matmul; a step doing fewer FLOPs,
    or a peak read low on a busy machine, goes below it), and ``state_mb``, the fp32 weights, gradients and
    AdamW's two moments (4 + 4 + 8 bytes a trainable parameter, 4 a frozen one), which live through every
    step whatever is recomputed (only a smaller optimizer state, such as bf16 or 8-bit moments, or ZeRO
    sharding over ranks, goes below it)."""
    out = {}
    if row.get("flops"):
        out["floor_s"] = row["flops"] / (peak_gflops * 1e9)
    if row.get("params_m") and row.get("trainable_m"):
        out["state_mb"] = (4 * row["params_m"] + 12 * row["trainable_m"]) * 1e6 / 2**20
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--image-size", type=int, default=None, help="default 224 (--smoke: 112)")
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--size", default="large", help="gageo size preset (the official code builds only large)")
    parser.add_argument("--precisions", default="fp32",
                        help="comma list of fp32 / bf16 (bf16: the forward and criterion under bf16 autocast, as "
                             "Lightning's bf16-mixed, the paper's precision; both codes run each)")
    parser.add_argument("--rounds", type=int, default=1,
                        help="run every case this many times, interleaved; each row keeps its fastest round's "
                             "times and its largest peak RSS")
    parser.add_argument("--no-profile", action="store_true", help="skip the where-the-time-goes table")
    parser.add_argument("--no-checkpointing-row", action="store_true", help="skip the activation-checkpointing row")
    parser.add_argument("--smoke", action="store_true",
                        help="size tiny at 112 px, one step, no official (seconds a row)")
    args = parser.parse_args()
    if args.smoke:
        args.size, args.steps = "tiny", 1
    args.image_size = args.image_size or (112 if args.smoke else 224)
    precisions = [p.strip() for p in args.precisions.split(",") if p.strip()]
    for precision in precisions:
        train_autocast(precision)  # refuse a bad name before anything runs
    roof = print_header(args.threads)
    official = official_dir() if args.size == "large" and not args.smoke else None
    profile = not args.no_profile
    # (activation_checkpointing, fused AdamW): the default first; the smoke run keeps one row of each kind.
    # Checkpointing rows run with fused AdamW, the fastest optimizer step, so that they show the least time
    # and memory at which the same gradients come out.
    cases = [("false", False), ("false", True)]
    if not args.no_checkpointing_row:
        cases += [("true", True), ("{every:2}", True)]

    def label(precision: str, ckpt: str, fused: bool) -> str:
        return (f"gageo {precision}" + ("" if ckpt == "false" else f" + checkpointing {ckpt}")
                + (" + fused AdamW" if fused else ""))

    # every case once per round, the official one first in each precision: with --rounds > 1 the load of a
    # shared machine falls on all of them alike, and each keeps its least disturbed round (merge_rounds)
    measured: dict[str, list[dict]] = {}
    for round_index in range(args.rounds):
        profile_now = profile and round_index == 0
        for precision in precisions:
            if official is not None:
                measured.setdefault(f"official {precision}", []).append(run_isolated(
                    official_train_step_case, threads=args.threads, timeout_s=3600, path=str(official),
                    image_size=args.image_size, steps=args.steps, profile=profile_now, precision=precision))
            for ckpt, fused in cases:
                measured.setdefault(label(precision, ckpt, fused), []).append(run_isolated(
                    gageo_train_step_case, threads=args.threads, timeout_s=3600, image_size=args.image_size,
                    steps=args.steps, activation_checkpointing=ckpt, size=args.size,
                    profile=profile_now and ckpt == "false" and not fused, fused=fused, precision=precision))
    results = {name: merge_rounds(runs) for name, runs in measured.items()}

    rows = []
    profiles: dict[str, dict | None] = {}
    for precision in precisions:
        # FLOPs are the same work at either precision; the achieved fraction is of that precision's peak
        peak = roof["bf16_gflops"] if precision == "bf16" and roof.get("bf16_gflops") else roof["fp32_gflops"]
        off = results.get(f"official {precision}")
        if off is not None:
            got = achieved(off.get("flops"), off.get("step_s"), peak)
            rows.append({"case": f"official {precision}", **off, "gflop_per_step": got.get("gflop"),
                         "frac_of_matmul": got.get("frac_of_peak")})
            profiles[f"official {precision}"] = off.get("profile")
        for ckpt, fused in cases:
            r = results[label(precision, ckpt, fused)]
            got = achieved(r.get("flops"), r.get("step_s"), peak)
            row = {"case": label(precision, ckpt, fused), **r, **floors(r, peak),
                   "gflop_per_step": got.get("gflop"), "frac_of_matmul": got.get("frac_of_peak")}
            # against the official code at the same precision, and against its fp32 step
            for key, ref in (("", off), ("_fp32", results.get("official fp32"))):
                if ref and "step_s" in ref and "step_s" in r:
                    row[f"time_vs_official{key}"] = r["step_s"] / ref["step_s"]
                    row[f"memory_vs_official{key}"] = r["peak_rss_mb"] / ref["peak_rss_mb"]
                    # the ratios that even a step at the floors would reach
                    if "floor_s" in row:
                        row[f"floor_vs_official{key}"] = row["floor_s"] / ref["step_s"]
                    if "state_mb" in row:
                        row[f"state_vs_official{key}"] = row["state_mb"] / ref["peak_rss_mb"]
            if off and off.get("flops") and r.get("flops"):
                row["gflop_vs_official"] = r["flops"] / off["flops"]
            if ckpt == "false" and not fused:
                profiles[f"gageo {precision}"] = r.get("profile")
            rows.append(row)
    columns = ["case", "rounds", "trainable_m", "step_s", "forward_s", "backward_s", "optimizer_s", "peak_rss_mb",
               "time_vs_official", "memory_vs_official", "floor_s", "floor_vs_official", "state_mb",
               "state_vs_official"]
    if "official fp32" in results and precisions != ["fp32"]:
        columns += ["time_vs_official_fp32", "memory_vs_official_fp32", "floor_vs_official_fp32"]
    columns += ["gflop_per_step", "gflop_vs_official", "frac_of_matmul", "error"]
    write_table("train_step_large", rows, columns,
                f"{args.size} training step, {args.image_size}², batch 1, {'/'.join(precisions)}, {args.threads} "
                f"threads, paper split ({machine_note()}; fp32 matmul peak {roof['fp32_gflops']:.1f} GFLOP/s"
                + (f", bf16 {roof['bf16_gflops']:.1f}" if roof.get("bf16_gflops") else "") + ")"
                + ("" if official else "; official release not found, or not a large / --smoke run"))
    if profile:
        write_profile_table("train_step_large_profile", profiles,
                            f"Where the training step's time goes, {args.size} {args.image_size}²",
                            ratio_to=[(f"gageo {p}", f"official {p}") for p in precisions])


if __name__ == "__main__":
    main()
