"""Hydra multiruns through the real entry point (subprocess, ``-m`` first, temporary sweep folder) and
``report.py`` on the result: a failing job is recorded as failed, the other jobs still run, and the report
marks it instead of dropping it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from gageo.utils.testing import tiny_dataset, tiny_overrides

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO / "src")}


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    torch.set_num_threads(1)
    return tiny_dataset(tmp_path_factory.mktemp("synthcity_tiny"))


def _sweep(args, cwd=REPO):
    return subprocess.run([sys.executable, str(REPO / "src" / "train.py"), "-m", *args], env=ENV, cwd=cwd,
                          capture_output=True, text=True, timeout=900)


def _report(folder):
    return subprocess.run([sys.executable, str(REPO / "src" / "report.py"), str(folder)], env=ENV, cwd=REPO,
                          capture_output=True, text=True, timeout=300)


def test_failing_job_is_reported_and_the_sweep_goes_on(data_root, tmp_path):
    sweep = tmp_path / "multirun"
    # job 0 fails at start-up (0 task tokens), job 1 trains (fast_dev_run) and tests
    proc = _sweep([*tiny_overrides(data_root), "debug=fdr", "model.net.num_object_tokens=0,1",
                   f"hydra.sweep.dir={sweep}"])
    assert proc.returncode != 0, "Hydra re-raises the failed job's error once every job has run"
    assert "num_object_tokens=0" in proc.stderr
    status = {p.name: json.loads((p / "status.json").read_text()) for p in sweep.iterdir() if p.is_dir()}
    assert status["0"]["status"] == "failed" and "ConfigError" in status["0"]["error"]
    assert status["1"]["status"] == "finished" and (sweep / "1" / "results.json").is_file()

    report = _report(sweep)
    assert report.returncode == 0, report.stderr
    ablation = (sweep / "report" / "ablation.md").read_text()
    assert "model.net.num_object_tokens=0" in ablation and "**FAILED**" in ablation
    assert "model.net.num_object_tokens=1" in ablation
    assert "1 of 2 runs did not finish" in report.stderr


@pytest.mark.slow
def test_task_token_ablation_sweep_then_report(data_root, tmp_path):
    sweep = tmp_path / "multirun"
    proc = _sweep(["+experiment=ablation_task_tokens", *tiny_overrides(data_root), "debug=limit",
                   "trainer.max_epochs=1", f"hydra.sweep.dir={sweep}"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs = sorted(p.name for p in sweep.iterdir() if p.is_dir() and p.name.isdigit())
    assert jobs == ["0", "1", "2"]
    report = _report(sweep)
    assert report.returncode == 0, report.stderr
    ablation = (sweep / "report" / "ablation.md").read_text()
    for option in ("task_tokens=obj1", "task_tokens=obj2", "task_tokens=obj4"):
        assert option in ablation
    assert (sweep / "report" / "ablation.png").stat().st_size > 1000
    assert (sweep / "report" / "detection.csv").is_file() and (sweep / "report" / "segmentation.md").is_file()
