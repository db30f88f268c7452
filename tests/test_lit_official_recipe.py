"""The official training recipe inside ``GAGeoLitModule``: validation computes the full criterion
(intermediate + contrastive terms) and updates the MoCo state as the official ``validate()`` does, the
training prompt type is drawn per step independently of the rank, the test phase runs in float32
without autocast, metrics accept bf16 outputs, and the schedule length follows the official floor rule."""

from __future__ import annotations

import copy

import pytest
import torch

from gageo.config import compose_config
from gageo.engine.lit_module import GAGeoLitModule
from gageo.engine.run import build_datamodule, build_lit_module, build_trainer
from gageo.engine.schedule import WarmupCosine
from helpers.tiny import tiny_dataset, tiny_overrides


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    torch.set_num_threads(1)
    return tiny_dataset(tmp_path_factory.mktemp("synthcity_tiny"))


def _cfg(data_root, tmp_path, *extra):
    return compose_config("train", [*tiny_overrides(data_root, callbacks="none"), "logger=none", *extra],
                          output_dir=tmp_path)


def test_val_loss_is_the_full_criterion_and_moco_updates_on_validation(data_root, tmp_path):
    cfg = _cfg(data_root, tmp_path, "trainer.limit_val_batches=1")
    model = build_lit_module(cfg.model)
    reference = copy.deepcopy(model)  # the same weights and MoCo state, replayed by hand below
    head = model.net.contrastive_head
    queue_size = head.queue.shape[1]
    ptr_before, queue_before = int(head.queue_ptr), head.queue.clone()
    trainer = build_trainer(cfg)
    trainer.validate(model, datamodule=build_datamodule(cfg), verbose=False)
    val_loss = float(trainer.callback_metrics["val/loss"])

    dm = build_datamodule(cfg)
    dm.setup("validate")
    reference.eval()
    total, count, seen_terms = 0.0, 0, set()
    with torch.no_grad():
        for loader in dm.val_dataloader():  # the loaders in Lightning's order, one batch each
            batch = next(iter(loader))
            inputs = reference.net_inputs(batch, "point", with_contrastive=True)
            # the official loop's EMA steps: one per batch of its loader (the training batch size), counted
            # over the epoch (tests/test_moco_validation_updates.py counts them against that loop)
            size = batch["query_image"].shape[0]
            inputs["contrastive_ema_at"] = [j for j in range(size) if (count + j) % cfg.data.batch_size == 0]
            outputs = reference.net(inputs, return_aux=True)
            losses = reference.criterion(outputs, batch)
            seen_terms |= set(losses)
            # the final terms alone give another value: the intermediate and contrastive terms count
            final_only = reference.criterion({k: v for k, v in outputs.items()
                                              if k not in ("aux_outputs", "contrastive_loss")}, batch)["loss"]
            assert float(final_only) < float(losses["loss"])
            bs = batch["query_image"].shape[0]
            total += float(losses["loss"]) * bs
            count += bs
    assert any(k.startswith("inter_") and "loss_" in k for k in seen_terms)
    assert "loss_contrastive" in seen_terms
    assert val_loss == pytest.approx(total / count, rel=1e-5)
    # the MoCo pointer advanced by one key per validation sample, and the queue holds the new keys
    assert int(head.queue_ptr) == (ptr_before + count) % queue_size
    assert not torch.equal(head.queue[:, ptr_before:ptr_before + count], queue_before[:, ptr_before:ptr_before + count])
    torch.testing.assert_close(head.queue, reference.net.contrastive_head.queue, rtol=0, atol=1e-6)


def _recorded_prompt_types(data_root, tmp_path, rank: int, monkeypatch, seed: int = 42):
    cfg = _cfg(data_root, tmp_path, f"seed={seed}", "test=false", "trainer.max_epochs=1",
               "trainer.limit_train_batches=12", "trainer.limit_val_batches=0", "trainer.accumulate_grad_batches=2")
    model = build_lit_module(cfg.model)
    monkeypatch.setattr(GAGeoLitModule, "global_rank", property(lambda self: rank))
    types = []
    original = model.net.forward

    def spy(inputs, *args, **kwargs):
        if model.training:
            types.append(inputs["prompt_type"])
        return original(inputs, *args, **kwargs)

    model.net.forward = spy
    build_trainer(cfg).fit(model, datamodule=build_datamodule(cfg))
    return types


def test_training_prompt_type_is_drawn_per_step_and_the_same_on_every_rank(data_root, tmp_path, monkeypatch):
    rank0 = _recorded_prompt_types(data_root, tmp_path / "r0", 0, monkeypatch)
    rank1 = _recorded_prompt_types(data_root, tmp_path / "r1", 1, monkeypatch)
    assert len(rank0) == 12 and rank0 == rank1  # official: random.seed(42) in every process
    assert len(set(rank0)) > 1  # a draw, not a constant
    other_seed = _recorded_prompt_types(data_root, tmp_path / "s", 0, monkeypatch, seed=7)
    assert other_seed != rank0


def test_test_phase_runs_float32_without_autocast_under_bf16_training(data_root, tmp_path):
    cfg = _cfg(data_root, tmp_path, "debug=fdr", "trainer.precision=bf16-mixed")
    model = build_lit_module(cfg.model)
    seen = []
    original = model.net.forward

    def spy(inputs, *args, **kwargs):
        out = original(inputs, *args, **kwargs)
        seen.append((model.trainer.testing, torch.is_autocast_enabled("cpu"), out["pred_boxes"].dtype,
                     out["mask_logits"].dtype))
        return out

    model.net.forward = spy
    dm = build_datamodule(cfg)
    trainer = build_trainer(cfg)
    trainer.fit(model, datamodule=dm)
    trainer.test(model, datamodule=dm, verbose=False)
    train_side = [s for s in seen if not s[0]]
    test_side = [s for s in seen if s[0]]
    assert train_side and all(s[1] for s in train_side)  # training / validation under bf16 autocast
    assert any(s[3] == torch.bfloat16 for s in train_side)
    assert test_side and all(not s[1] and s[2] == torch.float32 and s[3] == torch.float32 for s in test_side)
    assert model.test_rows and all(torch.isfinite(torch.tensor(r["metrics"]["count"])) for r in model.test_rows)


def test_test_precision_trainer_evaluates_under_autocast(data_root, tmp_path):
    cfg = _cfg(data_root, tmp_path, "debug=fdr", "trainer.precision=bf16-mixed", "model.test_precision=trainer")
    model = build_lit_module(cfg.model)
    flags = []
    original = model.net.forward
    model.net.forward = lambda inputs, *a, **k: (flags.append(torch.is_autocast_enabled("cpu")
                                                              if model.trainer.testing else None),
                                                 original(inputs, *a, **k))[1]
    dm = build_datamodule(cfg)
    trainer = build_trainer(cfg)
    trainer.fit(model, datamodule=dm)
    trainer.test(model, datamodule=dm, verbose=False)  # bf16 outputs reach the metrics: no crash
    assert [f for f in flags if f is not None] and all(f for f in flags if f is not None)
    assert model.test_rows


def test_metrics_take_bf16_outputs_and_boxes_are_float32_under_autocast():
    from gageo.metrics import GeoLocMetrics
    from gageo.models import build_gageo

    torch.manual_seed(0)
    net = build_gageo("tiny", image_size=56).eval()
    size = 56
    batch = {
        "query_image": torch.rand(2, 3, size, size), "reference_image": torch.rand(2, 3, size, size),
        "prompt_point": torch.tensor([[20.0, 30.0], [10.0, 12.0]]),
        "target_box": torch.tensor([[0.5, 0.5, 0.2, 0.3], [0.3, 0.6, 0.1, 0.1]]),
        "target_mask": (torch.rand(2, 1, size, size) > 0.5).float(),
        "camera_position": torch.tensor([[0.4, 0.6], [0.5, 0.5]]), "rotation": torch.eye(3).expand(2, 3, 3),
        "has_pose": torch.tensor([True, True]), "has_rotation": torch.tensor([True, True]),
    }
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = net({"query_image": batch["query_image"], "reference_image": batch["reference_image"],
                   "prompt_type": "point", "prompt_point": batch["prompt_point"]})
    assert out["pred_boxes"].dtype == torch.float32  # not rounded to bf16 steps before the metrics
    assert out["mask_logits"].dtype == torch.bfloat16
    metric = GeoLocMetrics(image_size=size)
    metric.update(out, batch)
    bf16_values = metric.compute()
    metric32 = GeoLocMetrics(image_size=size)
    metric32.update({k: v.float() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in out.items()},
                    batch)
    for key, value in metric32.compute().items():  # casting on update = casting before it
        torch.testing.assert_close(bf16_values[key], value, rtol=0, atol=0, equal_nan=True)


def test_schedule_length_uses_the_official_floor(data_root, tmp_path):
    """10 batches per epoch with accumulation 4: Lightning takes 3 optimizer steps per epoch (the last one
    flushes 2 batches), the official schedule counts 10 // 4 = 2 per epoch and runs on past its end."""
    lengths = {}
    for official in (True, False):
        cfg = _cfg(data_root, tmp_path / str(official), "test=false", "trainer.max_epochs=2",
                   "trainer.limit_train_batches=10", "trainer.limit_val_batches=0",
                   "trainer.accumulate_grad_batches=4", "model.scheduler.warmup_epochs=1",
                   f"model.official_schedule_length={str(official).lower()}")
        model = build_lit_module(cfg.model)
        trainer = build_trainer(cfg)
        trainer.fit(model, datamodule=build_datamodule(cfg))
        schedule = trainer.lr_scheduler_configs[0].scheduler.lr_lambdas[0]
        lengths[official] = (trainer.global_step, schedule.warmup_steps, schedule.total_steps, schedule.clamp)
    assert lengths[True] == (6, 2, 4, False)
    assert lengths[False] == (6, 3, 6, True)
    official = WarmupCosine(2, 4, clamp=False)
    assert official(4) == pytest.approx(0.0, abs=1e-12) and official(5) == pytest.approx(0.5)  # rises again


def test_each_rank_resumes_with_its_own_moco_queue(caplog):
    """Under DDP the queues differ per rank; the checkpoint keeps all of them and each rank takes its own
    back (the state dict alone holds rank 0's)."""
    from gageo.engine.lit_module import MOCO_PER_RANK_KEY
    from gageo.losses import GAGeoCriterion
    from gageo.metrics import GeoLocMetrics
    from gageo.models import build_gageo

    torch.manual_seed(0)
    model = GAGeoLitModule(build_gageo("tiny", image_size=56, contrastive_queue_size=16), GAGeoCriterion(),
                           lambda: GeoLocMetrics(image_size=56))
    head = model.net.contrastive_head
    per_rank = {"queue": torch.randn(2, *head.queue.shape), "queue_ptr": torch.tensor([[3], [7]])}
    model.on_load_checkpoint({MOCO_PER_RANK_KEY: per_rank})
    assert model._moco_per_rank is per_rank
    model.restore_rank_moco_state(per_rank, rank=1, world_size=2)
    assert torch.equal(head.queue, per_rank["queue"][1]) and int(head.queue_ptr) == 7
    model.restore_rank_moco_state(per_rank, rank=0, world_size=2)
    assert torch.equal(head.queue, per_rank["queue"][0]) and int(head.queue_ptr) == 3
    with caplog.at_level("WARNING"):
        model.restore_rank_moco_state(per_rank, rank=0, world_size=4)  # another world size: kept as loaded
    assert "MoCo queues of 2 ranks" in caplog.text and torch.equal(head.queue, per_rank["queue"][0])


def test_validation_without_masks_runs_without_the_contrastive_term(data_root, tmp_path):
    """Ground->drone triplet batches carry no masks: validation skips the contrastive term there instead of
    failing."""
    cfg = _cfg(data_root, tmp_path, "trainer.limit_val_batches=1")
    model = build_lit_module(cfg.model)
    dm = build_datamodule(cfg)
    dm.setup("validate")
    batch = next(iter(dm.val_dataloader()[0]))
    batch = {k: v for k, v in batch.items() if k not in ("prompt_mask",)}
    model.eval_loaders["val"] = list(dm.eval_loaders("validate"))[:1]
    model.val_metrics["seen__d2s"] = model.metrics_factory()
    ptr = int(model.net.contrastive_head.queue_ptr)
    model.eval()
    with torch.no_grad():
        model.validation_step(batch, 0)
    assert int(model.net.contrastive_head.queue_ptr) == ptr  # no contrastive forward, no MoCo update
    assert len(model._val_losses) == 1 and torch.isfinite(model._val_losses[0]).all()
