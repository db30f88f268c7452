"""Paper scale, rehearsed: ``python src/train.py scale=paper`` end to end, shrunk only where this machine
cannot run the real thing.

Changed from the composed paper config: the network size (``size=tiny``), the data (a small generated
SynthCity folder at 112 px instead of CMA-Loc at 518 px, no loader workers), the accelerator (2 CPU
processes with gloo instead of 8 GPUs with NCCL), a few batches per epoch, 2 epochs (warm-up shrunk with
them from 5 of 30 to 1 of 2, so the schedule still has both phases) and an LR log every step (the paper's
5-step interval is longer than this run). Everything else is the paper's: bf16-mixed autocast, DDP
with per-rank buffers, accumulation 4, linear warm-up then cosine, the three LR groups, clipping 1.0,
validation with the official loss (point prompts, intermediate + contrastive terms), the best
checkpoint by the rank-reduced ``val/loss``, the fp32 test phase on seen / unseen x D->S / G->S x point /
box / mask beside the mean-box baseline, and the tables written.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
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


@pytest.fixture(scope="module")
def rehearsal(tmp_path_factory):
    if not torch.distributed.is_available() or not torch.distributed.is_gloo_available():
        pytest.skip(reason="torch.distributed with gloo is not available")
    if not cpu_supports_bf16():
        pytest.skip(reason="this CPU has no native bf16 support (the paper recipe trains in bf16-mixed)")
    data_root = tiny_dataset(tmp_path_factory.mktemp("synthcity_tiny"))
    run_dir = tmp_path_factory.mktemp("paper_rehearsal")
    overrides = paper_rehearsal_overrides(data_root, run_dir)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO / "src")}
    proc = subprocess.run([sys.executable, str(REPO / "src" / "train.py"), *overrides], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=900)
    return proc, run_dir


def _csv_rows(run_dir: Path) -> list[dict[str, str]]:
    with open(next(run_dir.glob("csv/*/metrics.csv"))) as fh:
        return list(csv.DictReader(fh))


def test_the_paper_run_finishes(rehearsal):
    proc, run_dir = rehearsal
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]  # today's main: TypeError: Got unsupported ScalarType BFloat16
    assert "distributed_backend=gloo" in log
    assert json.loads((run_dir / "status.json").read_text())["status"] == "finished"


def test_it_ran_the_paper_recipe(rehearsal):
    _, run_dir = rehearsal
    cfg = yaml.safe_load((run_dir / "config_resolved.yaml").read_text())
    trainer = cfg["trainer"]
    assert trainer["precision"] == "bf16-mixed" and trainer["accumulate_grad_batches"] == ACCUMULATION
    assert trainer["gradient_clip_val"] == 1.0 and trainer["gradient_clip_algorithm"] == "norm"
    assert trainer["strategy"]["_target_"].endswith("DDPStrategy") and trainer["strategy"]["broadcast_buffers"] is False
    assert cfg["seed"] == 42 and cfg["data"]["batch_size"] == 3 and cfg["data"]["prompt_draw"] == "step"
    assert cfg["data"]["val_style"] == "crossview" and cfg["data"]["style"] == "eval"
    model = cfg["model"]
    assert {k: model["optimizer"][k] for k in ("lr_backbone", "lr_new_tokens", "lr_heads", "weight_decay")} == {
        "lr_backbone": 1e-5, "lr_new_tokens": 5e-4, "lr_heads": 1e-4, "weight_decay": 1e-4}
    assert model["val_prompt"] == "point" and model["test_precision"] == "32-true"
    assert model["net"]["supervision_layers"] and model["net"]["contrastive"] is not False
    assert cfg["callbacks"]["model_checkpoint"]["monitor"] == "val/loss"
    assert cfg["callbacks"]["model_checkpoint"]["mode"] == "min"


def test_three_lr_groups_warm_up_then_decay(rehearsal):
    _, run_dir = rehearsal
    steps_per_epoch = BATCHES_PER_EPOCH // ACCUMULATION
    total, warmup = steps_per_epoch * EPOCHS, steps_per_epoch  # warm-up 1 of 2 epochs
    peak = {"backbone": 1e-5, "new_tokens": 5e-4, "heads": 1e-4}
    logged = {}
    for row in _csv_rows(run_dir):
        for group in peak:
            if row.get(f"lr-AdamW/{group}"):
                logged.setdefault(group, {})[int(row["step"])] = float(row[f"lr-AdamW/{group}"])
    assert set(logged) == set(peak)
    for group, by_step in logged.items():
        assert sorted(by_step) == list(range(total)), by_step
        for step, lr in by_step.items():
            if step < warmup:
                factor = step / warmup
            else:
                factor = 0.5 * (1 + math.cos(math.pi * (step - warmup) / (total - warmup)))
            assert lr == pytest.approx(peak[group] * factor, rel=1e-6, abs=1e-15), (group, step)


def test_validation_loss_picks_the_best_checkpoint(rehearsal):
    _, run_dir = rehearsal
    val = {int(r["epoch"]): float(r["val/loss"]) for r in _csv_rows(run_dir) if r.get("val/loss")}
    assert sorted(val) == list(range(EPOCHS)) and all(math.isfinite(v) for v in val.values())
    best_epoch = min(val, key=val.get)
    best = sorted(p.name for p in (run_dir / "checkpoints").glob("best_*.ckpt"))
    assert best == [f"best_epoch{best_epoch:03d}.ckpt"], (best, val)
    assert (run_dir / "checkpoints" / "last.ckpt").is_file()
    checkpoint = torch.load(run_dir / "checkpoints" / best[0], map_location="cpu", weights_only=True)
    assert checkpoint["global_step"] == (best_epoch + 1) * BATCHES_PER_EPOCH // ACCUMULATION
    assert all(v.dtype != torch.bfloat16 for v in checkpoint["state_dict"].values())  # fp32 master weights


def test_fp32_test_phase_writes_every_table(rehearsal):
    proc, run_dir = rehearsal
    log = proc.stdout + proc.stderr + "".join(p.read_text() for p in run_dir.glob("*.log"))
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
