"""The DeepSpeed paper recipe, rehearsed: ``python src/train.py scale=paper trainer=deepspeed`` end to end on
CPU processes, shrunk like ``tests/test_paper_rehearsal.py`` (tiny network, a small generated SynthCity at
112 px, no loader workers, 2 processes, 8 batches per epoch, 2 epochs with 1 of warm-up, an LR log every
step).

Changed from the composed DeepSpeed config besides that shrinking: only the CPU shims, i.e. the accelerator
(``trainer.accelerator=cpu``, 2 devices), the strategy class (``gageo.engine.strategies.CPUDeepSpeedStrategy``:
Lightning's ``DeepSpeedStrategy`` less its CUDA-only checks), gloo as the process-group backend and
``DS_ACCELERATOR=cpu`` (DeepSpeed's CPU accelerator). Everything else is the official recipe: ZeRO stage 2,
bf16 weights (fp32 master copy in the sharded optimizer), bf16 buffers (the MoCo queue), accumulation 4,
clipping 1.0 inside DeepSpeed, the three LR groups on the warm-up + cosine schedule, validation with the
official loss, the best checkpoint (a DeepSpeed folder) by ``val/loss``, then the fp32 test phase on seen /
unseen x D->S / G->S x point / box / mask and the tables. Needs the optional ``deepspeed`` package (skipped
without it); the first run builds one small DeepSpeed op with the C++ compiler.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from gageo.engine.validation import cpu_supports_bf16
from gageo.utils.testing import (
    REHEARSAL_ACCUMULATION,
    REHEARSAL_BATCHES_PER_EPOCH,
    REHEARSAL_EPOCHS,
    paper_rehearsal_overrides,
    paper_result_keys,
    tiny_dataset,
)

REPO = Path(__file__).resolve().parents[1]
BATCHES_PER_EPOCH, ACCUMULATION, EPOCHS = REHEARSAL_BATCHES_PER_EPOCH, REHEARSAL_ACCUMULATION, REHEARSAL_EPOCHS
STRATEGY = "gageo.engine.strategies.CPUDeepSpeedStrategy"


@pytest.fixture(scope="module")
def rehearsal(tmp_path_factory):
    if importlib.util.find_spec("deepspeed") is None:
        pytest.skip(reason="the DeepSpeed rehearsal needs the optional deepspeed package (pip install deepspeed)")
    if not torch.distributed.is_available() or not torch.distributed.is_gloo_available():
        pytest.skip(reason="torch.distributed with gloo is not available")
    if not cpu_supports_bf16():
        pytest.skip(reason="this CPU has no native bf16 support (the DeepSpeed recipe trains bf16 weights)")
    data_root = tiny_dataset(tmp_path_factory.mktemp("synthcity_tiny"))
    run_dir = tmp_path_factory.mktemp("paper_rehearsal_deepspeed")
    overrides = [
        *paper_rehearsal_overrides(data_root, run_dir), "trainer=deepspeed",
        # the CPU shims, nothing else
        "trainer.accelerator=cpu", "trainer.devices=2", f"trainer.strategy._target_={STRATEGY}",
        "+trainer.strategy.process_group_backend=gloo",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "DS_ACCELERATOR": "cpu", "PYTHONPATH": str(REPO / "src")}
    start = time.monotonic()
    proc = subprocess.run([sys.executable, str(REPO / "src" / "train.py"), *overrides], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=1200)
    print(f"DeepSpeed paper rehearsal: {time.monotonic() - start:.1f} s")
    return proc, run_dir


def _csv_rows(run_dir: Path) -> list[dict[str, str]]:
    with open(next(run_dir.glob("csv/*/metrics.csv"))) as fh:
        return list(csv.DictReader(fh))


def _load(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=False)  # DeepSpeed's own files (our run's)


def test_the_deepspeed_run_finishes(rehearsal):
    proc, run_dir = rehearsal
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    assert "initializing deepspeed distributed: GLOBAL_RANK: 1, MEMBER: 2/2" in log
    assert json.loads((run_dir / "status.json").read_text())["status"] == "finished"


def test_it_ran_the_deepspeed_recipe(rehearsal):
    _, run_dir = rehearsal
    cfg = yaml.safe_load((run_dir / "config_resolved.yaml").read_text())
    trainer = cfg["trainer"]
    strategy = trainer["strategy"]
    assert strategy["_target_"] == STRATEGY and strategy["process_group_backend"] == "gloo"
    assert strategy["config"] == {"zero_optimization": {"stage": 2}, "bf16": {"enabled": True},
                                  "data_types": {"buffer_dtype": "bf16"}, "gradient_clipping": 1.0}
    assert trainer["precision"] == "bf16-mixed" and trainer["accumulate_grad_batches"] == ACCUMULATION
    assert trainer["gradient_clip_val"] == 1.0 and trainer["plugins"] is None
    assert cfg["seed"] == 42 and cfg["data"]["batch_size"] == 3 and cfg["data"]["prompt_draw"] == "step"
    model = cfg["model"]
    assert {k: model["optimizer"][k] for k in ("lr_backbone", "lr_new_tokens", "lr_heads", "weight_decay")} == {
        "lr_backbone": 1e-5, "lr_new_tokens": 5e-4, "lr_heads": 1e-4, "weight_decay": 1e-4}
    assert model["val_prompt"] == "point" and model["test_precision"] == "32-true"
    assert cfg["callbacks"]["model_checkpoint"]["monitor"] == "val/loss"


def test_three_lr_groups_warm_up_then_decay(rehearsal):
    _, run_dir = rehearsal
    steps_per_epoch = BATCHES_PER_EPOCH // ACCUMULATION
    total, warmup = steps_per_epoch * EPOCHS, steps_per_epoch
    peak = {"backbone": 1e-5, "new_tokens": 5e-4, "heads": 1e-4}
    logged: dict[str, dict[int, set[float]]] = {}
    for row in _csv_rows(run_dir):
        for group in peak:
            if row.get(f"lr-AdamW/{group}"):
                logged.setdefault(group, {}).setdefault(int(row["step"]), set()).add(float(row[f"lr-AdamW/{group}"]))
    assert set(logged) == set(peak)
    for group, by_step in logged.items():
        # global_step counts optimizer steps (DeepSpeed accumulates; Lightning logs per micro-batch)
        assert sorted(by_step) == list(range(total)), by_step
        for step, lrs in by_step.items():
            factor = step / warmup if step < warmup else \
                0.5 * (1 + math.cos(math.pi * (step - warmup) / (total - warmup)))
            assert len(lrs) == 1, (group, step, lrs)  # one value per optimizer step
            assert lrs.pop() == pytest.approx(peak[group] * factor, rel=1e-6, abs=1e-15), (group, step)


def test_bf16_weights_and_buffers_with_fp32_master_in_the_best_checkpoint_folder(rehearsal):
    _, run_dir = rehearsal
    val = {int(r["epoch"]): float(r["val/loss"]) for r in _csv_rows(run_dir) if r.get("val/loss")}
    assert sorted(val) == list(range(EPOCHS)) and all(math.isfinite(v) for v in val.values())
    best_epoch = min(val, key=val.get)
    best = sorted(p.name for p in (run_dir / "checkpoints").glob("best_*.ckpt"))
    assert best == [f"best_epoch{best_epoch:03d}.ckpt"], (best, val)
    folder = run_dir / "checkpoints" / best[0]
    assert folder.is_dir() and (run_dir / "checkpoints" / "last.ckpt").is_dir()  # DeepSpeed writes folders
    states = _load(folder / "checkpoint" / "mp_rank_00_model_states.pt")
    steps = (best_epoch + 1) * BATCHES_PER_EPOCH // ACCUMULATION
    assert states["global_step"] == steps and states["skipped_steps"] == 0
    module = states["module"]
    # the module trained in bf16: every floating parameter and buffer, the MoCo queue included
    assert {v.dtype for v in module.values() if v.is_floating_point()} == {torch.bfloat16}
    assert module["net.contrastive_head.queue"].dtype == torch.bfloat16
    assert module["net.contrastive_head.queue_ptr"].dtype == torch.int64
    assert "gageo_config" in states and "GeoLocDataModule" in states
    for rank in range(2):  # each rank holds its shard of the fp32 master weights and AdamW state
        optim = _load(folder / "checkpoint" / f"bf16_zero_pp_rank_{rank}_mp_rank_00_optim_states.pt")
        optim = optim["optimizer_state_dict"]
        assert optim["zero_stage"] == 2 and optim["partition_count"] == [2, 2, 2]
        assert {t.dtype for t in optim["single_partition_of_fp32_groups"]} == {torch.float32}
        adam = optim["base_optimizer_state"]
        assert [g["name"] for g in adam["param_groups"]] == ["backbone", "new_tokens", "heads"]
        for state in adam["state"].values():  # AdamW really stepped (the guard did not switch training off)
            assert float(state["step"]) == steps and state["exp_avg"].abs().sum() > 0


def test_fp32_test_phase_on_the_best_folder_writes_every_table(rehearsal):
    proc, run_dir = rehearsal
    log = proc.stdout + proc.stderr + "".join(p.read_text() for p in run_dir.glob("*.log"))
    best = next((run_dir / "checkpoints").glob("best_*.ckpt"))
    assert f"testing checkpoint {best}" in log
    assert "test phase: casting the network from ['torch.bfloat16'] to float32 (test_precision=32-true)" in log
    assert "test forward: autocast=False, weights float32, boxes float32 (test_precision=32-true)" in log
    rows = json.loads((run_dir / "results.json").read_text())["rows"]
    assert {(r["model"], r["split"], r["setup"], r["prompt"]) for r in rows} == paper_result_keys()
    for row in rows:
        assert row["metrics"]["count"] > 0 and all(math.isfinite(v) for k, v in row["metrics"].items()
                                                   if k in ("acc50", "macc", "mask_miou", "box_miou"))
    for name in ("results.md", "results.csv"):
        assert (run_dir / name).stat().st_size > 0
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert math.isfinite(metrics["train/loss_epoch"]) and metrics["train/nonfinite_steps"] == 0


def test_converted_best_folder_evaluates_in_float32(rehearsal, tmp_path):
    """The README's route to the paper's numbers from a DeepSpeed run: convert the best folder to one
    file (fp32 master weights) and evaluate it with ``src/eval.py``, which reads float32 data."""
    from lightning.pytorch.utilities.deepspeed import convert_zero_checkpoint_to_fp32_state_dict

    _, run_dir = rehearsal
    best = next((run_dir / "checkpoints").glob("best_*.ckpt"))
    converted = tmp_path / "best_fp32.ckpt"
    convert_zero_checkpoint_to_fp32_state_dict(str(best), str(converted))
    state = torch.load(converted, map_location="cpu", weights_only=True)["state_dict"]
    assert state["net.bbox_head.class_embed.weight"].dtype == torch.float32  # the fp32 master copy
    data_root = yaml.safe_load((run_dir / "config_resolved.yaml").read_text())["data"]["root"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO / "src")}
    out_dir = tmp_path / "eval"
    proc = subprocess.run([sys.executable, str(REPO / "src" / "eval.py"), f"ckpt_path={converted}",
                           f"data.root={data_root}", "trainer=cpu", "callbacks=none", "logger=none",
                           "+trainer.enable_progress_bar=false", f"hydra.run.dir={out_dir}"],
                          env=env, cwd=REPO, capture_output=True, text=True, timeout=600)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    assert "test forward: autocast=False, weights float32, boxes float32 (test_precision=32-true)" in log
    rows = json.loads((out_dir / "results.json").read_text())["rows"]
    assert {(r["model"], r["split"], r["setup"], r["prompt"]) for r in rows} == paper_result_keys()
    in_run = {(r["split"], r["setup"], r["prompt"]): r["metrics"]["count"]
              for r in json.loads((run_dir / "results.json").read_text())["rows"]}
    assert {(r["split"], r["setup"], r["prompt"]): r["metrics"]["count"] for r in rows} == in_run
