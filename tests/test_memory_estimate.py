"""The memory estimator (``gageo.engine.memory_estimate``, ``scripts/estimate_memory.py``) against measurements
on this CPU: the tiny run (112 px, fp32) is estimated from its reduced-depth builds at batch 1 and compared
with (a) the saved-activation bytes of the full network at batch 2, measured directly, and (b) the CPU
allocator's peak of a whole training step (forward + criterion + backward + AdamW step, the optimizer state
already allocated), measured with the profiler's allocation events.

Tolerances (stated from the measured agreement, with room for allocator noise): activations within 1.5 %
(measured 0.2 % to 0.4 %, the same at every hash seed: the parts are exactly linear in depth and batch;
what is left is the few tensors a reduced build shares between parts); the step's peak within -5 % / +15 % (measured -0.x % without
checkpointing, about +7 % with it: the estimate adds one whole recomputed pair-layer to all the
activations, while the backward recomputes one block at a time after the heads' activations are freed,
so it errs high on purpose).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import hydra
import pytest
import torch
from omegaconf import OmegaConf

from gageo.config import compose_config
from gageo.engine.memory_estimate import (
    activation_profile,
    estimate_rank_memory,
    measure_step_peak,
    parameter_counts,
    saved_activation_bytes,
    synthetic_training_batch,
)
from gageo.engine.schedule import build_adamw
from gageo.models import build_gageo

BATCH = 2


CHECKPOINTING = (False, True, [0, 2])


def measure(checkpointing_modes) -> dict:
    """Estimate and measurement for each checkpointing mode, in this process (run by ``fresh_measurements``
    in a new interpreter, so the allocator's peak is not shaped by what earlier tests allocated)."""
    cfg = compose_config("train", [])
    settings = OmegaConf.to_container(cfg.model.net.settings, resolve=True)
    criterion = hydra.utils.instantiate(cfg.model.criterion, _convert_="partial")
    profiles = {ck: activation_profile(settings, criterion, checkpointing=ck) for ck in (False, True)}
    out = {}
    for checkpointing in checkpointing_modes:
        torch.manual_seed(0)
        net = build_gageo(**{**settings, "activation_checkpointing": checkpointing}).train()
        criterion = hydra.utils.instantiate(cfg.model.criterion, _convert_="partial")
        criterion.bind_network(net)
        batch = synthetic_training_batch(BATCH, settings["image_size"], "mask")
        plan = net.backbone.checkpoint_plan
        est = estimate_rank_memory(parameter_counts(net), profiles, strategy="single", ranks=1, batch=BATCH,
                                   pairs=net.backbone.num_pair_layers,
                                   supervised=len(settings["supervision_layers"]),
                                   encoder_blocks=settings["encoder_depth"], checkpointed_pairs=len(plan.pairs),
                                   checkpoint_encoder=plan.encoder, mixed_precision=False)
        saved = saved_activation_bytes(net, criterion, batch)
        opt = build_adamw(net, cfg.model.optimizer)

        def step(net=net, criterion=criterion, batch=batch, opt=opt):
            loss = criterion(net(dict(batch)), batch)["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        step()  # allocates the AdamW state
        opt.zero_grad(set_to_none=True)
        held = [*net.parameters(), *net.buffers(),
                *(v for state in opt.state.values() for v in state.values() if torch.is_tensor(v) and v.ndim)]
        live = sum(t.untyped_storage().nbytes() for t in held)
        peak = measure_step_peak(step, live)
        out[repr(checkpointing)] = {"est": {k: float(v) for k, v in est.items()}, "saved": int(saved),
                                    "live": int(live), "peak": int(peak)}
    return out


@pytest.fixture(scope="module")
def fresh_measurements():
    script = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
              f"import test_memory_estimate as m; print(json.dumps(m.measure({list(CHECKPOINTING)!r})))")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_parameter_counts_on_the_meta_device():
    with torch.device("meta"):
        net = build_gageo("tiny", image_size=112, freeze_encoder=True)
    counts = parameter_counts(net)
    assert counts["trainable"] + counts["frozen"] == sum(p.numel() for p in net.parameters())
    # frozen: the encoder, the SAM2 prompt parts and the MoCo key encoder (an EMA copy, never trained)
    assert counts["frozen"] == sum(p.numel() for p in net.backbone.encoder.parameters()) + sum(
        p.numel() for name in net.prompt_encoder.SAM_PARTS for p in getattr(net.prompt_encoder, name).parameters()
    ) + sum(p.numel() for p in net.contrastive_head.encoder_k.parameters())


def test_zero2_and_ddp_static_parts_by_hand():
    counts = {"trainable": 1000, "frozen": 500, "buffers": 100}
    profile = type("P", (), {"pair": 0.0, "encoder_block": 0.0, "bytes": lambda self, **_: 0.0})()
    ds = estimate_rank_memory(counts, {False: profile, True: profile}, strategy="deepspeed", ranks=8, batch=1,
                              pairs=2, supervised=0, encoder_blocks=1, checkpointed_pairs=0)
    assert ds["weights"] == 2 * 1600 and ds["optimizer"] == 12 * 1000 / 8
    assert ds["gradients"] == 6 * 1000 / 8 + 2 * 1000  # bf16 partition + its fp32 copy, one bucket
    ddp = estimate_rank_memory(counts, {False: profile, True: profile}, strategy="ddp", ranks=8, batch=1,
                               pairs=2, supervised=0, encoder_blocks=1, checkpointed_pairs=0)
    assert ddp["weights"] == 4 * 1600 + 2 * 1000 and ddp["optimizer"] == 8000 and ddp["gradients"] == 8000
    assert ddp["total"] == 4 * 1600 + 2000 + 8000 + 4000 + 4000  # no activations: the .grad tensors set the peak


@pytest.mark.parametrize("checkpointing", CHECKPOINTING)
def test_predicted_activations_and_step_peak_match_the_cpu(fresh_measurements, checkpointing):
    got = fresh_measurements[repr(checkpointing)]
    est, saved, live, peak = got["est"], got["saved"], got["live"], got["peak"]
    assert abs(est["activations"] / saved - 1) < 0.015, (est["activations"], saved)
    # what the step starts with is the estimate's weights and AdamW state (measured: 1.3 % apart, not
    # yet explained: storages larger than their parameters' elements, or buffers the count leaves out)
    assert abs(live / (est["weights"] + est["optimizer"]) - 1) < 0.02, (live, est)
    ratio = est["total"] / peak
    assert 0.95 < ratio < 1.15, (est, peak)


def test_saved_bytes_are_the_same_at_every_hash_seed_and_every_repeat():
    """The count once depended on the allocation history (about one CI run in two failed the check above):
    it keyed storages by address, and (a) the key encoder's official EMA reassigns its weights' ``.data``
    during the forward, freeing addresses that saved tensors then took and that the parameter skip-list,
    taken before the forward, still named; (b) tensors of graph branches dropped during the forward
    (detached statistics) were counted, and merged with whatever later took their address. Three fresh
    interpreters at different hash seeds, each measuring the reduced build three times, agree exactly."""
    script = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
              "import test_memory_estimate as m; print(json.dumps(m.repeated_saved_bytes(3)))")
    runs = []
    for seed in ("0", "1", "5"):
        env = {**os.environ, "PYTHONHASHSEED": seed}
        done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600, env=env)
        assert done.returncode == 0, done.stderr[-3000:]
        runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    assert len({v for run in runs for v in run}) == 1, runs


def repeated_saved_bytes(repeats: int) -> list[int]:
    """Saved bytes of the one-pair-layer build of the default recipe, ``repeats`` times in this process."""
    cfg = compose_config("train", [])
    settings = OmegaConf.to_container(cfg.model.net.settings, resolve=True)
    criterion = hydra.utils.instantiate(cfg.model.criterion, _convert_="partial")
    criterion.supervision_weights = {0: 1.0}
    out = []
    for _ in range(repeats):
        torch.manual_seed(0)
        net = build_gageo(**{**settings, "depth": 2, "supervision_layers": [0], "encoder_depth": 1}).train()
        batch = synthetic_training_batch(1, settings["image_size"], "mask")
        out.append(saved_activation_bytes(net, criterion, batch))
    return out
