"""Paper scale, rehearsed: ``python src/train.py scale=paper`` end to end, with its DDP default and with
``trainer=deepspeed`` (the official Accelerate + DeepSpeed ZeRO-2 recipe), shrunk only where this machine
cannot run the real thing.

Changed from the composed paper config (``helpers.tiny.paper_rehearsal_overrides``): the network
size (``size=tiny``), the data (a small generated SynthCity folder at 112 px instead of CMA-Loc at 518 px,
no loader workers), the accelerator (2 CPU processes with gloo instead of 8 GPUs with NCCL), a few batches
per epoch, 2 epochs (warm-up shrunk with them from 5 of 30 to 1 of 2, so the schedule still has both
phases), an LR log every step (the paper's 5-step interval is longer than this run) and no official
weights (the frozen encoders start random: ``model.weights.allow_random_encoders=true``). DeepSpeed also
needs its CPU shims: ``gageo.engine.strategies.CPUDeepSpeedStrategy`` (Lightning's strategy less its
CUDA-only checks), gloo and ``DS_ACCELERATOR=cpu``. Everything else is the paper's: bf16 (autocast with
fp32 weights under DDP with per-rank buffers; bf16 weights and buffers with the fp32 master copy in the
sharded optimizer under ZeRO-2), accumulation 4, linear warm-up then cosine over the three LR groups,
clipping 1.0, validation with the official loss (point prompts, intermediate + contrastive terms), the
best checkpoint by the rank-reduced ``val/loss``, the fp32 test phase on seen / unseen x D->S / G->S x
point / box / mask beside the mean-box baseline, and the tables written. The DeepSpeed run needs the
``deepspeed`` extra (skipped without it); its first run on a machine builds one small op with the C++
compiler.

Every CPU runs it: where the CPU has no native bf16 (AVX512-BF16 / AMX; e.g. AVX2-only CI machines) the
runs get ``GAGEO_EMULATE_BF16=1``, the named override of the start-up refusal, and bf16 autocast runs
emulated (slower; the recipe and the path are the same). A ``slow`` rehearsal adds the ``small`` network on
3 processes (an odd world size: the shards of validation / test are uneven) with DDP.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
import yaml

from gageo.utils.precision import EMULATE_BF16_ENV, cpu_supports_bf16
from helpers.tiny import (
    REHEARSAL_ACCUMULATION,
    REHEARSAL_BATCHES_PER_EPOCH,
    REHEARSAL_EPOCHS,
    paper_rehearsal_overrides,
    paper_result_keys,
    tiny_dataset,
)

REPO = Path(__file__).resolve().parents[1]
BATCHES_PER_EPOCH, ACCUMULATION, EPOCHS = REHEARSAL_BATCHES_PER_EPOCH, REHEARSAL_ACCUMULATION, REHEARSAL_EPOCHS
CPU_DEEPSPEED = "gageo.engine.strategies.CPUDeepSpeedStrategy"
FP32_TEST_LINE = "test forward: autocast=False, weights float32, boxes float32 (test_precision=32-true)"
# what each trainer adds to the shrunk paper overrides, and to the environment
TRAINERS: dict[str, tuple[list[str], dict[str, str]]] = {
    "ddp": ([], {}),
    "deepspeed": (["trainer=deepspeed", "trainer.accelerator=cpu", "trainer.devices=2",
                   f"trainer.strategy._target_={CPU_DEEPSPEED}", "+trainer.strategy.process_group_backend=gloo"],
                  {"DS_ACCELERATOR": "cpu"}),
}
# the slow rehearsal: the small network (frozen 12-block encoder, 24 pair-layers) on 3 DDP processes, with
# 4 batches per epoch (one optimizer step each) to fit
SMALL_DEVICES, SMALL_BATCHES_PER_EPOCH = 3, 4
EMULATION_WARNING = "on a CPU without native bf16: emulated in software (GAGEO_EMULATE_BF16=1)"


def rehearsal_env(extra: dict[str, str]) -> dict[str, str]:
    """The environment of a rehearsal run: one torch thread, this checkout's sources and, on a CPU without
    native bf16, the explicit emulation override (the paper recipe trains in bf16)."""
    emulate = {} if cpu_supports_bf16() else {EMULATE_BF16_ENV: "1"}
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO / "src"), **emulate, **extra}


@dataclass
class Rehearsal:
    trainer: str
    proc: subprocess.CompletedProcess
    run_dir: Path
    data_root: Path

    @property
    def log(self) -> str:
        return self.proc.stdout + self.proc.stderr + "".join(p.read_text() for p in self.run_dir.glob("*.log"))

    def csv_rows(self) -> list[dict[str, str]]:
        with open(next(self.run_dir.glob("csv/*/metrics.csv"))) as fh:
            return list(csv.DictReader(fh))

    def val_losses(self) -> dict[int, float]:
        return {int(r["epoch"]): float(r["val/loss"]) for r in self.csv_rows() if r.get("val/loss")}


_runs: dict[str, Rehearsal] = {}


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return tiny_dataset(tmp_path_factory.mktemp("synthcity_tiny"))


def _rehearse(trainer: str, data_root: Path, tmp_path_factory, name: str | None = None, **shrink) -> Rehearsal:
    """Run (once per module) ``src/train.py`` with the shrunk paper overrides (``shrink``: the keyword
    arguments of ``paper_rehearsal_overrides``) and what ``trainer`` adds."""
    if not torch.distributed.is_available() or not torch.distributed.is_gloo_available():
        pytest.skip(reason="torch.distributed with gloo is not available")
    if trainer == "deepspeed" and importlib.util.find_spec("deepspeed") is None:
        pytest.skip(reason="the DeepSpeed rehearsal needs the deepspeed extra (pip install -e '.[deepspeed]')")
    name = name or trainer
    if name not in _runs:
        run_dir = tmp_path_factory.mktemp(f"paper_rehearsal_{name}")
        extra, extra_env = TRAINERS[trainer]
        proc = subprocess.run([sys.executable, str(REPO / "src" / "train.py"),
                               *paper_rehearsal_overrides(data_root, run_dir, **shrink), *extra],
                              env=rehearsal_env(extra_env), cwd=REPO, capture_output=True, text=True, timeout=1200)
        _runs[name] = Rehearsal(trainer, proc, run_dir, data_root)
    return _runs[name]


@pytest.fixture(scope="module", params=list(TRAINERS))
def rehearsal(request, data_root, tmp_path_factory) -> Rehearsal:
    return _rehearse(request.param, data_root, tmp_path_factory)


@pytest.fixture(scope="module")
def deepspeed_rehearsal(data_root, tmp_path_factory) -> Rehearsal:
    return _rehearse("deepspeed", data_root, tmp_path_factory)


def test_the_paper_run_finishes(rehearsal):
    # today's main failed here under DDP: TypeError: Got unsupported ScalarType BFloat16 (val metrics)
    assert rehearsal.proc.returncode == 0, rehearsal.log[-4000:]
    started = {"ddp": "distributed_backend=gloo",
               "deepspeed": "initializing deepspeed distributed: GLOBAL_RANK: 1, MEMBER: 2/2"}
    assert started[rehearsal.trainer] in rehearsal.log
    assert json.loads((rehearsal.run_dir / "status.json").read_text())["status"] == "finished"
    # no official weights here: the frozen encoders start random, by the one explicit opt-in, said loudly
    assert "model.weights.allow_random_encoders=true: training with RANDOM weights" in rehearsal.log
    assert "the numbers of this run mean nothing" in rehearsal.log
    # on a CPU without native bf16 the run took the emulation override and said so; elsewhere it needs none
    assert (EMULATION_WARNING in rehearsal.log) is not cpu_supports_bf16()


def test_it_ran_the_paper_recipe(rehearsal):
    cfg = yaml.safe_load((rehearsal.run_dir / "config_resolved.yaml").read_text())
    trainer = cfg["trainer"]
    assert trainer["precision"] == "bf16-mixed" and trainer["accumulate_grad_batches"] == ACCUMULATION
    assert trainer["gradient_clip_val"] == 1.0 and trainer["devices"] == 2
    strategy = trainer["strategy"]
    if rehearsal.trainer == "ddp":
        assert strategy["_target_"].endswith("DDPStrategy") and strategy["broadcast_buffers"] is False
        assert trainer["gradient_clip_algorithm"] == "norm"
    else:
        assert strategy["_target_"] == CPU_DEEPSPEED and strategy["process_group_backend"] == "gloo"
        assert strategy["config"] == {"zero_optimization": {"stage": 2}, "bf16": {"enabled": True},
                                      "data_types": {"buffer_dtype": "bf16"}, "gradient_clipping": 1.0}
        assert trainer["plugins"] is None
    assert cfg["seed"] == 42 and cfg["data"]["batch_size"] == 3 and cfg["data"]["prompt_draw"] == "step"
    # loaders: training and validation read like the official CrossViewDataset, test like its EvalDataset
    assert cfg["data"]["train_style"] == cfg["data"]["val_style"] == "official_train"
    assert cfg["data"]["style"] == "official_test"
    model = cfg["model"]
    assert {k: model["optimizer"][k] for k in ("lr_backbone", "lr_new_tokens", "lr_heads", "weight_decay")} == {
        "lr_backbone": 1e-5, "lr_new_tokens": 5e-4, "lr_heads": 1e-4, "weight_decay": 1e-4}
    assert model["val_prompt"] == "point" and model["test_precision"] == "32-true"
    assert model["net"]["settings"]["supervision_layers"] and model["net"]["settings"]["contrastive"] is not False
    assert model["net"]["settings"]["freeze_encoder"] is True and model["weights"]["allow_random_encoders"] is True
    assert cfg["callbacks"]["model_checkpoint"]["monitor"] == "val/loss"
    assert cfg["callbacks"]["model_checkpoint"]["mode"] == "min"


def test_three_lr_groups_warm_up_then_decay(rehearsal):
    steps_per_epoch = BATCHES_PER_EPOCH // ACCUMULATION
    total, warmup = steps_per_epoch * EPOCHS, steps_per_epoch  # warm-up 1 of 2 epochs
    peak = {"backbone": 1e-5, "new_tokens": 5e-4, "heads": 1e-4}
    logged: dict[str, dict[int, set[float]]] = {}
    for row in rehearsal.csv_rows():  # one row per micro-batch; `step` counts optimizer steps
        for group in peak:
            if row.get(f"lr-AdamW/{group}"):
                logged.setdefault(group, {}).setdefault(int(row["step"]), set()).add(float(row[f"lr-AdamW/{group}"]))
    assert set(logged) == set(peak)
    for group, by_step in logged.items():
        assert sorted(by_step) == list(range(total)), by_step
        for step, lrs in by_step.items():
            factor = step / warmup if step < warmup else \
                0.5 * (1 + math.cos(math.pi * (step - warmup) / (total - warmup)))
            assert len(lrs) == 1, (group, step, lrs)  # one value per optimizer step
            assert lrs.pop() == pytest.approx(peak[group] * factor, rel=1e-6, abs=1e-15), (group, step)


def test_validation_loss_picks_the_best_checkpoint(rehearsal):
    val = rehearsal.val_losses()
    assert sorted(val) == list(range(EPOCHS)) and all(math.isfinite(v) for v in val.values())
    best_epoch = min(val, key=val.get)
    checkpoints = rehearsal.run_dir / "checkpoints"
    best = sorted(p.name for p in checkpoints.glob("best_*.ckpt"))
    assert best == [f"best_epoch{best_epoch:03d}.ckpt"], (best, val)
    steps = (best_epoch + 1) * BATCHES_PER_EPOCH // ACCUMULATION
    if rehearsal.trainer == "ddp":
        assert (checkpoints / "last.ckpt").is_file()
        checkpoint = torch.load(checkpoints / best[0], map_location="cpu", weights_only=True)
        assert checkpoint["global_step"] == steps
        assert all(v.dtype != torch.bfloat16 for v in checkpoint["state_dict"].values())  # fp32 weights
        # each rank's own MoCo queue is kept for resuming (the state dict holds rank 0's)
        per_rank = checkpoint["gageo_moco_per_rank"]
        assert per_rank["queue"].shape[0] == 2 and not torch.equal(per_rank["queue"][0], per_rank["queue"][1])
        assert torch.equal(per_rank["queue"][0], checkpoint["state_dict"]["net.contrastive_head.queue"])
        return
    folder = checkpoints / best[0]
    assert folder.is_dir() and (checkpoints / "last.ckpt").is_dir()  # DeepSpeed writes folders of shards
    states = _load_deepspeed_file(folder / "checkpoint" / "mp_rank_00_model_states.pt")
    assert states["global_step"] == steps and states["skipped_steps"] == 0
    module = states["module"]
    # the module trained in bf16: every floating parameter and buffer, the MoCo queue included
    assert {v.dtype for v in module.values() if v.is_floating_point()} == {torch.bfloat16}
    assert module["net.contrastive_head.queue"].dtype == torch.bfloat16
    assert module["net.contrastive_head.queue_ptr"].dtype == torch.int64
    assert "gageo_config" in states and "GeoLocDataModule" in states
    assert states["gageo_moco_per_rank"]["queue"].shape[0] == 2
    for rank in range(2):  # each rank holds its shard of the fp32 master weights and AdamW state
        optim = _load_deepspeed_file(folder / "checkpoint" / f"bf16_zero_pp_rank_{rank}_mp_rank_00_optim_states.pt")
        optim = optim["optimizer_state_dict"]
        assert optim["zero_stage"] == 2 and optim["partition_count"] == [2, 2, 2]
        assert {t.dtype for t in optim["single_partition_of_fp32_groups"]} == {torch.float32}
        adam = optim["base_optimizer_state"]
        assert [g["name"] for g in adam["param_groups"]] == ["backbone", "new_tokens", "heads"]
        for state in adam["state"].values():  # AdamW really stepped (the guard did not switch training off)
            assert float(state["step"]) == steps and state["exp_avg"].abs().sum() > 0


def _load_deepspeed_file(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=False)  # DeepSpeed's own files, from this run


def test_fp32_test_phase_writes_every_table(rehearsal):
    log, run_dir = rehearsal.log, rehearsal.run_dir
    assert f"testing checkpoint {next((run_dir / 'checkpoints').glob('best_*.ckpt'))}" in log
    assert FP32_TEST_LINE in log
    if rehearsal.trainer == "deepspeed":  # bf16 weights, cast up for the official fp32 evaluation
        assert "test phase: casting the network from ['torch.bfloat16'] to float32 (test_precision=32-true)" in log
    rows = json.loads((run_dir / "results.json").read_text())["rows"]
    assert {(r["model"], r["split"], r["setup"], r["prompt"]) for r in rows} == paper_result_keys()
    for row in rows:
        assert row["metrics"]["count"] > 0 and all(math.isfinite(v) for k, v in row["metrics"].items()
                                                   if k in ("acc50", "macc", "mask_miou", "box_miou"))
    for name in ("results.md", "results.csv"):
        assert (run_dir / name).stat().st_size > 0
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert math.isfinite(metrics["train/loss_epoch"]) and metrics["train/nonfinite_steps"] == 0


def test_converted_deepspeed_folder_evaluates_in_float32(deepspeed_rehearsal, tmp_path):
    """The README's route to the paper's numbers from a DeepSpeed run: convert the best folder to one
    file (fp32 master weights) and evaluate it with ``src/eval.py``, which reads float32 data."""
    from lightning.pytorch.utilities.deepspeed import convert_zero_checkpoint_to_fp32_state_dict

    run = deepspeed_rehearsal
    best = next((run.run_dir / "checkpoints").glob("best_*.ckpt"))
    converted = tmp_path / "best_fp32.ckpt"
    convert_zero_checkpoint_to_fp32_state_dict(str(best), str(converted))
    state = torch.load(converted, map_location="cpu", weights_only=True)["state_dict"]
    assert state["net.bbox_head.class_embed.weight"].dtype == torch.float32  # the fp32 master copy
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO / "src")}
    out_dir = tmp_path / "eval"
    proc = subprocess.run([sys.executable, str(REPO / "src" / "eval.py"), f"ckpt_path={converted}",
                           f"data.root={run.data_root}", "trainer=cpu", "callbacks=none", "logger=none",
                           "+trainer.enable_progress_bar=false", f"hydra.run.dir={out_dir}"],
                          env=env, cwd=REPO, capture_output=True, text=True, timeout=600)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    assert FP32_TEST_LINE in log
    rows = json.loads((out_dir / "results.json").read_text())["rows"]
    assert {(r["model"], r["split"], r["setup"], r["prompt"]) for r in rows} == paper_result_keys()
    in_run = {(r["split"], r["setup"], r["prompt"]): r["metrics"]["count"]
              for r in json.loads((run.run_dir / "results.json").read_text())["rows"]}
    assert {(r["split"], r["setup"], r["prompt"]): r["metrics"]["count"] for r in rows} == in_run


def test_a_cpu_without_native_bf16_rehearses_emulated(data_root, tmp_path, monkeypatch, caplog):
    """Where the CPU lacks native bf16 the rehearsal does not skip: it runs with GAGEO_EMULATE_BF16=1, which
    is what lets the bf16 paper config past the start-up check (simulated here: this CPU may have bf16)."""
    import logging

    from gageo.config import compose_config
    from gageo.engine import validation

    monkeypatch.setattr(sys.modules[__name__], "cpu_supports_bf16", lambda: False)
    monkeypatch.setattr(validation, "cpu_supports_bf16", lambda: False)
    env = rehearsal_env({})
    assert env[EMULATE_BF16_ENV] == "1"
    cfg = compose_config("train", paper_rehearsal_overrides(data_root, tmp_path / "run"), output_dir=tmp_path / "run")
    assert cfg.trainer.precision == "bf16-mixed"  # bf16 autocast stays on: the recipe is not changed
    monkeypatch.delenv(EMULATE_BF16_ENV, raising=False)
    with pytest.raises(validation.ConfigError, match=f"on a CPU without native bf16.*{EMULATE_BF16_ENV}=1"):
        validation.validate_config(cfg)
    monkeypatch.setenv(EMULATE_BF16_ENV, env[EMULATE_BF16_ENV])
    with caplog.at_level(logging.WARNING):
        validation.validate_config(cfg)
    assert EMULATION_WARNING in caplog.text


@pytest.mark.slow
def test_small_network_on_three_processes(data_root, tmp_path_factory):
    """``size=small`` (frozen 12-block encoder, 24 pair-layers) with DDP on an odd world size: 3 gloo
    processes, 4 batches per epoch (one optimizer step), 2 epochs. The uneven shards of validation and test
    still count every sample once: the test counts equal the 2-process rehearsal's."""
    small = _rehearse("ddp", data_root, tmp_path_factory, name="small_ddp3", size="small", devices=SMALL_DEVICES,
                      batches_per_epoch=SMALL_BATCHES_PER_EPOCH)
    assert small.proc.returncode == 0, small.log[-4000:]
    assert f"MEMBER: {SMALL_DEVICES}/{SMALL_DEVICES}" in small.log
    assert "training with RANDOM weights" in small.log
    cfg = yaml.safe_load((small.run_dir / "config_resolved.yaml").read_text())
    assert cfg["model"]["net"]["settings"]["size"] == "small" and cfg["trainer"]["devices"] == SMALL_DEVICES
    assert cfg["trainer"]["precision"] == "bf16-mixed" and cfg["model"]["net"]["settings"]["freeze_encoder"] is True
    val = small.val_losses()
    assert sorted(val) == list(range(EPOCHS)) and all(math.isfinite(v) for v in val.values())
    best = next((small.run_dir / "checkpoints").glob("best_*.ckpt"))
    checkpoint = torch.load(best, map_location="cpu", weights_only=True)
    assert checkpoint["global_step"] == (int(best.stem[-3:]) + 1) * SMALL_BATCHES_PER_EPOCH // ACCUMULATION
    assert checkpoint["gageo_moco_per_rank"]["queue"].shape[0] == SMALL_DEVICES
    rows = json.loads((small.run_dir / "results.json").read_text())["rows"]
    assert {(r["model"], r["split"], r["setup"], r["prompt"]) for r in rows} == paper_result_keys()
    counts = {(r["model"], r["split"], r["setup"], r["prompt"]): r["metrics"]["count"] for r in rows}
    two = _rehearse("ddp", data_root, tmp_path_factory)
    assert two.proc.returncode == 0, two.log[-4000:]
    assert counts == {(r["model"], r["split"], r["setup"], r["prompt"]): r["metrics"]["count"]
                      for r in json.loads((two.run_dir / "results.json").read_text())["rows"]}
