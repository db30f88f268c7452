"""The training-step benchmark and profile scripts run on today's code (shrunk: batch 2, one timed step).

They build the network, criterion and optimizer the way the training run does, so an API change that
breaks them fails here rather than on the day someone measures; a step that fails inside the benchmark's
child process lands in its table's ``error`` column, so the table is read back and checked, not just the
exit code."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _run(script: str, *args: str, out: Path) -> str:
    env = {**os.environ, "GAGEO_BENCHMARK_DIR": str(out), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(BENCH / script), *args], env=env, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return proc.stdout


def test_bench_train_step_times_both_steps(tmp_path):
    _run("bench_train_step.py", "--steps", "1", "--rounds", "1", "--batches", "2", "--threads", "1",
         "--no-lightning", out=tmp_path)
    with open(tmp_path / "train_step.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["step"] for r in rows] == ["before", "after"], rows
    for row in rows:
        assert not row["error"] and float(row["pairs_per_s"]) > 0, row


def test_profile_train_step_accounts_for_the_step(tmp_path):
    out = _run("profile_train_step.py", "--steps", "1", "--batch", "2", "--threads", "1", "--no-ops", out=tmp_path)
    for line in ("## phases of the plain step", "## forward by module, after", "(sum of the parts)"):
        assert line in out, out[-3000:]


def test_profile_train_step_times_make_trains_loader(tmp_path):
    from gageo.synthcity import SynthCitySettings, generate

    data = tmp_path / "synthcity"
    generate(data, SynthCitySettings(cities=1, unseen_cities=1, ground_pairs_per_city=24, drone_pairs_per_city=24,
                                     unseen_pairs_per_city=12, workers=1, seed=7), progress=False)
    out = _run("profile_train_step.py", "--steps", "1", "--batch", "2", "--threads", "1", "--no-ops",
               "--impl", "after", "--data", str(data), out=tmp_path)
    assert "## make train's training loader (num_workers=0):" in out and "per batch of 2" in out, out[-3000:]


def test_bench_parallel_jobs_times_one_job_and_two_side_by_side(tmp_path):
    _run("bench_parallel_jobs.py", "--steps", "1", "--batch", "2", "--rounds", "1", "--jobs", "2", "--threads", "2",
         out=tmp_path)
    with open(tmp_path / "parallel_jobs.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["jobs"], r["threads_per_job"]) for r in rows] == [("1", "2"), ("2", "1")], rows
    for row in rows:
        assert not row["error"] and float(row["pairs_per_s"]) > 0 and 0 <= float(row["overlap"]) <= 1, row
    assert float(rows[0]["vs_single_job"]) == 1.0


def test_bench_front_door_times_help_beside_import_torch(tmp_path):
    out = _run("bench_front_door.py", "--repeats", "1", out=tmp_path)
    assert out.startswith("CPU: ")
    with open(tmp_path / "front_door.csv") as f:
        rows = {r["case"]: r for r in csv.DictReader(f)}
    assert {"import torch", "python src/train.py --help", "python src/eval.py --help"} <= set(rows)
    assert all(float(r["median_s"]) > 0 for r in rows.values())
