"""Where the tiny preset's training step spends its time (issue 17), before and after, in one run.

Builds the step as ``bench_train_step.py`` does (tiny GAGeo, 112 px, batch 8, the three prompt types in
turn, contrastive and deep supervision on: the network and criterion of ``make train``) and prints:

1. the phases of the plain step (forward, criterion, backward, optimizer), wall time and % of the step;
2. the forward by module (inclusive wall time of each top-level part of the network, RoPE calls counted
   apart), % of the step;
3. forward + backward by module: each part's calls of one step replayed alone on the inputs it saw;
4. the ``torch.profiler`` operator table (self CPU time, % of the profiled steps), forward and backward
   operators together, and the backward by autograd node;
5. with ``--lightning``: the phases of the real ``Trainer.fit`` step (``training_step`` = forward +
   criterion + logging, backward, the optimizer part = non-finite guard + clipping + AdamW, and the loop's
   own time between batches: data fetch from an in-memory loader, hooks, logger);
6. with ``--data FOLDER``: the training loader of ``make train`` (its config, ``num_workers=0``, read
   from an existing SynthCity folder; nothing is generated) in seconds per batch, the same unit.

    python benchmarks/profile_train_step.py [--impl before,after] [--steps 6] [--lightning] [--data DIR]
"""

from __future__ import annotations

import argparse
import collections
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_train_step as bench  # noqa: E402


def _pct(part: float, whole: float) -> str:
    return f"{100.0 * part / whole:5.1f}%"


def phases(impl: str, net, steps: int, batch: int) -> dict[str, float]:
    """Median seconds per step of each phase of the plain step."""
    import copy

    import torch

    from gageo.losses import GAGeoCriterion

    net = copy.deepcopy(net).train()
    criterion = (bench.LegacyGAGeoCriterion if impl == "before" else GAGeoCriterion)()
    criterion.bind_network(net)
    opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=1e-4,
                            **({"fused": True} if impl == "after" else {}))
    data = bench.make_batch(batch)
    rows: dict[str, list[float]] = collections.defaultdict(list)
    for i in range(steps + 3):
        inputs = {**data, "prompt_type": bench.PROMPTS[i % 3], "contrastive_query_mask": data["prompt_mask"],
                  "contrastive_reference_mask": data["target_mask"]}
        t0 = time.perf_counter()
        out = net(inputs)
        t1 = time.perf_counter()
        loss = criterion(out, data)["loss"]
        t2 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t3 = time.perf_counter()
        opt.step()
        t4 = time.perf_counter()
        if i >= 3:
            for name, value in (("forward", t1 - t0), ("criterion", t2 - t1), ("backward", t3 - t2),
                                ("optimizer", t4 - t3), ("step", t4 - t0)):
                rows[name].append(value)
    return {k: statistics.median(v) for k, v in rows.items()}


def forward_by_module(net, steps: int, batch: int) -> tuple[dict[str, float], float]:
    """Inclusive forward wall time per step of the network's parts, and the mean step time."""
    import copy

    import torch

    from gageo.losses import GAGeoCriterion

    net = copy.deepcopy(net).train()
    criterion = GAGeoCriterion()
    criterion.bind_network(net)
    opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=1e-4, fused=True)
    totals: dict[str, float] = collections.defaultdict(float)
    starts: dict[int, list[float]] = collections.defaultdict(list)

    def label(name: str) -> str:
        parts = name.split(".")
        if "rope" in parts:
            return f"{parts[0]} RoPE (q and k, every attention)"
        if parts[0] == "backbone" and len(parts) > 1 and parts[1] == "decoder":
            return "backbone.decoder blocks (attention + MLP, excl. RoPE)"
        if parts[0] in ("inter_bbox_heads", "inter_mask_heads"):
            return f"{parts[0]} (deep supervision)"
        return ".".join(parts[:2]) if parts[0] == "backbone" else parts[0]

    watched = {}
    for name, module in net.named_modules():
        parts = name.split(".")
        if not name:
            continue
        if "rope" in parts and parts[-1] == "rope":
            watched[name] = module
        elif len(parts) == 1 and parts[0] not in ("backbone",):
            watched[name] = module
        elif parts[0] == "backbone" and len(parts) == 2 and parts[1] != "decoder" and parts[1] != "rope":
            watched[name] = module
        elif parts[:2] == ["backbone", "decoder"] and len(parts) == 3:
            watched[name] = module
    seen: set[int] = set()
    for name, module in watched.items():
        if id(module) in seen:  # a shared RoPE module: hooked once
            continue
        seen.add(id(module))
        key = label(name)

        def pre(mod, args, key=key):
            starts[id(mod)].append(time.perf_counter())

        def post(mod, args, out, key=key):
            totals[key] += time.perf_counter() - starts[id(mod)].pop()

        module.register_forward_pre_hook(pre)
        module.register_forward_hook(post)
    data = bench.make_batch(batch)
    wall = 0.0
    for i in range(steps + 3):
        if i == 3:
            totals.clear()
            wall = 0.0
        inputs = {**data, "prompt_type": bench.PROMPTS[i % 3], "contrastive_query_mask": data["prompt_mask"],
                  "contrastive_reference_mask": data["target_mask"]}
        t0 = time.perf_counter()
        loss = criterion(net(inputs), data)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        wall += time.perf_counter() - t0
    # the decoder blocks include their RoPE calls: report them exclusive of it
    rope = totals.get("backbone RoPE (q and k, every attention)", 0.0)
    key = "backbone.decoder blocks (attention + MLP, excl. RoPE)"
    if key in totals:
        totals[key] -= rope
    return {k: v / steps for k, v in totals.items()}, wall / steps


def replay_by_module(net, batch: int, repeats: int = 5) -> tuple[dict[str, tuple[float, int]], float]:
    """Forward + backward time per step of each part of the network, replayed on the inputs it saw.

    One real training forward records every call of the watched modules (args and kwargs); each call is
    then run again alone, forward and backward (its float inputs requiring grad, as in the step, and a
    gradient of ones on each float output), and timed (median over ``repeats``). Returns
    {part: (ms per step, calls per step)} and the median time of the whole "after" step for reference."""
    import copy

    import torch

    step, net, _ = bench.build_step("after", batch, net=net)
    watched = {"backbone.encoder": net.backbone.encoder, "prompt_encoder": net.prompt_encoder,
               "camera_head (3 calls: final + 2 layers)": net.camera_head,
               "heatmap_head (3 calls)": net.heatmap_head}
    for i, block in enumerate(net.backbone.decoder):
        watched[f"backbone.decoder[{i}] ({'frame' if i % 2 == 0 else 'global'})"] = block
    watched["mask_head"] = net.mask_head
    for k, m in net.inter_mask_heads.items():
        watched[f"inter_mask_heads[{k}]"] = m
    watched["bbox_head + inter_bbox_heads"] = net.bbox_head
    for m in net.inter_bbox_heads.values():
        watched[f"bbox_head + inter_bbox_heads#{id(m)}"] = m
    if net.contrastive_head is not None:
        watched["contrastive_head"] = net.contrastive_head
    calls: dict[str, list] = collections.defaultdict(list)
    handles = []
    for name, module in watched.items():
        def hook(mod, args, kwargs, out, name=name):
            calls[name].append((args, kwargs))
        handles.append(module.register_forward_hook(hook, with_kwargs=True))
    for i in range(3):
        step(i)
    calls.clear()
    for i in range(3):  # one step of each prompt type
        step(i)
    for h in handles:
        h.remove()

    def prepare(value):
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            return value.detach().clone().requires_grad_(value.requires_grad)
        if isinstance(value, (list, tuple)):
            return type(value)(prepare(v) for v in value)
        if isinstance(value, dict):
            return {k: prepare(v) for k, v in value.items()}
        return value

    def floats(value):
        if isinstance(value, torch.Tensor):
            return [value] if value.requires_grad else []
        if isinstance(value, (list, tuple)):
            return [t for v in value for t in floats(v)]
        if isinstance(value, dict):
            return [t for v in value.values() for t in floats(v)]
        return []

    found: dict[str, list[float]] = collections.defaultdict(list)
    counts: collections.Counter = collections.Counter()
    for name, recorded in calls.items():
        label = name.split("#")[0]
        module = copy.deepcopy(watched[name])
        for args, kwargs in recorded:
            counts[label] += 1
            times = []
            for _ in range(repeats + 1):
                a, kw = prepare(args), prepare(kwargs)
                t0 = time.perf_counter()
                outs = floats(module(*a, **kw))
                if outs:
                    torch.autograd.backward(outs, [torch.ones_like(o) for o in outs])
                times.append(time.perf_counter() - t0)
            found[label].append(statistics.median(times[1:]))
    steps = 3
    out = {k: (sum(v) / steps, counts[k] // steps) for k, v in found.items()}
    t = []
    for i in range(6):
        t0 = time.perf_counter()
        step(i)
        t.append(time.perf_counter() - t0)
    return out, statistics.median(t)


def operator_tables(impl: str, net, steps: int, batch: int, rows: int) -> None:
    import torch
    from torch.profiler import ProfilerActivity, profile

    step, _, _ = bench.build_step(impl, batch, net=net)
    for i in range(3):
        step(i)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        for i in range(steps):
            step(i)
        wall = time.perf_counter() - t0
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events) / 1e6
    print(f"\n## {impl}: operators by self CPU time ({steps} steps, {wall / steps * 1e3:.1f} ms/step under the "
          f"profiler; % of all self time)")
    print(f"{'operator':58s} {'self ms/step':>12s} {'%':>6s} {'calls/step':>10s}")
    for e in sorted(events, key=lambda e: -e.self_cpu_time_total)[:rows]:
        print(f"{e.key[:58]:58s} {e.self_cpu_time_total / 1e3 / steps:12.2f} {_pct(e.self_cpu_time_total / 1e6, total)}"
              f" {e.count / steps:10.0f}")
    calls = sum(e.count for e in events if not e.key.startswith(("autograd::", "Optimizer")))
    print(f"{'(all operator calls)':58s} {'':12s} {'':6s} {calls / steps:10.0f}")
    backward = [e for e in events if e.key.startswith("autograd::engine::evaluate_function: ")]
    bw_total = sum(e.cpu_time_total for e in backward) / 1e6
    print(f"\n## {impl}: backward by autograd node (inclusive; backward total {bw_total / steps * 1e3:.1f} ms/step)")
    for e in sorted(backward, key=lambda e: -e.cpu_time_total)[: rows // 2]:
        name = e.key.split(": ", 1)[1]
        print(f"{name[:58]:58s} {e.cpu_time_total / 1e3 / steps:12.2f} {_pct(e.cpu_time_total / 1e6, bw_total)}"
              f" {e.count / steps:10.0f}")
    del torch


def lightning_phases(impl: str, net, steps: int, batch: int) -> dict[str, float]:
    import copy
    import tempfile

    import lightning.pytorch as pl
    import torch
    from lightning.pytorch.loggers import CSVLogger

    data = bench.make_batch(batch)
    data["meta"] = {"id": [f"pair{i}" for i in range(batch)]}
    data["setup"] = ["d2s"] * batch
    warm = 3

    class Fixed(torch.utils.data.Dataset):
        def __len__(self):
            return steps + warm + 1

        def __getitem__(self, i):
            return data

    marks: list[dict[str, float]] = []

    class Marks(pl.Callback):
        def on_train_batch_start(self, *a):
            marks.append({"start": time.perf_counter()})

        def on_before_backward(self, *a):
            marks[-1]["before_backward"] = time.perf_counter()

        def on_after_backward(self, *a):
            marks[-1]["after_backward"] = time.perf_counter()

        def on_train_batch_end(self, *a):
            marks[-1]["end"] = time.perf_counter()

    module = bench._lit_module(impl, copy.deepcopy(net))
    with tempfile.TemporaryDirectory() as tmp:
        trainer = pl.Trainer(accelerator="cpu", devices=1, max_epochs=1, gradient_clip_val=1.0,
                             logger=CSVLogger(tmp, name="csv"), log_every_n_steps=5, enable_checkpointing=False,
                             enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                             limit_val_batches=0, default_root_dir=tmp, callbacks=[Marks()])
        trainer.fit(module, train_dataloaders=torch.utils.data.DataLoader(Fixed(), batch_size=None))
    rows = collections.defaultdict(list)
    for m, nxt in zip(marks[warm:-1], marks[warm + 1 :]):
        rows["training_step (forward + criterion + logging)"].append(m["before_backward"] - m["start"])
        rows["backward"].append(m["after_backward"] - m["before_backward"])
        rows["guard + clipping + AdamW"].append(m["end"] - m["after_backward"])
        rows["loop between batches (data, hooks, logger)"].append(nxt["start"] - m["end"])
        rows["step"].append(nxt["start"] - m["start"])
    return {k: statistics.median(v) for k, v in rows.items()}


def data_rate(folder: str, batches: int, batch: int) -> float:
    """Seconds per batch of ``make train``'s training loader (the composed train config, num_workers=0)."""
    import tempfile

    from omegaconf import OmegaConf

    from gageo.config import compose_config
    from gageo.data.datamodule import GeoLocDataModule

    with tempfile.TemporaryDirectory() as tmp:
        cfg = compose_config("train", [f"data.batch_size={batch}", "data.num_workers=0"], output_dir=tmp)
        kwargs = OmegaConf.to_container(cfg.data, resolve=True)
    kwargs.pop("_target_")
    kwargs["root"] = folder
    kwargs["synthcity"] = None  # read the folder as it is: never generate
    dm = GeoLocDataModule(**kwargs)
    dm.setup("fit")
    it = iter(dm.train_dataloader())
    next(it)
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    return (time.perf_counter() - t0) / batches


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--impl", default="before,after")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--rows", type=int, default=25)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--lightning", action="store_true")
    parser.add_argument("--data", default=None, help="an existing SynthCity folder (read only)")
    parser.add_argument("--no-ops", action="store_true", help="skip the operator tables")
    args = parser.parse_args()
    import torch
    from roofline import print_header

    print_header(args.threads)

    from gageo.models import build_gageo

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = build_gageo(size="tiny", image_size=112)
    impls = args.impl.split(",")
    print(f"# tiny GAGeo, 112 px, batch {args.batch}, {args.threads} threads, torch {torch.__version__}")
    found = {impl: phases(impl, net, args.steps, args.batch) for impl in impls}
    print("\n## phases of the plain step (median ms/step, % of the step)")
    print(f"{'phase':20s} " + " ".join(f"{impl:>18s}" for impl in impls))
    for name in ("forward", "criterion", "backward", "optimizer", "step"):
        print(f"{name:20s} " + " ".join(f"{found[i][name] * 1e3:9.1f} {_pct(found[i][name], found[i]['step'])}"
                                        for i in impls))
    if len(impls) == 2:
        a, b = (found[i]["step"] for i in impls)
        print(f"{impls[1]} / {impls[0]} pairs/s: {a / b:.3f}")
    by_module, wall = forward_by_module(net, args.steps, args.batch)
    print(f"\n## forward by module, after (inclusive ms/step; % of the {wall * 1e3:.0f} ms step; hooks add a little)")
    for k, v in sorted(by_module.items(), key=lambda kv: -kv[1]):
        print(f"{k:58s} {v * 1e3:8.1f} {_pct(v, wall)}")
    replayed, step_s = replay_by_module(net, args.batch)
    print(f"\n## forward + backward by module, after, replayed alone (ms per step; % of the {step_s * 1e3:.0f} ms "
          "step timed in the same process)")
    total = 0.0
    for k, (v, n) in sorted(replayed.items(), key=lambda kv: -kv[1][0]):
        total += v
        print(f"{k:58s} {v * 1e3:8.1f} {_pct(v, step_s)}  ({n} call{'s' if n != 1 else ''}/step)")
    print(f"{'(sum of the parts)':58s} {total * 1e3:8.1f} {_pct(total, step_s)}")
    print(f"{'(the rest: glue ops, criterion, optimizer, Python)':58s} {(step_s - total) * 1e3:8.1f} "
          f"{_pct(step_s - total, step_s)}")
    if not args.no_ops:
        for impl in impls:
            operator_tables(impl, net, args.steps, args.batch, args.rows)
    if args.lightning:
        lit = {impl: lightning_phases(impl, net, max(args.steps, 8), args.batch) for impl in impls}
        print("\n## the real Trainer.fit step (median ms/step, % of the step)")
        print(f"{'phase':48s} " + " ".join(f"{impl:>18s}" for impl in impls))
        for name in next(iter(lit.values())):
            print(f"{name:48s} " + " ".join(f"{lit[i][name] * 1e3:9.1f} {_pct(lit[i][name], lit[i]['step'])}"
                                            for i in impls))
    if args.data:
        s = data_rate(args.data, 20, args.batch)
        print(f"\n## make train's training loader (num_workers=0): {s * 1e3:.1f} ms per batch of {args.batch}, "
              f"paid inside every step")


if __name__ == "__main__":
    main()
