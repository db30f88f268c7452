"""How fast the command lines answer ``--help``, beside ``python -c "import torch"`` in the same run.

Each command is started afresh, in turn (A B C A B C ...), ``--repeats`` times; the table gives each one's
median and minimum wall time and its median ratio to ``import torch`` (the floor any command that needed
torch would pay). The front doors import the engine only when a job runs, so ``--help`` should stay below
that floor. Prints the roofline header (``roofline.py``: CPU, flags, torch, matmul peak) first. Usage: ``python benchmarks/bench_front_door.py [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

from common import REPO_ROOT, write_table
from roofline import cpu_model, print_header

BIN = Path(sys.executable).parent


def commands() -> dict[str, list[str]]:
    cases = {
        "import torch": [sys.executable, "-c", "import torch"],
        "python src/train.py --help": [sys.executable, str(REPO_ROOT / "src" / "train.py"), "--help"],
        "python src/eval.py --help": [sys.executable, str(REPO_ROOT / "src" / "eval.py"), "--help"],
    }
    if (BIN / "gageo-train").exists():
        cases["gageo-train --help"] = [str(BIN / "gageo-train"), "--help"]
    return cases


cpu_name = cpu_model  # the former name


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    print_header(1)
    print(f"python {sys.version.split()[0]}")
    cases = commands()
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(args.repeats):
        for name, cmd in cases.items():
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True)
            times[name].append(time.perf_counter() - t0)
            if proc.returncode != 0:
                raise SystemExit(f"{name} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    floor = statistics.median(times["import torch"])
    rows = [{"case": name, "median_s": statistics.median(t), "min_s": min(t),
             "x_import_torch": statistics.median(t) / floor, "repeats": len(t)} for name, t in times.items()]
    write_table("front_door", rows, ["case", "median_s", "min_s", "x_import_torch", "repeats"],
                f"--help wall time, fresh process, median of {args.repeats}")
    return rows


if __name__ == "__main__":
    main()
