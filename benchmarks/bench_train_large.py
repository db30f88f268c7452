"""Training step of ``large`` at 224², batch 1: gageo against the official release, in the same run.

Forward + criterion + backward + AdamW step with the paper's frozen / trainable split (DINOv2 encoder and
the SAM prompt encoder's frozen parts frozen; decoder, task tokens and heads trained in the three official
learning-rate groups), point prompt, contrastive head on, deep supervision at pair-layers 4 / 11 / 17, fp32.
gageo runs with and without activation checkpointing (``true`` recomputes every decoder block in the
backward pass, ``{every:2}`` every other pair-layer) and with torch's fused AdamW; each row also gives the
step's phases (forward + criterion, backward, optimizer step; minimum of ``--steps`` each). Each case runs in its own process: time is the minimum of
``--steps`` steps after one warm-up step; memory is the process's peak RSS (weights, AdamW state and
activations together). The official column needs the release (``GAGEO_OFFICIAL_DIR`` or
``../shared/official``); without it only gageo's rows are printed. The roofline header (``roofline.py``)
comes first; each row gives the step's FLOPs (forward + backward, ``FlopCounterMode``) and the achieved
fraction of the fp32 matmul peak measured in the same run, and a profile table (op groups by self CPU time
of one more step) puts gageo's step beside the official one, with the ratios.

    python benchmarks/bench_train_large.py              # ~8 min on a 2-core CPU, ~15 GB peak
    python benchmarks/bench_train_large.py --smoke      # the same code path at size=tiny, 112 px, no official
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_note, run_isolated, time_call, write_profile_table, write_table  # noqa: E402
from official import official_dir, official_train_step_case  # noqa: E402
from roofline import achieved, count_flops, peak_rss_mb, print_header, profile_groups  # noqa: E402


def gageo_train_step_case(image_size: int = 224, batch: int = 1, steps: int = 2,
                          activation_checkpointing: str = "false", size: str = "large",
                          profile: bool = False, fused: bool = False) -> dict:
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

    def step():
        loss = criterion(net(batch_dict), batch_dict)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    timing = time_call(step, repeats=steps, warmup=1)
    # the same step split into its phases (minimum of `steps` each, after the warm-up above)
    import time as _time

    phases: dict[str, float] = {"forward_s": float("inf"), "backward_s": float("inf"), "optimizer_s": float("inf")}
    for _ in range(steps):
        t0 = _time.perf_counter()
        loss = criterion(net(batch_dict), batch_dict)["loss"]
        t1 = _time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t2 = _time.perf_counter()
        opt.step()
        t3 = _time.perf_counter()
        del loss
        for key, dt in (("forward_s", t1 - t0), ("backward_s", t2 - t1), ("optimizer_s", t3 - t2)):
            phases[key] = min(phases[key], dt)
    flops = count_flops(step)
    rss = peak_rss_mb()
    prof = profile_groups(step) if profile else None
    trainable = sum(p.numel() for p in net.parameters() if p.requires_grad)
    return {"step_s": timing["min_s"], **phases, "trainable_m": trainable / 1e6, "flops": flops, "profile": prof,
            "peak_rss_mb": rss}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--image-size", type=int, default=None, help="default 224 (--smoke: 112)")
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--size", default="large", help="gageo size preset (the official code builds only large)")
    parser.add_argument("--no-profile", action="store_true", help="skip the where-the-time-goes table")
    parser.add_argument("--no-checkpointing-row", action="store_true", help="skip the activation-checkpointing row")
    parser.add_argument("--smoke", action="store_true",
                        help="size tiny at 112 px, one step, no official (seconds a row)")
    args = parser.parse_args()
    if args.smoke:
        args.size, args.steps = "tiny", 1
    args.image_size = args.image_size or (112 if args.smoke else 224)
    roof = print_header(args.threads)
    peak = roof["fp32_gflops"]
    official = official_dir() if args.size == "large" and not args.smoke else None
    profile = not args.no_profile
    rows = []
    profiles: dict[str, dict | None] = {}
    off = None
    if official is not None:
        off = run_isolated(official_train_step_case, threads=args.threads, timeout_s=3600, path=str(official),
                           image_size=args.image_size, steps=args.steps, profile=profile)
        got = achieved(off.get("flops"), off.get("step_s"), peak)
        rows.append({"case": "official", **off, "gflop_per_step": got.get("gflop"),
                     "frac_of_matmul": got.get("frac_of_peak")})
        profiles["official"] = off.get("profile")
    # (activation_checkpointing, fused AdamW): the default first; the smoke run keeps one row of each kind
    cases = [("false", False), ("false", True)]
    if not args.no_checkpointing_row:
        cases += [("true", False), ("{every:2}", False)]
    for ckpt, fused in cases:
        r = run_isolated(gageo_train_step_case, threads=args.threads, timeout_s=3600, image_size=args.image_size,
                         steps=args.steps, activation_checkpointing=ckpt, size=args.size,
                         profile=profile and ckpt == "false" and not fused, fused=fused)
        got = achieved(r.get("flops"), r.get("step_s"), peak)
        label = "gageo" + ("" if ckpt == "false" else f" + checkpointing {ckpt}") + (" + fused AdamW" if fused else "")
        ckpt = ckpt != "false" or fused  # rows beyond the default one
        row = {"case": label, **r,
               "gflop_per_step": got.get("gflop"), "frac_of_matmul": got.get("frac_of_peak")}
        if off and "step_s" in off and "step_s" in r:
            row["time_vs_official"] = r["step_s"] / off["step_s"]
            row["memory_vs_official"] = r["peak_rss_mb"] / off["peak_rss_mb"]
            if off.get("flops") and r.get("flops"):
                row["gflop_vs_official"] = r["flops"] / off["flops"]
        if not ckpt:
            profiles["gageo"] = r.get("profile")
        rows.append(row)
    write_table("train_step_large", rows,
                ["case", "trainable_m", "step_s", "forward_s", "backward_s", "optimizer_s", "peak_rss_mb", "time_vs_official", "memory_vs_official",
                 "gflop_per_step", "gflop_vs_official", "frac_of_matmul", "error"],
                f"{args.size} training step, {args.image_size}², batch 1, fp32, {args.threads} threads, paper split "
                f"({machine_note()}; fp32 matmul peak {peak:.1f} GFLOP/s)"
                + ("" if official else "; official release not found, or not a large / --smoke run"))
    if profile:
        write_profile_table("train_step_large_profile", profiles,
                            f"Where the training step's time goes, {args.size} {args.image_size}²",
                            ratio_to=[("gageo", "official")])


if __name__ == "__main__":
    main()
