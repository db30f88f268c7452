"""Gradients are freed right after each optimizer step (``gageo.engine.gradient_release``), and every update
stays the one Lightning's own order (zero_grad just before the next window's backward) gives: a tiny run
with gradient accumulation, its weights and AdamW state compared bit for bit with the same run without the
release. The paper-scale step against the official loop (``test_official_training_step.py``) runs through
the same module on every strategy."""

from __future__ import annotations

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.callbacks import Callback

from gageo.config import compose_config
from gageo.engine.lit_module import GAGeoLitModule
from gageo.engine.run import train
from helpers.tiny import tiny_dataset, tiny_overrides

ACCUMULATION, OPTIMIZER_STEPS = 2, 3


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    torch.set_num_threads(1)
    return tiny_dataset(tmp_path_factory.mktemp("synthcity_tiny"))


class GradientsAtBatchEnd(Callback):
    """After each micro-batch: whether the step's window ended, and how many trainable gradients are held."""

    def __init__(self):
        self.seen: list[tuple[bool, int, int]] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        window_ended = (batch_idx + 1) % ACCUMULATION == 0
        trainable = [p for p in pl_module.parameters() if p.requires_grad]
        self.seen.append((window_ended, sum(p.grad is not None for p in trainable), len(trainable)))


def _run(data_root, out, callbacks=()):
    overrides = [*tiny_overrides(data_root), "trainer.max_epochs=1",
                 f"trainer.limit_train_batches={ACCUMULATION * OPTIMIZER_STEPS}", "trainer.limit_val_batches=1",
                 f"trainer.accumulate_grad_batches={ACCUMULATION}", "test=false", "logger=none",
                 "callbacks.last_checkpoint.every_n_train_steps=1", "model.scheduler.warmup_epochs=0.5"]
    train(compose_config("train", overrides, output_dir=out), extra_callbacks=list(callbacks))
    return torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)


def test_gradients_are_freed_after_each_step_and_every_update_is_unchanged(data_root, tmp_path, monkeypatch):
    seen = GradientsAtBatchEnd()
    released = _run(data_root, tmp_path / "released", [seen])
    assert released["global_step"] == OPTIMIZER_STEPS
    assert len(seen.seen) == ACCUMULATION * OPTIMIZER_STEPS
    for window_ended, held, trainable in seen.seen:
        # inside a window the accumulated gradients are kept (parts this prompt type leaves unused have
        # none); after its step none is left
        assert (held == 0) if window_ended else (0 < held <= trainable), (window_ended, held, trainable)

    # the same run in Lightning's own order: gradients kept until the next window's zero_grad
    monkeypatch.setattr(GAGeoLitModule, "optimizer_step", pl.LightningModule.optimizer_step)
    kept_seen = GradientsAtBatchEnd()
    kept = _run(data_root, tmp_path / "kept", [kept_seen])
    assert all(held > 0 for _, held, _ in kept_seen.seen)  # the patch took effect
    assert kept["global_step"] == OPTIMIZER_STEPS
    for key, value in released["state_dict"].items():
        assert torch.equal(value, kept["state_dict"][key]), f"{key} differs"
    state_a, state_b = released["optimizer_states"][0]["state"], kept["optimizer_states"][0]["state"]
    assert state_a.keys() == state_b.keys() and state_a
    for idx in state_a:
        for name in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(state_a[idx][name], state_b[idx][name]), f"AdamW {name} of parameter {idx} differs"
