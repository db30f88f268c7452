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

from helpers.tiny import tiny_dataset, tiny_overrides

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
    proc = _sweep([*tiny_overrides(data_root), "debug=fdr", "model.net.settings.num_object_tokens=0,1",
                   f"hydra.sweep.dir={sweep}"])
    assert proc.returncode != 0, "Hydra re-raises the failed job's error once every job has run"
    assert "num_object_tokens=0" in proc.stderr
    status = {p.name: json.loads((p / "status.json").read_text()) for p in sweep.iterdir() if p.is_dir()}
    assert status["0"]["status"] == "failed" and "ConfigError" in status["0"]["error"]
    assert status["1"]["status"] == "finished" and (sweep / "1" / "results.json").is_file()

    report = _report(sweep)
    assert report.returncode == 0, report.stderr
    ablation = (sweep / "report" / "ablation.md").read_text()
    assert "model.net.settings.num_object_tokens=0" in ablation and "**FAILED**" in ablation
    assert "model.net.settings.num_object_tokens=1" in ablation
    assert "1 of 2 runs did not finish" in report.stderr


def test_parallel_launcher_runs_the_jobs_side_by_side(data_root, tmp_path):
    """``hydra/launcher=parallel`` (the README's way to use both cores of a laptop for a sweep): both jobs
    finish with their run files, their run times overlap, and report.py reads the folder as a sweep."""
    from datetime import datetime

    from gageo.extras import MissingExtraError, require

    try:  # the test command must install the extra (make setup does); say so instead of Hydra's "cannot load"
        require("parallel", "hydra/launcher=parallel")
    except MissingExtraError as err:
        pytest.fail(f"{err}; the test environment lacks it", pytrace=False)
    sweep = tmp_path / "multirun"
    proc = _sweep([*tiny_overrides(data_root), "debug=fdr", "hydra/launcher=parallel", "seed=0,1",
                   f"hydra.sweep.dir={sweep}"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    spans = []
    for job in ("0", "1"):
        status = json.loads((sweep / job / "status.json").read_text())
        assert status["status"] == "finished" and (sweep / job / "results.json").is_file(), status
        end = datetime.fromisoformat(status["time"]).timestamp()
        spans.append((end - status["seconds"], end))
    (s0, e0), (s1, e1) = spans
    assert s0 < e1 - 1 and s1 < e0 - 1, f"the jobs ran one after the other: {spans}"
    report = _report(sweep)
    assert report.returncode == 0, report.stderr
    assert "seed=0" in (sweep / "report" / "ablation.md").read_text()


SWEEPS = {
    "ablation_task_tokens": ("task_tokens", ["obj1", "obj2", "obj4"]),
    "ablation_loss": ("+loss_ablation", ["grounding", "deep_supervision", "contrastive", "full"]),
    "ablation_backbone": ("backbone", ["pi3", "vggt", "worldmirror"]),
}


@pytest.mark.slow
@pytest.mark.parametrize("experiment", list(SWEEPS))
def test_experiment_sweep_then_report(experiment, data_root, tmp_path):
    """Each experiment's own sweep, with debug limits, then report.py: one row per sweep point, finite
    metrics, and the ablation figure."""
    axis, options = SWEEPS[experiment]
    sweep = tmp_path / "multirun"
    proc = _sweep([f"+experiment={experiment}", *tiny_overrides(data_root), "debug=limit",
                   "trainer.max_epochs=1", f"hydra.sweep.dir={sweep}"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs = sorted(p.name for p in sweep.iterdir() if p.is_dir() and p.name.isdigit())
    assert jobs == [str(i) for i in range(len(options))]
    for job in jobs:
        assert json.loads((sweep / job / "status.json").read_text())["status"] == "finished"
    report = _report(sweep)
    assert report.returncode == 0, report.stderr
    ablation = (sweep / "report" / "ablation.md").read_text()
    for option in options:
        assert f"{axis}={option}" in ablation
    import csv

    header, *rows = list(csv.reader((sweep / "report" / "detection.csv").read_text().splitlines()))
    labels = {row[0] for row in rows}
    assert len(labels) == len(options), labels  # one labelled row group per sweep point
    for row in rows:  # every metric of every row is a finite number ("–" marks a missing value)
        values = [float(v) for v in row[4:]]
        assert all(v == v and abs(v) != float("inf") for v in values), row
    assert (sweep / "report" / "ablation.png").stat().st_size > 1000
    assert (sweep / "report" / "segmentation.md").is_file()


def test_zero_shot_of_a_seeded_sweeps_checkpoints_then_report(data_root, tmp_path):
    """The README's zero-shot over seeds: a training sweep over ``seed=``, then ``eval.py -m
    +experiment=zeroshot_g2d ckpt_path=<each job's best checkpoint>``, then report.py on the evaluations:
    they group by the training seed into one row with the baseline beside it."""
    train_sweep, eval_sweep = tmp_path / "train", tmp_path / "eval"
    proc = _sweep([*tiny_overrides(data_root), "debug=limit", "trainer.max_epochs=1", "trainer.limit_train_batches=1",
                   "trainer.limit_val_batches=1", "test=false", "seed=0,1",
                   f"hydra.sweep.dir={train_sweep}"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    checkpoints = [next((train_sweep / job / "checkpoints").glob("best_*.ckpt")) for job in ("0", "1")]
    proc = subprocess.run([sys.executable, str(REPO / "src" / "eval.py"), "-m", "+experiment=zeroshot_g2d",
                           "print_config=false", f"ckpt_path={','.join(map(str, checkpoints))}",
                           f"hydra.sweep.dir={eval_sweep}"], env=ENV, cwd=REPO, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = _report(eval_sweep)
    assert report.returncode == 0, report.stderr
    seeds = (eval_sweep / "report" / "zeroshot_seeds.md").read_text().splitlines()
    rows = [line for line in seeds if line.startswith("| ") and not line.startswith("| run")]
    assert [row.split(" | ")[:2] for row in rows] == [["| (defaults)", "2 of 2"], ["| mean-box baseline", "2 runs"]]
    assert "seen G→D Acc@50" in seeds[4] and " ± " in rows[0]
    runs = json.loads((eval_sweep / "report" / "runs.json").read_text())["runs"]
    assert [r["label"] for r in runs] == ["trained:seed=0", "trained:seed=1"]
