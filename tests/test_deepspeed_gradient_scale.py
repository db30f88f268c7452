"""The accumulated gradient under ``trainer=deepspeed`` equals the DDP one (issue 31).

Lightning divides each micro-batch loss by ``accumulate_grad_batches``; Lightning's DeepSpeed backward used to
let the engine divide it again, so with accumulation 4 the gradient that reached the optimizer was 0.25x the
DDP (and official) one. The same batches go through one optimizer step under DDP (1 CPU rank, gloo) and under
DeepSpeed ZeRO-2 (``gageo.engine.strategies.CPUDeepSpeedStrategy``: the ``trainer=deepspeed`` strategy class
less its CUDA checks), fp32, SGD with lr 1, so the update is the gradient; they must agree to 1e-5 relative
error, and both must equal the mean of the micro-batch gradients computed here by hand. Needs the
``deepspeed`` extra (part of the README's ``make setup``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from helpers.tiny import free_port

pytest.importorskip("deepspeed", reason="the deepspeed extra (pip install -e '.[deepspeed]'; make setup has it)")

SCRIPT = Path(__file__).parent / "helpers" / "gradient_scale_run.py"
REPO = Path(__file__).resolve().parents[1]
ACCUMULATION = 4
RTOL = 1e-5


def _gradients(strategy: str) -> dict[str, torch.Tensor]:
    env = {**os.environ, "DS_ACCELERATOR": "cpu", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(free_port()),
           "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join([str(REPO / "src"), str(SCRIPT.parent.parent),
                                                                 os.environ.get("PYTHONPATH", "")])}
    for key in ("RANK", "LOCAL_RANK", "WORLD_SIZE", "NODE_RANK"):
        env.pop(key, None)
    proc = subprocess.run([sys.executable, str(SCRIPT), strategy, str(ACCUMULATION)], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=600)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("GRADIENTS ")), None)
    assert proc.returncode == 0 and line, f"{strategy} run failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return {k: torch.tensor(v) for k, v in json.loads(line.removeprefix("GRADIENTS ")).items()}


def _by_hand() -> dict[str, torch.Tensor]:
    sys.path.insert(0, str(SCRIPT.parent))
    try:
        from gradient_scale_run import TwoLayer
    finally:
        sys.path.remove(str(SCRIPT.parent))
    model = TwoLayer()
    gen = torch.Generator().manual_seed(1)
    x, y = torch.randn(ACCUMULATION * 2, 5, generator=gen), torch.randn(ACCUMULATION * 2, 2, generator=gen)
    loss = sum(((model.net(x[i:i + 2]) - y[i:i + 2]) ** 2).mean() for i in range(0, len(x), 2)) / ACCUMULATION
    loss.backward()
    return {k: p.grad.detach().flatten() for k, p in model.named_parameters()}


@pytest.fixture(scope="module")
def gradients() -> dict[str, dict[str, torch.Tensor]]:
    return {"ddp": _gradients("ddp"), "deepspeed": _gradients("deepspeed"), "by_hand": _by_hand()}


def _relative_error(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    flat_a, flat_b = torch.cat([a[k] for k in sorted(a)]), torch.cat([b[k] for k in sorted(b)])
    return float((flat_a - flat_b).norm() / flat_b.norm())


def test_ddp_gradient_is_the_mean_of_the_micro_batch_gradients(gradients):
    assert _relative_error(gradients["ddp"], gradients["by_hand"]) <= RTOL


def test_deepspeed_gradient_equals_the_ddp_gradient(gradients):
    ds, ddp = gradients["deepspeed"], gradients["ddp"]
    scale = float(torch.cat(list(ds.values())).norm() / torch.cat(list(ddp.values())).norm())
    # before the fix: scale == 1 / ACCUMULATION (the loss divided by Lightning and again by the engine)
    assert _relative_error(ds, ddp) <= RTOL, f"DeepSpeed / DDP gradient norm ratio {scale:.6f}"


def test_deepspeed_keeps_the_batch_in_float32_as_the_official_loop():
    """Lightning's DeepSpeed precision casts the whole batch (targets too) to bf16; the official loop keeps
    fp32 batches and the bf16 model casts its own inputs. The strategy's precision keeps the batch as is."""
    from lightning.pytorch.plugins.precision import DeepSpeedPrecision

    from gageo.engine.strategies import BatchKeepingDeepSpeedPrecision, CPUDeepSpeedStrategy

    strategy = CPUDeepSpeedStrategy(stage=2, process_group_backend="gloo")
    strategy.precision_plugin = DeepSpeedPrecision("bf16-mixed")  # what the trainer's connector sets
    plugin = strategy.precision_plugin
    assert isinstance(plugin, BatchKeepingDeepSpeedPrecision) and plugin.precision == "bf16-mixed"
    batch = {"target_box": torch.tensor([[0.3001, 0.4003, 0.2, 0.1]]), "query_image": torch.rand(1, 3, 4, 4)}
    out = plugin.convert_input(batch)
    assert out["target_box"].dtype == torch.float32 and torch.equal(out["target_box"], batch["target_box"])
    # Lightning's own plugin rounds the target box to bf16 (what the training loop met before)
    assert DeepSpeedPrecision("bf16-mixed").convert_input(batch)["target_box"].dtype == torch.bfloat16
