"""The paper recipe's training steps equal the official loop's, step by step, on every strategy (issue 31).

The reference (``tests/reference/training_step``, written by ``scripts/make_training_step_reference.py`` from
the official release run on fixed inputs) holds two optimizer steps with accumulation 4 of the reduced
official model: every loss entry of every micro-batch (final terms, each deep-supervision layer's weighted
terms, the contrastive term), the learning rate of each of the three groups, each group's gradient norm and
the global norm before clipping, the clip coefficient, the update of named tensors of every group, and the
MoCo state (queue pointer, a queue slice, the key encoder's movement). ``helpers/official_step_run.py`` runs
gageo's ``scale=paper`` config (network dims set to the reduced model, its weights loaded) on the same
micro-batches with the same prompt types, through Lightning under each strategy the project offers:

* ``ddp1``: ``trainer=ddp`` on one CPU process (gloo) against the official one-process loop;
* ``ddp2``: ``trainer=ddp`` on two CPU processes, each rank against the official two-rank loop's rank
  (the official DDP wrapper, per-rank MoCo queues);
* ``deepspeed``: ``trainer=deepspeed`` (ZeRO-2, fp32 here; ``CPUDeepSpeedStrategy`` is that strategy class
  less its CUDA checks) on one CPU process against the official one-process loop. ZeRO keeps gradients in
  its own partitions, so the per-group norms are not read there; the global norm is the engine's own.

Tolerances, fp32 on one thread: loss entries and norms 1e-5 relative (+1e-5 absolute: the rotation error in
degrees), learning rates exact to float rounding, each tracked tensor's update within 1e-3 of its largest
reference element (AdamW's update is near lr x sign, so rounding of tiny gradients shows at that level),
queue entries 1e-6; an update is a difference of fp32 weights, so two roundings at the weight's scale are
allowed beside it. Before ``gageo.engine.strategies.DeepSpeedStrategy``, the DeepSpeed global norm was
0.25x the official one (the loss divided twice with accumulation 4).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from helpers.tiny import free_port

REPO = Path(__file__).resolve().parents[1]
REFERENCE = Path(__file__).parent / "reference" / "training_step"
SCRIPT = Path(__file__).parent / "helpers" / "official_step_run.py"
STRATEGIES = ("ddp1", "ddp2", "deepspeed")
RTOL = ATOL = 1e-5
UPDATE_TOL = 1e-3
QUEUE_ATOL = 1e-6


@pytest.fixture(scope="module")
def reference() -> tuple[dict, dict]:
    if not (REFERENCE / "training_step.json").is_file():
        pytest.fail(f"training-step reference missing in {REFERENCE} (scripts/make_training_step_reference.py)")
    return json.loads((REFERENCE / "training_step.json").read_text()), load_file(REFERENCE / "training_step.safetensors")


_runs: dict[str, list[dict]] = {}


def gageo_run(strategy: str, tmp_path_factory) -> list[dict]:
    """Each rank's record of gageo's run under ``strategy`` (run once per test session)."""
    if strategy not in _runs:
        if strategy == "deepspeed":
            pytest.importorskip("deepspeed", reason="the deepspeed extra (make setup installs it)")
        out = tmp_path_factory.mktemp(f"official_step_{strategy}")
        env = {**os.environ, "DS_ACCELERATOR": "cpu", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(free_port()),
               "OMP_NUM_THREADS": "1",
               "PYTHONPATH": os.pathsep.join([str(REPO / "src"), str(REPO / "tests"), os.environ.get("PYTHONPATH", "")])}
        for key in ("RANK", "LOCAL_RANK", "WORLD_SIZE", "NODE_RANK", "LOCAL_WORLD_SIZE"):
            env.pop(key, None)
        proc = subprocess.run([sys.executable, str(SCRIPT), strategy, str(out)], env=env, cwd=REPO,
                              capture_output=True, text=True, timeout=900)
        records = sorted(out.glob("rank*.pt"))
        assert proc.returncode == 0 and records, f"{strategy}: {proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
        _runs[strategy] = [torch.load(p, weights_only=False) for p in records]
    return _runs[strategy]


def _official(meta: dict, strategy: str, rank: int) -> tuple[dict, str]:
    if strategy == "ddp2":
        return meta["runs"]["world2"][f"rank{rank}"], f"world2.rank{rank}"
    return meta["runs"]["world1"], "world1"


def _close(ours: float, ref: float, what: str) -> None:
    assert math.isclose(ours, ref, rel_tol=RTOL, abs_tol=ATOL), f"{what}: gageo {ours!r}, official {ref!r}"


def test_reference_files_are_small_and_the_two_official_loops_agree(reference):
    meta, tensors = reference
    assert sum(p.stat().st_size for p in REFERENCE.iterdir()) <= 1_000_000
    assert meta["official_loops_max_difference"] == 0.0  # train.py (Accelerate) and train_ddp.py, one process
    world1 = meta["runs"]["world1"]
    assert len(world1["micro"]) == meta["accumulation"] * meta["optimizer_steps"] == 8
    assert len(world1["steps"]) == meta["optimizer_steps"] == 2
    # both steps see every prompt type, and the first step runs at warm-up lr 0, the second at full lr
    prompts = [m["prompt"] for m in world1["micro"]]
    assert all(set(prompts[i:i + 4]) == {"point", "box", "mask"} for i in (0, 4))
    assert set(world1["steps"][0]["lr"].values()) == {0.0} and min(world1["steps"][1]["lr"].values()) > 0
    assert any(k.startswith("inter_") for k in world1["micro"][0]["losses"]) and "loss_contrastive" in world1["micro"][0]["losses"]
    assert all(f"world1.step1.update.{n}" in tensors for n in meta["tracked"])


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_losses_of_every_micro_batch_equal_the_official_loop(strategy, reference, tmp_path_factory):
    meta, _ = reference
    for rank, record in enumerate(gageo_run(strategy, tmp_path_factory)):
        official, _ = _official(meta, strategy, rank)
        assert len(record["micro"]) == len(official["micro"])
        for i, (ours, ref) in enumerate(zip(record["micro"], official["micro"])):
            assert ours["prompt"] == ref["prompt"]
            missing = sorted(set(ref["losses"]) - set(ours["losses"]))
            assert not missing, f"{strategy} rank {rank} micro-batch {i}: official entries gageo lacks: {missing}"
            for key, value in ref["losses"].items():
                _close(ours["losses"][key], value, f"{strategy} rank {rank} micro-batch {i} {key}")
            assert ours["queue_ptr_after"] == ref["queue_ptr_after"], f"{strategy} rank {rank} micro-batch {i}"


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_gradient_norms_clipping_and_learning_rates_equal_the_official_loop(strategy, reference, tmp_path_factory):
    meta, _ = reference
    for rank, record in enumerate(gageo_run(strategy, tmp_path_factory)):
        official, _ = _official(meta, strategy, rank)
        assert len(record["steps"]) == len(official["steps"])
        for i, (ours, ref) in enumerate(zip(record["steps"], official["steps"])):
            where = f"{strategy} rank {rank} step {i}"
            assert ours["groups"] == meta["groups"]
            for group, lr in ref["lr"].items():
                assert math.isclose(ours["lr"][group], lr, rel_tol=1e-12, abs_tol=0.0), f"{where} lr {group}"
            _close(ours["grad_norm_total"], ref["grad_norm_total"], f"{where} global gradient norm before clipping")
            _close(ours["clip_coef"], ref["clip_coef"], f"{where} clip coefficient")
            if strategy != "deepspeed":  # ZeRO-2 holds the gradients in its partitions, not in p.grad
                for group, norm in ref["grad_norm"].items():
                    _close(ours["grad_norm"][group], norm, f"{where} gradient norm of group {group}")


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_parameter_updates_and_moco_state_equal_the_official_loop(strategy, reference, tmp_path_factory):
    meta, tensors = reference
    initial = load_file(REFERENCE.parent / "vectors" / "tiny_model_weights.safetensors")
    for rank, record in enumerate(gageo_run(strategy, tmp_path_factory)):
        official, prefix = _official(meta, strategy, rank)
        for i, (ours, ref) in enumerate(zip(record["steps"], official["steps"])):
            where = f"{strategy} rank {rank} step {i}"
            for name in meta["tracked"]:
                expected = tensors[f"{prefix}.step{i}.update.{name}"]
                # an update is read as (weight after - weight before) in fp32: two roundings at the weight's scale
                ulp = 2 * torch.finfo(torch.float32).eps * float(initial[name].abs().max())
                tol = UPDATE_TOL * float(expected.abs().max()) + ulp
                diff = float((ours["update"][name] - expected).abs().max())
                assert diff <= tol, f"{where} update of {name}: off by {diff:.3g} (tolerance {tol:.3g})"
            assert ours["queue_ptr"] == ref["queue_ptr"] and ours["queue_columns"] == ref["queue_columns"], where
            queue = tensors[f"{prefix}.step{i}.queue_slice"]
            assert torch.allclose(ours["queue_slice"], queue, rtol=0, atol=QUEUE_ATOL), f"{where} MoCo queue slice"
            _close(ours["key_encoder_change"], ref["key_encoder_change"], f"{where} key-encoder movement")
    # the second step really moves the weights (lr > 0), so the comparison above is not of zeros
    assert float(tensors[f"{prefix}.step1.update.backbone.learnable_queries"].abs().max()) > 1e-5
