"""This machine's fp32 matmul throughput, the yardstick for the model's achieved FLOP/s.

Square fp32 and bf16 matmuls (1024 and 2048) timed over several repeats, each in a fresh process; prints
GFLOP/s after the roofline header (``roofline.py``, whose short peak measurement every benchmark prints).
bf16 is labelled ``emulated`` where the CPU has neither AVX512_BF16 nor AMX.

    python benchmarks/bench_matmul.py
    python benchmarks/bench_matmul.py --smoke   # 256 and 512, 2 repeats (the tests)
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_note, run_isolated, time_call, write_table  # noqa: E402
from roofline import bf16_label, print_header  # noqa: E402


def matmul_case(n: int = 2048, repeats: int = 10, dtype: str = "fp32") -> dict:
    import torch

    dt = {"fp32": torch.float32, "bf16": torch.bfloat16}[dtype]
    a = torch.randn(n, n).to(dt)
    b = torch.randn(n, n).to(dt)
    t = time_call(lambda: a @ b, repeats=repeats, warmup=3)["min_s"]
    return {"n": n, "seconds": t, "gflops": 2 * n**3 / t / 1e9}


def main() -> None:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--smoke", action="store_true", help="sizes 256 and 512, 2 repeats")
    args = parser.parse_args()
    print_header(args.threads)
    sizes, repeats = ((256, 512), 2) if args.smoke else ((1024, 2048), 10)
    rows = []
    for dtype in ("fp32", "bf16"):
        for n in sizes:
            r = run_isolated(matmul_case, threads=args.threads, n=n, repeats=repeats, dtype=dtype)
            rows.append({"case": f"{dtype} matmul {n}", **r})
        base = {r["case"].split()[-1]: r.get("gflops") for r in rows if r["case"].startswith("fp32")}
        for r in rows:
            if r["case"].startswith("bf16") and r.get("gflops") and base.get(r["case"].split()[-1]):
                r["vs_fp32"] = r["gflops"] / base[r["case"].split()[-1]]
    write_table("matmul", rows, ["case", "seconds", "gflops", "vs_fp32", "peak_rss_mb", "error"],
                f"Matmul throughput, {args.threads} threads ({machine_note()}; bf16 {bf16_label()})")


if __name__ == "__main__":
    main()
