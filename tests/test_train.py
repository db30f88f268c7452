"""Training through ``gageo.engine.run.train`` on a tiny generated SynthCity set with the real network,
criterion, metrics and datamodule: fast_dev_run, the training loss falls, the run folder has its
config / checkpoints / tables, and the non-finite guard skips, counts and finally stops on NaN batches."""

from __future__ import annotations

import csv
import json

import pytest
import torch

from gageo.config import compose_config
from gageo.engine.baseline import mean_target_box
from gageo.engine.nonfinite import NonFiniteError
from gageo.engine.run import build_datamodule, build_lit_module, build_trainer, train
from helpers.tiny import tiny_dataset, tiny_overrides


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    torch.set_num_threads(1)
    return tiny_dataset(tmp_path_factory.mktemp("synthcity_tiny"))


def test_fast_dev_run_writes_a_complete_run_folder(data_root, tmp_path):
    cfg = compose_config("train", [*tiny_overrides(data_root), "debug=fdr"], output_dir=tmp_path)
    metrics = train(cfg)
    assert json.loads((tmp_path / "status.json").read_text())["status"] == "finished"
    assert (tmp_path / "config_resolved.yaml").is_file()
    rows = json.loads((tmp_path / "results.json").read_text())["rows"]
    keys = {(r["model"], r["split"], r["prompt"]) for r in rows}
    for split in ("seen", "unseen"):
        assert {("GAGeo", split, p) for p in ("point", "box", "mask")} | {("mean-box", split, "-")} <= keys
    assert {r["setup"] for r in rows} == {"d2s", "g2s"}
    assert "|" in (tmp_path / "results.md").read_text() and (tmp_path / "results.csv").read_text().startswith("model,")
    assert metrics["test/seen/d2s/point/count"] > 0 and "test/unseen/g2s/baseline/acc50" in metrics
    assert torch.isfinite(torch.tensor(metrics["train/loss"]))
    _check_row_values(rows, metrics, cfg)


def _baseline_oracle(batch, mean_box, size):
    """The mean-box baseline written out: the mean training box, filled as a mask (pixel centres inside
    it), camera at the tile centre, identity rotation."""
    b = batch["reference_image"].shape[0]
    centres = (torch.arange(size, dtype=torch.float32) + 0.5) / size
    cx, cy, w, h = (float(v) for v in mean_box)
    inside_x = (centres >= cx - w / 2) & (centres <= cx + w / 2)
    inside_y = (centres >= cy - h / 2) & (centres <= cy + h / 2)
    mask = (inside_y[:, None] & inside_x[None, :]).float() * 40 - 20
    return {"pred_boxes": torch.tensor([cx, cy, w, h]).expand(b, 1, 4), "mask_logits": mask.expand(b, 1, size, size),
            "position": torch.full((b, 2), 0.5), "rotation_matrix": torch.eye(3).expand(b, 3, 3)}


def _check_row_values(rows, metrics, cfg):
    """Metric values of a fast_dev_run test phase (one batch per loader): the logged values are the rows',
    every row obeys the metric invariants, and the baseline rows equal the baseline computed here."""
    from gageo.metrics import GeoLocMetrics

    dm = build_datamodule(cfg)
    dm.setup("test")
    mean_box = torch.as_tensor(mean_target_box(dm.baseline_dataset(), seed=dm.seed), dtype=torch.float32)
    first = {name: next(iter(loader)) for name, loader in zip(dm.test_loader_names, dm.test_dataloader(), strict=True)}
    for row in rows:
        values, name = row["metrics"], f"{row['split']}/{row['setup']}"
        tag = "baseline" if row["model"] == "mean-box" else row["prompt"]
        for key in ("acc50", "acc75", "macc", "box_miou", "mask_miou", "count"):
            assert metrics[f"test/{name}/{tag}/{key}"] == pytest.approx(values[key], rel=1e-6), (row, key)
        assert values["count"] == first[name]["query_image"].shape[0]  # fast_dev_run: one batch per loader
        assert 0 <= values["acc75"] <= values["acc50"] <= 1 and 0 <= values["macc"] <= values["acc50"]
        assert 0 <= values["box_miou"] <= 1 and 0 <= values["mask_miou"] <= 1 and values["aae"] >= 0
        if row["model"] == "mean-box":
            metric = GeoLocMetrics(image_size=dm.image_size)
            metric.update(_baseline_oracle(first[name], mean_box, dm.image_size), first[name])
            for key, value in metric.compute().items():
                got = float("nan") if values[key] is None else values[key]  # results.json stores NaN as null
                assert got == pytest.approx(value, rel=1e-9, abs=1e-12, nan_ok=True), (name, key)


def test_training_loss_falls(data_root, tmp_path):
    cfg = compose_config("train", [*tiny_overrides(data_root, callbacks="none"), "debug=overfit",
                                   "trainer.max_epochs=24", "trainer.overfit_batches=2",
                                   "model.scheduler.warmup_epochs=0", "logger=csv"], output_dir=tmp_path)
    train(cfg)
    with open(next(tmp_path.glob("csv/*/metrics.csv"))) as fh:
        losses = [float(r["train/loss_epoch"]) for r in csv.DictReader(fh) if r.get("train/loss_epoch")]
    assert len(losses) == 24
    assert sum(losses[-3:]) / 3 < 0.8 * sum(losses[:3]) / 3, losses


class PoisonBatches:
    """Training collate wrapper that turns the query images of chosen batches into NaN."""

    def __init__(self, collate, poisoned: set[int]):
        self.collate, self.poisoned, self.calls = collate, poisoned, 0

    def __call__(self, samples):
        batch = self.collate(samples)
        if self.calls in self.poisoned:
            batch["query_image"] = torch.full_like(batch["query_image"], float("nan"))
        self.calls += 1
        return batch


def _fit_with_poison(data_root, tmp_path, poisoned, extra=()):
    cfg = compose_config("train", [*tiny_overrides(data_root, callbacks="none"), "debug=limit", "trainer.max_epochs=1",
                                   "trainer.limit_train_batches=6", "trainer.limit_val_batches=0",
                                   "logger=none", "model.max_consecutive_nonfinite=3", *extra],
                         output_dir=tmp_path)
    torch.manual_seed(0)
    dm = build_datamodule(cfg)
    model = build_lit_module(cfg.model)
    original = dm.train_dataloader

    def poisoned_loader():
        loader = original()
        loader.collate_fn = PoisonBatches(loader.collate_fn, poisoned)
        return loader

    dm.train_dataloader = poisoned_loader
    trainer = build_trainer(cfg)
    return model, trainer, dm


def test_nonfinite_input_skips_the_step_and_counts_it(data_root, tmp_path):
    model, trainer, dm = _fit_with_poison(data_root, tmp_path, {1, 2})
    trainer.fit(model, datamodule=dm)
    assert model.nonfinite.total == 2 and model.nonfinite.consecutive == 0
    assert trainer.global_step == 6  # skipped steps still count as steps of the schedule
    for name, p in model.net.named_parameters():
        assert torch.isfinite(p).all(), f"{name} became non-finite"


def test_nonfinite_loss_skips_the_step(data_root, tmp_path):
    model, trainer, dm = _fit_with_poison(data_root, tmp_path, set(), extra=["trainer.limit_train_batches=3"])
    criterion, calls = model.criterion, {"n": 0}

    class NaNOnSecondCall(torch.nn.Module):
        uses_contrastive = criterion.uses_contrastive

        def forward(self, outputs, batch):
            losses = criterion(outputs, batch)
            calls["n"] += 1
            if calls["n"] == 2:
                losses["loss"] = losses["loss"] * float("nan")
            return losses

    model.criterion = NaNOnSecondCall()
    trainer.fit(model, datamodule=dm)
    assert model.nonfinite.total == 1 and trainer.global_step == 3
    assert all(torch.isfinite(p).all() for p in model.net.parameters())


def test_too_many_nonfinite_steps_stop_with_sample_ids(data_root, tmp_path):
    model, trainer, dm = _fit_with_poison(data_root, tmp_path, {0, 1, 2, 3, 4, 5})
    with pytest.raises(NonFiniteError, match=r"3 consecutive training steps had a non-finite input.*Sample ids"):
        trainer.fit(model, datamodule=dm)
    assert model.nonfinite.total == 3


def test_nonfinite_gradient_skips_the_update(data_root, tmp_path):
    model, trainer, dm = _fit_with_poison(data_root, tmp_path, set(), extra=["trainer.limit_train_batches=2"])
    param = next(p for p in model.net.parameters() if p.requires_grad)
    calls = {"n": 0}

    def nan_on_first(grad):
        calls["n"] += 1
        return torch.full_like(grad, float("nan")) if calls["n"] == 1 else grad

    param.register_hook(nan_on_first)
    start = param.detach().clone()
    snapshots = []
    from lightning.pytorch import Callback

    class Record(Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            snapshots.append(param.detach().clone())

    trainer.callbacks.append(Record())
    trainer.fit(model, datamodule=dm)
    assert model.nonfinite.total == 1
    assert torch.equal(snapshots[0], start), "the step with a NaN gradient must not change the weights"
    assert not torch.equal(snapshots[1], start) and torch.isfinite(snapshots[1]).all()


@pytest.mark.slow
def test_ddp_training_and_evaluation_equal_single_process_evaluation(data_root, tmp_path):
    """`trainer=ddp` on a CPU-only machine: two gloo processes train a few steps and test the checkpoint;
    every test metric equals a single-process `src/eval.py` of the same checkpoint.

    Both sides evaluate one sample per forward with one thread, so each sample's outputs are bitwise the
    same; what may differ is the order of the float64 sums across the two shards (relative 1e-12). Counts
    are compared exactly: a padded sharding (Lightning's default) would evaluate repeated samples."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(repo / "src")}
    common = [*tiny_overrides(data_root, batch_size=2), "data.eval_batch_size=1"]
    ddp_dir, single_dir = tmp_path / "ddp", tmp_path / "single"
    proc = subprocess.run([sys.executable, str(repo / "src" / "train.py"), *common,
                           "trainer=ddp", "trainer.devices=2", "trainer.accelerator=cpu", "trainer.max_epochs=1",
                           "++trainer.limit_train_batches=3", "++trainer.limit_val_batches=2",
                           "+callbacks.learning_curve._target_=gageo.viz.learning_curve.LearningCurveCallback",
                           "+callbacks.learning_curve.dirpath=${paths.output_dir}",
                           f"hydra.run.dir={ddp_dir}"], env=env, cwd=repo, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "distributed_backend=gloo" in proc.stderr + proc.stdout
    # the learning curve's trivial levels are reduced over both ranks (a collective every rank joins) and
    # written once, by rank 0
    with open(ddp_dir / "learning_curve.csv") as fh:
        curve = list(csv.DictReader(fh))
    assert curve and all(float(r["identity_rot_err"]) > 1.0 and float(r["tile_centre_pos_err"]) > 1.0 for r in curve)
    assert len({r["loader"] for r in curve}) == len(curve)  # one validation, one row per loader
    assert json.loads((ddp_dir / "status.json").read_text())["status"] == "finished"
    checkpoints = sorted(p for p in (ddp_dir / "checkpoints").glob("*.ckpt") if p.name != "last.ckpt")
    assert len(checkpoints) == 1, checkpoints  # one epoch: the tested (best) checkpoint

    proc = subprocess.run([sys.executable, str(repo / "src" / "eval.py"), f"ckpt_path={checkpoints[0]}",
                           f"data.root={Path(data_root).as_posix()}", "data.eval_batch_size=1", "trainer=cpu",
                           "callbacks=none", "logger=none", "+trainer.enable_progress_bar=false",
                           f"hydra.run.dir={single_dir}"], env=env, cwd=repo, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]

    def rows(folder):
        table = json.loads((folder / "results.json").read_text())["rows"]
        return {(r["model"], r["split"], r["setup"], r["prompt"]): r["metrics"] for r in table}

    ddp, single = rows(ddp_dir), rows(single_dir)
    assert set(ddp) == set(single) and len(ddp) >= 16  # seen / unseen x d2s / g2s x 3 prompts + baseline
    for key, expected in single.items():
        got = ddp[key]
        assert set(got) == set(expected), key
        for name, value in expected.items():
            if name == "count" or name.endswith("/count"):
                assert got[name] == value, (key, name, got[name], value)
            else:
                assert got[name] == pytest.approx(value, rel=1e-12, abs=1e-12, nan_ok=True), (key, name)
    # the counts are the whole test splits, each sample once
    dm = build_datamodule(compose_config("train", tiny_overrides(data_root), output_dir=tmp_path / "dm"))
    dm.setup("test")
    sizes = {name: len(loader.dataset) for name, loader in zip(dm.test_loader_names, dm.test_dataloader())}
    assert any(n % 2 == 1 for n in sizes.values()), sizes  # uneven shards: padding would repeat a sample
    for (_model, split, setup, prompt), metrics in single.items():
        assert metrics["count"] == sizes[f"{split}/{setup}"], (split, setup, prompt)


def test_warmup_cosine_schedule_per_optimizer_step():
    from gageo.engine.schedule import WarmupCosine

    f = WarmupCosine(warmup_steps=10, total_steps=110)
    assert f(0) == 0.0 and f(5) == pytest.approx(0.5) and f(10) == pytest.approx(1.0)
    assert f(60) == pytest.approx(0.5) and f(110) == pytest.approx(0.0) and f(200) == 0.0
    assert all(f(s) >= f(s + 1) for s in range(10, 110))


def test_optimizer_groups_and_schedule_length(data_root, tmp_path):
    """AdamW with the three official LR groups; the schedule spans the true number of optimizer steps
    (epochs x batches / accumulation), with warm-up measured in epochs of those steps."""
    cfg = compose_config("train", [*tiny_overrides(data_root, callbacks="none"), "logger=none", "test=false",
                                   "trainer.max_epochs=2", "trainer.limit_train_batches=4", "trainer.limit_val_batches=0",
                                   "trainer.accumulate_grad_batches=2", "model.scheduler.warmup_epochs=1",
                                   "model.optimizer.lr_backbone=1e-3", "model.optimizer.lr_new_tokens=2e-3",
                                   "model.optimizer.lr_heads=3e-3"], output_dir=tmp_path)
    dm = build_datamodule(cfg)
    model = build_lit_module(cfg.model)
    trainer = build_trainer(cfg)
    trainer.fit(model, datamodule=dm)
    optimizer = trainer.optimizers[0]
    assert isinstance(optimizer, torch.optim.AdamW)
    groups = {g["name"]: g for g in optimizer.param_groups}
    assert set(groups) == {"backbone", "new_tokens", "heads"}
    assert {k: g["initial_lr"] for k, g in groups.items()} == {"backbone": 1e-3, "new_tokens": 2e-3, "heads": 3e-3}
    assert all(g["weight_decay"] == 1e-4 for g in groups.values())
    scheduler = trainer.lr_scheduler_configs[0].scheduler
    assert trainer.global_step == 4  # 2 epochs x 4 batches / accumulation 2
    assert scheduler.lr_lambdas[0].total_steps == 4 and scheduler.lr_lambdas[0].warmup_steps == 2
    assert groups["heads"]["lr"] == pytest.approx(0.0)  # cosine reached 0 at the last step


def test_contrastive_masks_only_when_the_criterion_uses_them(data_root, tmp_path):
    seen = []
    for loss in ("full", "deep_supervision"):
        cfg = compose_config("train", [*tiny_overrides(data_root, callbacks="none"), f"+loss_ablation={loss}",
                                       "debug=fdr"], output_dir=tmp_path / loss)
        model = build_lit_module(cfg.model)
        forward, training_step, step_batch = model.net.forward, model.training_step, {}

        def step_spy(batch, batch_idx, _step=training_step, _store=step_batch):
            _store["batch"] = batch
            return _step(batch, batch_idx)

        def spy(inputs, *args, _forward=forward, _model=model, _loss=loss, _store=step_batch, **kwargs):
            if _model.training:
                has = "contrastive_query_mask" in inputs and "contrastive_reference_mask" in inputs
                seen.append((_loss, has))
                if has:  # the query's MoCo mask is the prompt mask (query pixels), not the target mask
                    batch = _store["batch"]
                    assert inputs["contrastive_query_mask"] is batch["prompt_mask"]
                    assert inputs["contrastive_reference_mask"] is batch["target_mask"]
                    assert not torch.equal(inputs["contrastive_reference_mask"], inputs["contrastive_query_mask"])
            return _forward(inputs, *args, **kwargs)

        model.net.forward = spy
        model.training_step = step_spy
        trainer = build_trainer(cfg)
        trainer.fit(model, datamodule=build_datamodule(cfg))
    assert ("full", True) in seen and ("deep_supervision", False) in seen
    assert ("full", False) not in seen and ("deep_supervision", True) not in seen


def test_in_place_compile_keeps_state_dict_keys(tmp_path):
    cfg = compose_config("train", ["model.compile=true"], output_dir=tmp_path)
    model = build_lit_module(cfg.model)
    keys = list(model.state_dict())
    model.net.compile()  # what setup("fit") does with model.compile=true (compilation itself is lazy)
    assert list(model.state_dict()) == keys and not any("_orig_mod" in k for k in keys)


def test_configured_weights_are_loaded(tmp_path):
    """model.weights.encoder: the encoder part of a weights file fills backbone.encoder strictly."""
    from safetensors.torch import save_file

    from gageo.models import build_gageo

    torch.manual_seed(1)
    source = build_gageo("tiny")
    path = tmp_path / "weights.safetensors"
    save_file({k: v.contiguous() for k, v in source.state_dict().items()}, str(path))
    torch.manual_seed(2)
    cfg = compose_config("train", [f"model.weights.encoder={path}"], output_dir=tmp_path)
    model = build_lit_module(cfg.model)
    loaded = model.net.state_dict()
    encoder_keys = [k for k in loaded if k.startswith("backbone.encoder.")]
    assert encoder_keys
    assert all(torch.equal(loaded[k], source.state_dict()[k]) for k in encoder_keys)
    other = next(k for k in loaded if k.startswith("bbox_head."))
    assert not torch.equal(loaded[other], source.state_dict()[other])  # only the encoder was loaded
