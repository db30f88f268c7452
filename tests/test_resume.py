"""Exact resume from ``last.ckpt``: a run interrupted mid-epoch and resumed ends with weights (and MoCo
queue, optimizer moments) bitwise equal to an uninterrupted run. The fast test interrupts in-process; the
slow one SIGKILLs a ``python src/train.py`` subprocess. Checkpoint writes are atomic."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from lightning.pytorch import Callback

from gageo.config import compose_config
from gageo.engine.checkpoint_io import AtomicCheckpointIO
from gageo.engine.run import train
from helpers.tiny import tiny_dataset, tiny_overrides

REPO = Path(__file__).resolve().parents[1]
STEPS_PER_EPOCH = 5


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    torch.set_num_threads(1)
    return tiny_dataset(tmp_path_factory.mktemp("synthcity_tiny"))


def _overrides(data_root):
    return [*tiny_overrides(data_root), "trainer.max_epochs=2", f"trainer.limit_train_batches={STEPS_PER_EPOCH}",
            "trainer.limit_val_batches=1", "test=false", "logger=none", "callbacks.last_checkpoint.every_n_train_steps=2",
            "trainer.accumulate_grad_batches=1", "model.scheduler.warmup_epochs=0.5"]


class StopAt(Callback):
    """Simulates a crash right after optimizer step ``step`` (after the checkpoint of that step)."""

    def __init__(self, step: int):
        self.step = step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step == self.step:
            raise RuntimeError(f"simulated crash at step {self.step}")


def _final_state(run: Path) -> dict:
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    return ckpt


def _assert_same(a: dict, b: dict):
    assert a["global_step"] == b["global_step"] and a["epoch"] == b["epoch"]
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), f"{key} differs after resume"
    opt_a, opt_b = a["optimizer_states"][0]["state"], b["optimizer_states"][0]["state"]
    for idx in opt_a:
        for name in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(opt_a[idx][name], opt_b[idx][name]), f"optimizer {name} of param {idx} differs"
    assert a["lr_schedulers"][0]["last_epoch"] == b["lr_schedulers"][0]["last_epoch"]


def test_resume_mid_epoch_is_exact(data_root, tmp_path, monkeypatch):
    full = tmp_path / "full"
    train(compose_config("train", _overrides(data_root), output_dir=full))

    crashed = tmp_path / "crashed"
    cfg = compose_config("train", _overrides(data_root), output_dir=crashed)
    import gageo.engine.run as run_module

    original = run_module.instantiate_children

    def with_crash(node, what):
        built = original(node, what)
        return built + [StopAt(3)] if what == "callbacks" else built

    monkeypatch.setattr(run_module, "instantiate_children", with_crash)
    with pytest.raises(RuntimeError, match="simulated crash at step 3"):
        train(cfg)
    monkeypatch.setattr(run_module, "instantiate_children", original)
    mid = torch.load(crashed / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert mid["global_step"] == 2 and mid["epoch"] == 0  # a mid-epoch checkpoint (step 2 of 5)

    resumed = tmp_path / "resumed"
    train(compose_config("train", [*_overrides(data_root), f"ckpt_path={crashed / 'checkpoints' / 'last.ckpt'}"],
                         output_dir=resumed))
    _assert_same(_final_state(full), _final_state(resumed))
    queue = [k for k in mid["state_dict"] if "queue" in k]
    assert queue, "the MoCo queue must be part of the checkpoint"


def test_atomic_checkpoint_io_keeps_the_previous_file_on_failure(tmp_path):
    io = AtomicCheckpointIO()
    target = tmp_path / "last.ckpt"
    io.save_checkpoint({"step": 1}, target)
    assert torch.load(target, weights_only=False) == {"step": 1}

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("disk full (simulated)")

    with pytest.raises(RuntimeError, match="disk full"):
        io.save_checkpoint({"step": 2, "bad": Unpicklable()}, target)
    assert torch.load(target, weights_only=False) == {"step": 1}  # old checkpoint intact
    assert [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]  # no temp file left behind


@pytest.mark.slow
def test_sigkill_mid_epoch_then_resume_is_bitwise_exact(data_root, tmp_path):
    """Kill -9 a training subprocess after a mid-epoch checkpoint, resume, compare with a full run."""
    base = [sys.executable, str(REPO / "src" / "train.py"), *_overrides(data_root),
            "trainer.max_epochs=3", "callbacks.last_checkpoint.every_n_train_steps=1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO / "src")}
    full, killed, resumed = tmp_path / "full", tmp_path / "killed", tmp_path / "resumed"
    subprocess.run([*base, f"hydra.run.dir={full}"], check=True, env=env, cwd=REPO, capture_output=True)

    proc = subprocess.Popen([*base, f"hydra.run.dir={killed}"], env=env, cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    last = killed / "checkpoints" / "last.ckpt"
    deadline = time.time() + 300
    try:
        while time.time() < deadline:
            if last.is_file():
                step = torch.load(last, map_location="cpu", weights_only=False)["global_step"]
                if step >= STEPS_PER_EPOCH + 2:  # inside the second epoch
                    break
            time.sleep(0.2)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    step = torch.load(last, map_location="cpu", weights_only=False)["global_step"]
    assert step % STEPS_PER_EPOCH != 0, "the kill must land mid-epoch for this test to mean anything"
    subprocess.run([*base, f"hydra.run.dir={resumed}", f"ckpt_path={last}"], check=True, env=env, cwd=REPO,
                   capture_output=True)
    _assert_same(_final_state(full), _final_state(resumed))
