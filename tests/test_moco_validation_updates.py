"""A validation epoch makes as many MoCo updates as the official ``validate()`` over the same samples:
one EMA step of the key encoder per batch of the official loader (whose batch size is the training batch
size, ``train.py:533-541``) and one enqueued key per sample, counted across our per-setup loaders; Lightning's
sanity check makes none (the official loop has no sanity check). ``val_moco_updates=per_batch`` is one step
per batch of ours."""

from __future__ import annotations

import math

import pytest
import torch
from torch.utils.data import ConcatDataset, DataLoader

from gageo.config import compose_config
from gageo.engine.moco_validation import ValidationMoCoSchedule
from gageo.engine.run import build_datamodule, build_lit_module, build_trainer
from helpers.tiny import tiny_dataset, tiny_overrides

BATCH, EVAL_BATCH = 3, 8  # the paper's per-GPU batch and cmaloc's eval_batch_size


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    torch.set_num_threads(1)
    return tiny_dataset(tmp_path_factory.mktemp("synthcity_tiny"))


def _cfg(data_root, tmp_path, *extra):
    # validation reads the tiny dataset's test split (both setups, 14 samples; its val split has 3)
    overrides = [*tiny_overrides(data_root, batch_size=BATCH, callbacks="none"), f"data.eval_batch_size={EVAL_BATCH}",
                 "data.val_splits.seen=test", "logger=none", *extra]
    return compose_config("train", overrides, output_dir=tmp_path)


def _count_moco(head, events: list) -> None:
    """Record (training?, 'ema') for each EMA step and (training?, n) for each enqueue of n keys."""
    ema, enqueue = head._momentum_update, head._enqueue

    def counted_ema():
        events.append((head.training, "ema"))
        return ema()

    def counted_enqueue(keys):
        events.append((head.training, int(keys.shape[0])))
        return enqueue(keys)

    head._momentum_update, head._enqueue = counted_ema, counted_enqueue


def _official_loop_counts(cfg) -> tuple[int, int, int]:
    """(EMA steps, keys, our batches): the official validate() over the same validation samples, one loader
    of all of them at the training batch size, one forward (one EMA step, one enqueue) per batch."""
    dm = build_datamodule(cfg)
    dm.setup("validate")
    datasets = [dataset for _, dataset in dm._eval_sets("validate").values()]
    official = DataLoader(ConcatDataset(datasets), batch_size=cfg.data.batch_size, collate_fn=lambda b: len(b))
    steps = keys = 0
    for size in official:
        steps += 1
        keys += size
    ours = sum(len(loader) for loader in dm.val_dataloader())
    return steps, keys, ours


def test_schedule_steps_once_per_official_batch_across_loaders():
    schedule = ValidationMoCoSchedule("official", batch_size=3)
    # two loaders of 11 and 5 samples at batch 8: official batches start at samples 0, 3, 6, ..., 15
    got = [schedule.inputs(n)["contrastive_ema_at"] for n in (8, 3, 5)]
    assert got == [[0, 3, 6], [1], [1, 4]]
    assert sum(map(len, got)) == math.ceil(16 / 3)
    schedule.reset()
    assert schedule.inputs(2)["contrastive_ema_at"] == [0]
    assert schedule.inputs(4, sanity_checking=True) == {"contrastive_update": False}
    assert ValidationMoCoSchedule("per_batch", 3).inputs(8) == {}
    unknown = ValidationMoCoSchedule("official")  # no batch size configured: the data module's, else per batch
    assert unknown.inputs(8) == {}
    unknown.reset(batch_size=3)
    assert unknown.inputs(8) == {"contrastive_ema_at": [0, 3, 6]}
    with pytest.raises(ValueError, match="val_moco_updates"):
        ValidationMoCoSchedule("every_batch", 3)


def test_validation_epoch_makes_the_official_number_of_moco_updates(data_root, tmp_path):
    cfg = _cfg(data_root, tmp_path)
    steps, keys, ours = _official_loop_counts(cfg)
    assert steps != ours  # the loaders differ (batch 8 per setup vs 3 over all), so the count is not trivial
    model = build_lit_module(cfg.model)
    head = model.net.contrastive_head
    events: list = []
    _count_moco(head, events)
    ptr = int(head.queue_ptr)
    build_trainer(cfg).validate(model, datamodule=build_datamodule(cfg), verbose=False)
    assert sum(1 for _, e in events if e == "ema") == steps
    assert sum(e for _, e in events if e != "ema") == keys
    assert int(head.queue_ptr) == (ptr + keys) % head.queue.shape[1]


def test_per_batch_steps_once_per_batch_of_ours(data_root, tmp_path):
    cfg = _cfg(data_root, tmp_path, "model.val_moco_updates=per_batch")
    _, keys, ours = _official_loop_counts(cfg)
    model = build_lit_module(cfg.model)
    events: list = []
    _count_moco(model.net.contrastive_head, events)
    build_trainer(cfg).validate(model, datamodule=build_datamodule(cfg), verbose=False)
    assert sum(1 for _, e in events if e == "ema") == ours
    assert sum(e for _, e in events if e != "ema") == keys


def test_fit_with_a_sanity_check_makes_the_official_validation_updates(data_root, tmp_path):
    # Lightning's default num_sanity_val_steps is 2 (ours: 0); the official loop has no sanity check, so
    # whatever it is set to, a fit's validation makes the official epoch's updates and no more
    cfg = _cfg(data_root, tmp_path, "trainer.num_sanity_val_steps=2", "trainer.max_epochs=1",
               "trainer.limit_train_batches=2", "test=false")
    steps, keys, _ = _official_loop_counts(cfg)
    model = build_lit_module(cfg.model)
    head = model.net.contrastive_head
    events: list = []
    _count_moco(head, events)
    queue_before = head.queue.clone()
    sanity_state: dict = {}
    original = model.on_validation_epoch_end

    def record_after_sanity():
        if model.trainer.sanity_checking:
            sanity_state["queue"] = head.queue.clone()
            sanity_state["events"] = list(events)
        return original()

    model.on_validation_epoch_end = record_after_sanity
    build_trainer(cfg).fit(model, datamodule=build_datamodule(cfg))
    assert sanity_state["events"] == [] and torch.equal(sanity_state["queue"], queue_before)
    validation = [e for training, e in events if not training]
    assert sum(1 for e in validation if e == "ema") == steps
    assert sum(e for e in validation if e != "ema") == keys
    assert sum(1 for training, e in events if training and e == "ema") == 2  # one per training step
