"""Shared helpers for the benchmark scripts: isolated child-process measurements and table output.

Every figure is measured in a fresh child process so that peak resident memory (``ru_maxrss``) belongs
to one configuration only, and torch's thread count is set explicitly (2 by default, this machine's
core count). Tables are printed with rich and written as Markdown and CSV under
``outputs/benchmarks/``. No benchmark is a test: nothing here asserts a timing.
"""

from __future__ import annotations

import csv
import multiprocessing as mp
import os
import resource
import statistics
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]
# where the tables go; GAGEO_BENCHMARK_DIR moves them (the smoke tests write into a temporary folder)
OUT_DIR = Path(os.environ.get("GAGEO_BENCHMARK_DIR") or REPO_ROOT / "outputs" / "benchmarks")


def _child(fn: Callable[..., dict], kwargs: dict, threads: int, queue: mp.Queue) -> None:
    try:
        import torch

        torch.set_num_threads(threads)
        result = fn(**kwargs)
        # a case that profiles itself reports the peak taken before the profiler ran (roofline.peak_rss_mb)
        result.setdefault("peak_rss_mb", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
        queue.put(("ok", result))
    except BaseException as exc:  # report, never hang the parent
        queue.put(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))


def run_isolated(fn: Callable[..., dict], threads: int = 2, timeout_s: float = 900, **kwargs: Any) -> dict:
    """Run ``fn(**kwargs)`` in a fresh spawned process; return its dict plus ``peak_rss_mb``."""
    ctx = mp.get_context("spawn")
    queue: mp.Queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(fn, kwargs, threads, queue))
    proc.start()
    try:
        status, payload = queue.get(timeout=timeout_s)
    except Exception:
        proc.kill()
        return {"error": f"timed out after {timeout_s:.0f} s"}
    proc.join()
    if status == "error":
        return {"error": payload.strip().splitlines()[0]}
    return payload


def train_autocast(precision: str):
    """The autocast context of a training step at ``precision``: ``bf16`` is what Lightning's ``bf16-mixed``
    does on a CPU (fp32 weights, AdamW state and gradients; the forward and criterion under bf16 autocast),
    the paper's training precision; ``fp32`` none."""
    import contextlib
    import functools

    import torch

    if precision == "fp32":
        return contextlib.nullcontext
    if precision == "bf16":
        return functools.partial(torch.autocast, "cpu", dtype=torch.bfloat16)
    raise ValueError(f"precision {precision!r} is not one of fp32, bf16")


def time_call(fn: Callable[[], Any], repeats: int = 3, warmup: int = 1) -> dict:
    """Median / min wall time of ``fn`` in seconds over ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "repeats": repeats}


def write_table(name: str, rows: list[dict], columns: list[str], title: str) -> None:
    """Print ``rows`` as a rich table and write ``outputs/benchmarks/<name>.{md,csv}``."""
    from rich.console import Console
    from rich.table import Table

    OUT_DIR.mkdir(parents=True, exist_ok=True)
    table = Table(title=title)
    for col in columns:
        table.add_column(col, justify="right" if col not in ("case", "size", "prompt", "note") else "left")

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return "" if v is None else str(v)

    for row in rows:
        table.add_row(*[fmt(row.get(c)) for c in columns])
    Console(width=200).print(table)
    with open(OUT_DIR / f"{name}.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({c: row.get(c) for c in columns})
    lines = [f"### {title}", "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in columns) + " |" for r in rows]
    (OUT_DIR / f"{name}.md").write_text("\n".join(lines) + "\n")


def machine_note() -> str:
    """``<CPU model>, <n> cores, torch <version>`` for table titles (``roofline.print_header`` says more)."""
    import torch
    from roofline import cpu_model, isa_limits

    # a capped run (roofline.isa_limits) says so in every table title, never passing for the full CPU
    capped = "".join(f", {k}={v}" for k, v in isa_limits().items())
    return f"{cpu_model()}, {os.cpu_count()} cores{capped}, torch {torch.__version__}"


def write_profile_table(name: str, profiles: Mapping[str, Mapping[str, Any] | None], title: str,
                        ratio_to: Sequence[tuple[str, str]] = ()) -> list[dict]:
    """Print (and write ``<name>.{md,csv}``) one row per group with ``<column>_ms`` and ``<column>_%`` for
    each profiled variant, plus ``<a>/<b>`` time ratios for each pair in ``ratio_to``; then each variant's
    top operators. Variants that are None (not measured) are left out."""
    from roofline import GROUPS

    profiles = {k: v for k, v in profiles.items() if v and "groups" in v}
    if not profiles:
        return []
    rows = []
    for group in (*GROUPS, "total"):
        row: dict[str, Any] = {"case": group}
        for col, p in profiles.items():
            ms = p["total_ms"] if group == "total" else p["groups"][group]
            row[f"{col}_ms"] = ms
            row[f"{col}_%"] = 100.0 * ms / p["total_ms"] if p["total_ms"] else None
        for a, b in ratio_to:
            if a in profiles and b in profiles and row.get(f"{b}_ms"):
                row[f"{a}/{b}"] = row[f"{a}_ms"] / row[f"{b}_ms"]
        rows.append(row)
    columns = ["case"] + [f"{c}_{u}" for c in profiles for u in ("ms", "%")]
    columns += [f"{a}/{b}" for a, b in ratio_to if a in profiles and b in profiles]
    write_table(name, rows, columns, title + " (torch.profiler self CPU time per call, by group)")
    for col, p in profiles.items():
        print(f"  top ops, {col}: " + "; ".join(f"{op} {ms:.1f} ms" for op, ms in p["top"]), flush=True)
    return rows
