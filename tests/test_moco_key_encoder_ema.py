"""The MoCo key encoder's momentum step, ``key_encoder_ema``: ``official`` (the official arithmetic in the
weights' dtype) and ``fp32_master`` (a float32 master of encoder_k that no bf16 cast reaches); and the
benchmark that measures both under bf16 weights (figures only, no timing)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from gageo.models import build_gageo
from gageo.models.heads.contrastive import MASTER_BUFFER, ContrastiveHead

REPO = Path(__file__).resolve().parents[1]
M = 0.999


def _head(mode: str, seed: int = 0, spread: float = 0.05) -> ContrastiveHead:
    """A head whose encoder_q differs from encoder_k by ``spread`` std of each tensor (a small EMA step)."""
    torch.manual_seed(seed)
    head = ContrastiveHead(64, 16, queue_size=8, momentum=M, key_encoder_ema=mode)
    with torch.no_grad():
        for p in head.encoder_q.parameters():
            p.add_(spread * p.std() * torch.randn_like(p))
    return head


def _k(head: ContrastiveHead) -> list[torch.Tensor]:
    return [p.detach().clone() for p in head.encoder_k.parameters()]


def _deepspeed_cast(module: torch.nn.Module) -> None:
    """What DeepSpeed 0.20 does with bf16 and data_types.buffer_dtype=bf16 (engine._cast_module_mixed_precision):
    every floating parameter and buffer, through .data, not through Module._apply."""
    for t in [*module.parameters(), *module.buffers()]:
        if t.dtype in (torch.float16, torch.bfloat16, torch.float32, torch.float64):
            t.data = t.data.to(torch.bfloat16)


def test_official_step_is_the_official_expression_in_bf16_and_mostly_rounds_back():
    head = _head("official").to(torch.bfloat16)
    assert not any(name == MASTER_BUFFER for name, _ in head.named_buffers())  # the official state dict
    before, q = _k(head), [p.detach().clone() for p in head.encoder_q.parameters()]
    head._momentum_update()
    changed = total = 0
    for k0, q0, k1 in zip(before, q, _k(head)):
        assert k1.dtype == torch.bfloat16
        # official: each product rounded to bf16, then the sum
        assert torch.equal(k1, k0 * M + q0 * (1.0 - M))
        changed += int((k1 != k0).sum())
        total += k1.numel()
    assert changed / total < 0.1  # the measurement: ~1.4 % of the weights move at 0.05 std


def test_fp32_master_is_bit_identical_to_official_with_float32_weights():
    official, master = _head("official"), _head("fp32_master")
    for step in range(5):
        with torch.no_grad():  # a moving query encoder, as in training
            for p_o, p_m in zip(official.encoder_q.parameters(), master.encoder_q.parameters()):
                noise = 0.01 * torch.randn_like(p_o)
                p_o.add_(noise)
                p_m.add_(noise)
        official._momentum_update()
        master._momentum_update()
        for a, b in zip(_k(official), _k(master)):
            assert torch.equal(a, b), step


@pytest.mark.parametrize("cast", ["module_to", "deepspeed_loop"])
def test_fp32_master_under_bf16_weights_is_the_float32_ema_rounded(cast):
    head = _head("fp32_master")
    k0 = _k(head)
    if cast == "module_to":  # DeepSpeed 0.18's module.bfloat16(), Lightning's bf16-true
        head.to(torch.bfloat16)
    else:
        _deepspeed_cast(head)
    assert head.encoder_k[0].weight.dtype == torch.bfloat16 and head.queue.dtype == torch.bfloat16
    # the master survived the cast: still the float32 initial weights, not their bf16 rounding
    for want, have in zip(k0, head.key_encoder_master()):
        assert have.dtype == torch.float32 and torch.equal(have, want)
    q = [p.detach().float() for p in head.encoder_q.parameters()]  # the bf16 query encoder, exactly
    reference = [k.clone() for k in k0]
    for _ in range(100):
        head._momentum_update()
        reference = [k * M + qq * (1.0 - M) for k, qq in zip(reference, q)]
    changed = total = 0
    for want, k, k_start in zip(reference, _k(head), k0):
        assert torch.equal(k, want.to(torch.bfloat16))
        changed += int((k != k_start.to(torch.bfloat16)).sum())
        total += k.numel()
    assert changed / total > 0.3  # the key encoder moves (official bf16: ~1 %; bench_moco_ema.py)
    for want, have in zip(reference, head.key_encoder_master()):
        assert torch.equal(have, want)


def test_fp32_master_travels_in_the_state_dict_and_loads_official_ones():
    head = _head("fp32_master").to(torch.bfloat16)
    for _ in range(3):
        head._momentum_update()
    state = head.state_dict()
    assert state[MASTER_BUFFER].dtype == torch.int32
    resumed = _head("fp32_master", seed=1).to(torch.bfloat16)
    resumed.load_state_dict(state)  # strict
    for a, b in zip(head.key_encoder_master(), resumed.key_encoder_master()):
        assert torch.equal(a, b)
    # a state dict without the master (the official checkpoint, a run with key_encoder_ema=official) loads
    # strictly and the master starts as its encoder_k
    official = _head("official", seed=2).to(torch.bfloat16).state_dict()
    resumed.load_state_dict(official)
    for k, master in zip(resumed.encoder_k.parameters(), resumed.key_encoder_master()):
        assert torch.equal(master, k.float())


def test_fp32_master_follows_an_encoder_k_written_from_outside():
    head = _head("fp32_master").to(torch.bfloat16)
    with torch.no_grad():
        head.encoder_k[0].weight.fill_(0.5)  # e.g. weights copied in place
    head._momentum_update()
    q = head.encoder_q[0].weight.detach().float()
    assert torch.equal(head.key_encoder_master()[0], torch.full_like(q, 0.5) * M + q * (1.0 - M))


def test_the_option_reaches_the_network_and_is_checked():
    net = build_gageo("tiny", contrastive_key_encoder_ema="fp32_master")
    assert net.contrastive_head.key_encoder_ema == "fp32_master"
    assert f"contrastive_head.{MASTER_BUFFER}" in net.state_dict()
    assert build_gageo("tiny").contrastive_head.key_encoder_ema == "official"
    with pytest.raises(ValueError, match="key_encoder_ema"):
        ContrastiveHead(8, 4, key_encoder_ema="fp32")


def test_bench_moco_ema_prints_the_cpu_and_both_ways():
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO / "src")}
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "bench_moco_ema.py"), "--steps", "20",
                           "--in-dim", "64", "--proj-dim", "16"], env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("CPU: ")
    rows = {line[:20].strip(): line[20:].split() for line in lines if line.startswith(("official", "fp32_master"))}
    share = {name: float(cols[-1].rstrip("%")) for name, cols in rows.items()}
    assert share["official (bf16)"] < share["fp32_master (bf16)"]
    assert lines[-1].endswith("= 0")
