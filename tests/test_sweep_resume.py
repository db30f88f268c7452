"""An interrupted sweep resumes: a three-job Hydra multirun is SIGKILLed in the middle of job 3; rerunning
the same command with ``hydra.sweep.dir=<its folder> resume=true`` skips jobs 1-2 (left untouched),
continues job 3 from its mid-epoch ``last.ckpt`` exactly (its final weights equal those of an identical job
that was never interrupted), and ``report.py`` sees one complete sweep. A rerun with other sweep values is
refused instead of mixing two sweeps."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from gageo.engine.jobs import finished_attempt
from gageo.engine.validation import ConfigError
from helpers.tiny import tiny_dataset, tiny_overrides

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO / "src")}
STEPS_PER_EPOCH = 4


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("synthcity_tiny"))


def _command(data_root, sweep: Path, *extra: str) -> list[str]:
    # three identical jobs (the probe value changes nothing computed), so job 0 is job 2's uninterrupted twin
    return [sys.executable, str(REPO / "src" / "train.py"), "-m", *tiny_overrides(data_root),
            "+probe=a,b,c", "trainer.max_epochs=2", f"trainer.limit_train_batches={STEPS_PER_EPOCH}",
            "trainer.limit_val_batches=1", "trainer.limit_test_batches=1", "logger=none",
            "trainer.accumulate_grad_batches=1", "model.scheduler.warmup_epochs=0.5",
            "callbacks.last_checkpoint.every_n_train_steps=1", "model.test_prompts=[point]",
            f"hydra.sweep.dir={sweep}", *extra]


def _state(run: Path) -> dict:
    return torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)


def _start_and_kill_mid_epoch(data_root, sweep: Path) -> int:
    """Start the sweep, kill it once job 3 is inside its second epoch; the global step it was killed at."""
    proc = subprocess.Popen(_command(data_root, sweep), env=ENV, cwd=REPO, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    last = sweep / "2" / "checkpoints" / "last.ckpt"
    deadline = time.time() + 600
    try:
        while time.time() < deadline and proc.poll() is None:
            if last.is_file():
                try:
                    if torch.load(last, map_location="cpu", weights_only=True)["global_step"] >= STEPS_PER_EPOCH + 1:
                        break  # inside job 3's second epoch
                except Exception:  # noqa: BLE001 - caught between os.replace calls; look again
                    pass
            time.sleep(0.1)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    return torch.load(last, map_location="cpu", weights_only=True)["global_step"]


def test_killed_sweep_resumes_skipping_finished_jobs(data_root, tmp_path):
    # the set-up needs the kill inside an epoch; on a loaded machine the job can run the last steps of the
    # epoch between the poll and the kill (seen once in CI: killed at step 8 of 8), so the set-up is tried
    # again in a fresh folder, up to three times; what is checked below is unchanged
    for attempt in range(3):
        sweep = tmp_path / f"sweep{attempt}"
        killed_at = _start_and_kill_mid_epoch(data_root, sweep)
        if killed_at % STEPS_PER_EPOCH != 0 and killed_at < 2 * STEPS_PER_EPOCH:
            break
    last = sweep / "2" / "checkpoints" / "last.ckpt"
    assert killed_at % STEPS_PER_EPOCH != 0 and killed_at < 2 * STEPS_PER_EPOCH, "the kill must land mid-epoch"
    assert json.loads((sweep / "2" / "status.json").read_text())["status"] == "running"
    finished = {job: (sweep / job / "status.json").read_bytes() for job in ("0", "1")}
    results = {job: (sweep / job / "results.json").read_bytes() for job in ("0", "1")}
    assert all(b'"finished"' in status for status in finished.values())

    rerun = subprocess.run(_command(data_root, sweep, "resume=true"), env=ENV, cwd=REPO,
                           capture_output=True, text=True, timeout=900)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    log = rerun.stdout + rerun.stderr
    assert log.count("already finished with these overrides; skipped") == 2, log[-3000:]
    assert f"continuing the interrupted job from {last}" in log
    for job in ("0", "1"):  # untouched
        assert (sweep / job / "status.json").read_bytes() == finished[job]
        assert (sweep / job / "results.json").read_bytes() == results[job]

    # job 3 continued from the kill point and ended exactly where its uninterrupted twin (job 1) ended
    twin, resumed = _state(sweep / "0"), _state(sweep / "2")
    assert resumed["global_step"] == twin["global_step"] == 2 * STEPS_PER_EPOCH
    for key, value in twin["state_dict"].items():
        assert torch.equal(value, resumed["state_dict"][key]), f"{key} differs after the resumed sweep"
    rows = [json.loads((sweep / job / "results.json").read_text())["rows"] for job in ("0", "2")]
    assert rows[0] == rows[1]

    report = subprocess.run([sys.executable, str(REPO / "src" / "report.py"), str(sweep)], env=ENV, cwd=REPO,
                            capture_output=True, text=True, timeout=300)
    assert report.returncode == 0, report.stderr
    assert "did not finish" not in report.stderr
    runs = json.loads((sweep / "report" / "runs.json").read_text())["runs"]
    assert [r["status"] for r in runs] == ["finished"] * 3


def test_resume_refuses_a_folder_of_another_job(tmp_path):
    (tmp_path / "status.json").write_text(json.dumps({"status": "finished", "overrides": ["loss=full"]}))
    (tmp_path / "metrics.json").write_text(json.dumps({"val/loss": 1.5}))
    assert finished_attempt(tmp_path, ["loss=full", "resume=true"]) == {"val/loss": 1.5}
    with pytest.raises(ConfigError, match="loss=grounding"):
        finished_attempt(tmp_path, ["loss=grounding", "resume=true"])
    (tmp_path / "status.json").write_text(json.dumps({"status": "running", "overrides": ["loss=full"]}))
    assert finished_attempt(tmp_path, ["loss=full"]) is None
