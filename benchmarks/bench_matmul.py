"""This machine's fp32 matmul throughput, the yardstick for the model's achieved FLOP/s.

A square fp32 matmul (2048 by default) timed over several repeats; prints GFLOP/s.

    python benchmarks/bench_matmul.py
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_note, run_isolated, time_call, write_table  # noqa: E402


def matmul_case(n: int = 2048, repeats: int = 10) -> dict:
    import torch

    a = torch.randn(n, n)
    b = torch.randn(n, n)
    t = time_call(lambda: a @ b, repeats=repeats, warmup=3)["min_s"]
    return {"n": n, "seconds": t, "gflops": 2 * n**3 / t / 1e9}


def main() -> None:
    rows = [{"case": f"fp32 matmul {n}", **run_isolated(matmul_case, threads=2, n=n)} for n in (1024, 2048)]
    write_table("matmul", rows, ["case", "seconds", "gflops", "peak_rss_mb"], f"Matmul throughput ({machine_note()})")


if __name__ == "__main__":
    main()
