"""Run every benchmark script in turn; each prints the roofline header and its tables and writes Markdown /
CSV under ``outputs/benchmarks/`` (``GAGEO_BENCHMARK_DIR``). Then the tables are concatenated into ``ALL.md``
there. ``SCRIPTS`` is every script of this folder but the helpers (``HELPERS``); the tests check that.

    python benchmarks/run_all.py            # everything (the large 518 forward takes a few minutes)
    python benchmarks/run_all.py --quick    # skip the large 518 cases; data set-up on 500 records; runtimes of tiny
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import OUT_DIR as OUT  # noqa: E402

SCRIPTS = [
    "bench_matmul.py", "bench_model.py", "bench_runtimes.py", "bench_train_step.py", "profile_train_step.py",
    "bench_dataloader.py", "bench_data_setup.py", "bench_synthcity.py", "bench_train_large.py",
    "bench_parallel_jobs.py", "bench_front_door.py", "bench_moco_ema.py", "profile_epoch.py",
    "gpu_check.py",  # on a machine without CUDA it says so and exits 0
]
HELPERS = ["common.py", "official.py", "roofline.py", "run_all.py"]  # imported by the scripts, not run alone
QUICK_ARGS = {"bench_model.py": ["--quick"], "bench_data_setup.py": ["--records", "500"],
              "bench_runtimes.py": ["--sizes", "tiny"], "profile_epoch.py": ["--epochs", "1", "--train-batches", "20"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    failed = []
    for script in SCRIPTS:
        cmd = [sys.executable, str(HERE / script), *(QUICK_ARGS.get(script, []) if args.quick else [])]
        print(f"\n=== {script} ===", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call(cmd)
        print(f"({script}: {time.perf_counter() - t0:.0f} s, exit {rc})", flush=True)
        if rc:
            failed.append(script)
    OUT.mkdir(parents=True, exist_ok=True)
    parts = [p.read_text() for p in sorted(OUT.glob("*.md")) if p.name != "ALL.md"]
    (OUT / "ALL.md").write_text("\n".join(parts))
    print(f"\nwrote {OUT / 'ALL.md'}")
    if failed:
        sys.exit(f"benchmarks that failed: {', '.join(failed)}")


if __name__ == "__main__":
    main()
