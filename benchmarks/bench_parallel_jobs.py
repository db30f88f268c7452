"""Sweep throughput on this CPU: one training job using every core, against several one-core jobs at once.

A sweep on a laptop (the 3-seed loss ablation is 12 jobs) can run its jobs one after the other, each
with all the cores (Hydra's basic launcher), or side by side, each with a share of them
(``hydra/launcher=parallel``). The tiny preset's step is mostly small operators that gain little from a
second thread, so the second way may train more pairs per second in all. This script measures both in one
run: the ``make train`` training step (``bench_train_step.build_step("after")``: forward with the
contrastive masks, criterion, backward, fused AdamW, the three prompt types in turn) in fresh processes,
``--rounds`` times each way, the two ways taking turns so that a change of machine load hits both.
It times the step alone (no data loading, validation or logging: about 93 % of a laptop run's wall time
is the step). Prints pairs/s per job and in all, and the ratio against the single job.

    python benchmarks/bench_parallel_jobs.py [--jobs 2] [--threads 2] [--steps 20] [--batch 8] [--rounds 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import _child, machine_note, write_table  # noqa: E402
from roofline import print_header  # noqa: E402


def timed_steps(steps: int, batch: int, warmup: int = 3) -> dict:
    """``steps`` training steps after ``warmup``: pairs/s and the timed window (wall-clock, comparable
    across processes). Runs in a child process through ``common._child`` (threads set there)."""
    from bench_train_step import build_step

    step, _, _ = build_step("after", batch=batch)
    for i in range(warmup):
        step(i)
    start = time.time()
    for i in range(steps):
        step(warmup + i)
    end = time.time()
    return {"pairs_per_s": steps * batch / (end - start), "start": start, "end": end}


def run_side_by_side(jobs: int, threads: int, steps: int, batch: int, timeout_s: float = 1800) -> dict:
    """``jobs`` processes of ``threads`` threads each, started together; total pairs/s and how much of the
    timed windows overlapped (1.0: every job was timed while all the others ran)."""
    ctx = mp.get_context("spawn")
    queue: mp.Queue = ctx.Queue()
    kwargs = {"steps": steps, "batch": batch}
    procs = [ctx.Process(target=_child, args=(timed_steps, kwargs, threads, queue)) for _ in range(jobs)]
    for p in procs:
        p.start()
    results = []
    for _ in procs:
        status, payload = queue.get(timeout=timeout_s)
        if status == "error":
            for p in procs:
                p.kill()
            return {"error": payload.strip().splitlines()[0]}
        results.append(payload)
    for p in procs:
        p.join()
    common = min(r["end"] for r in results) - max(r["start"] for r in results)
    longest = max(r["end"] - r["start"] for r in results)
    return {"pairs_per_s": sum(r["pairs_per_s"] for r in results),
            "per_job": statistics.fmean(r["pairs_per_s"] for r in results),
            "overlap": max(common, 0.0) / longest}


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=2, help="jobs side by side")
    parser.add_argument("--threads", type=int, default=2, help="threads of the single job (the cores)")
    parser.add_argument("--steps", type=int, default=20, help="timed steps per job")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args(argv)
    print_header(args.threads)
    share = max(args.threads // args.jobs, 1)
    cases = {f"1 job x {args.threads} threads": (1, args.threads),
             f"{args.jobs} jobs x {share} thread{'s' if share > 1 else ''}": (args.jobs, share)}
    found: dict[str, list[dict]] = {name: [] for name in cases}
    for _ in range(args.rounds):
        for name, (jobs, threads) in cases.items():
            found[name].append(run_side_by_side(jobs, threads, args.steps, args.batch))
    rows = []
    single = None
    for name, (jobs, threads) in cases.items():
        runs = found[name]
        errors = [r["error"] for r in runs if "error" in r]
        row = {"case": name, "jobs": jobs, "threads_per_job": threads, "error": errors[0] if errors else ""}
        if not errors:
            row["pairs_per_s"] = statistics.median(r["pairs_per_s"] for r in runs)
            row["pairs_per_s_per_job"] = statistics.median(r["per_job"] for r in runs)
            row["overlap"] = min(r["overlap"] for r in runs)
            if jobs == 1:
                single = row["pairs_per_s"]
            if single is not None:
                row["vs_single_job"] = row["pairs_per_s"] / single
        rows.append(row)
    write_table("parallel_jobs", rows, ["case", "jobs", "threads_per_job", "pairs_per_s_per_job", "pairs_per_s",
                                        "vs_single_job", "overlap", "error"],
                f"tiny training step, batch {args.batch}, {args.steps} steps per job, median of {args.rounds} "
                f"rounds ({machine_note()})")


if __name__ == "__main__":
    main()
