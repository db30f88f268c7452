"""Selective activation checkpointing and frozen encoders without an autograd graph.

For each form of ``activation_checkpointing`` the tiny network (fp32, trainable encoder, fixed seed) gives
the same loss and the same gradient on every trainable parameter as without it, the blocks it names (and
only those) run again in the backward, and bad values are refused naming the setting. Frozen encoders
(DINOv2, the SAM2 prompt parts) keep nothing for the backward.

Tolerance of the gradient comparison: rtol 1e-5, atol 1e-7. The recomputation replays the same kernels on
the same inputs, so the forward is bitwise the same (the losses are compared exactly); in the backward a
parameter whose gradient is summed over several uses (the shared registers, a frame block called on two
streams) may accumulate in another order, a difference of a few float32 ulps (~1e-7 relative); the
measured largest differences are far below the tolerance. GAGeo has no dropout or stochastic depth.
"""

from __future__ import annotations

import hydra
import pytest
import torch

from gageo.config import compose_config
from gageo.engine.memory_estimate import saved_activation_bytes, synthetic_training_batch
from gageo.models import build_gageo
from gageo.models.checkpointing import normalize_checkpointing

S = 112


def _net_and_criterion(checkpointing, *overrides):
    cfg = compose_config("train", [f"model.net.settings.activation_checkpointing={checkpointing}", *overrides])
    torch.manual_seed(0)
    net = hydra.utils.instantiate(cfg.model.net, _convert_="partial").train()
    criterion = hydra.utils.instantiate(cfg.model.criterion, _convert_="partial")
    criterion.bind_network(net)
    return net, criterion


def _count_block_calls(net) -> tuple[dict, list]:
    calls: dict[str, list[int]] = {}
    phase = {"backward": False}
    blocks = {f"decoder.{i}": b for i, b in enumerate(net.backbone.decoder)}
    blocks.update({f"encoder.{i}": b for i, b in enumerate(net.backbone.encoder.blocks)})
    handles = []
    for name, block in blocks.items():
        calls[name] = [0, 0]

        def hook(_m, _a, name=name):
            calls[name][1 if phase["backward"] else 0] += 1

        handles.append(block.register_forward_pre_hook(hook))
    return calls, [phase, handles]


FORMS = ["true", "[0,2]", "{every:3}"]  # 'all' plans as true (test_canonical_forms_and_the_record)


@pytest.fixture(scope="module")
def plain_step():
    net, criterion = _net_and_criterion("false")
    state = {k: v.clone() for k, v in net.state_dict().items()}
    batch = synthetic_training_batch(2, S, "mask", seed=1)
    loss = criterion(net(dict(batch)), batch)["loss"]
    loss.backward()
    # every trainable parameter; those the mask prompt does not use (point embeddings, ...) have none
    grads = {n: None if p.grad is None else p.grad.clone() for n, p in net.named_parameters() if p.requires_grad}
    assert sum(g is not None for g in grads.values()) > 0.9 * len(grads)
    return state, batch, loss.detach(), grads


@pytest.mark.parametrize("form", FORMS)
def test_gradients_equal_and_only_the_named_blocks_recompute(plain_step, form):
    state, batch, plain_loss, plain_grads = plain_step
    net, criterion = _net_and_criterion(form)
    net.load_state_dict(state)
    pairs = net.backbone.num_pair_layers
    plan = net.backbone.checkpoint_plan
    calls, (phase, handles) = _count_block_calls(net)
    loss = criterion(net(dict(batch)), batch)["loss"]
    phase["backward"] = True
    loss.backward()
    for h in handles:
        h.remove()
    torch.testing.assert_close(loss.detach(), plain_loss, rtol=0, atol=0)
    grads = {n: p.grad for n, p in net.named_parameters() if p.requires_grad}
    assert grads.keys() == plain_grads.keys()
    assert len(grads) == sum(1 for p in net.parameters() if p.requires_grad)
    for name, grad in grads.items():
        assert (grad is None) == (plain_grads[name] is None), name
        if grad is not None:
            torch.testing.assert_close(grad, plain_grads[name], rtol=1e-5, atol=1e-7, msg=name)
    # the effect: exactly the planned blocks run again in the backward, as often as in the forward
    recomputed = {f"decoder.{2 * p + k}" for p in plan.pairs for k in (0, 1)}
    if plan.encoder:  # tiny trains its encoder: true / all recompute its blocks too
        recomputed |= {f"encoder.{i}" for i in range(len(net.backbone.encoder.blocks))}
    assert {n for n, (fwd, bwd) in calls.items() if bwd} == recomputed, calls
    assert all(calls[n][1] == calls[n][0] for n in recomputed), calls
    expected = {"true": set(range(pairs)), "[0,2]": {0, 2}, "{every:3}": {0, 3}}[form]
    assert set(plan.pairs) == expected


def test_canonical_forms_and_the_record():
    assert normalize_checkpointing(True) is True and normalize_checkpointing("all") is True
    assert normalize_checkpointing(False) is False and normalize_checkpointing("none") is False
    assert normalize_checkpointing(None) is False and normalize_checkpointing([]) is False
    assert normalize_checkpointing([3, 1, 3]) == [1, 3]
    assert normalize_checkpointing({"every": 2}) == {"every": 2}
    # old records (true / false) build as before, and the record check accepts every spelling
    net = build_gageo("tiny", image_size=S, activation_checkpointing=True)
    assert net.backbone.activation_checkpointing is True and net.settings["activation_checkpointing"] is True
    assert net.backbone.checkpoint_plan.pairs == frozenset(range(4)) and net.backbone.encoder.checkpoint_blocks
    net = build_gageo("tiny", image_size=S, activation_checkpointing="all")
    assert net.backbone.activation_checkpointing is True
    net = build_gageo("tiny", image_size=S, activation_checkpointing=[1])
    assert net.backbone.checkpoint_plan.pairs == {1} and not net.backbone.encoder.checkpoint_blocks
    # assigning re-plans (benchmarks/gpu_check.py switches it on a built network)
    net.backbone.activation_checkpointing = False
    assert net.backbone.checkpoint_plan.pairs == frozenset()


@pytest.mark.parametrize("value, message", [
    ("some", r"activation_checkpointing: unknown word 'some'; got 'some'"),
    ({"every": 0}, r"activation_checkpointing: 'every' must be an integer >= 1, not 0"),
    ({"n": 2}, r"activation_checkpointing: a mapping takes the one key 'every'"),
    ([1, -1], r"activation_checkpointing: pair-layer indices must be integers >= 0, not \[-1\]"),
    (2.5, r"activation_checkpointing: a float is none of the accepted forms; got 2.5"),
    ([0, 4], r"activation_checkpointing: pair-layers \[4\] outside \[0, 3\]"),
])
def test_bad_values_are_refused_naming_the_setting(value, message):
    with pytest.raises(ValueError, match=message):
        build_gageo("tiny", image_size=S, activation_checkpointing=value)


def test_a_bad_value_in_a_config_names_the_setting():
    with pytest.raises(Exception, match=r"activation_checkpointing: pair-layers \[9\] outside \[0, 3\]"):
        _net_and_criterion("[9]")


def test_frozen_encoders_keep_no_autograd_graph():
    batch = synthetic_training_batch(1, S, "mask")
    frozen = build_gageo("tiny", image_size=S, freeze_encoder=True, contrastive=False).train()
    trained = build_gageo("tiny", image_size=S, freeze_encoder=False, contrastive=False).train()
    assert frozen.backbone.freeze_encoder and frozen.prompt_encoder.freeze_sam_parts
    for net, keeps in ((frozen, False), (trained, True)):
        saved = []
        with torch.autograd.graph.saved_tensors_hooks(lambda t, saved=saved: saved.append(t.numel()) or t,
                                                     lambda t: t):
            tokens = net.encode(batch["query_image"], batch["reference_image"])
            sam_dense = net.prompt_encoder.embed_masks(batch["prompt_mask"])
        assert (tokens["query_tokens"].grad_fn is not None) is keeps
        assert tokens["query_tokens"].requires_grad is keeps
        assert (sam_dense.grad_fn is not None) is keeps
        assert bool(saved) is keeps, len(saved)
        # the projections after the frozen SAM parts still train
        _, dense = net.prompt_encoder(masks=batch["prompt_mask"])
        assert dense.grad_fn is not None
    # and the training forward of the network as a whole keeps less with the encoders frozen
    _, criterion = _net_and_criterion("false", "contrastive_head=off")
    criterion.bind_network(frozen)
    frozen_bytes = saved_activation_bytes(frozen, criterion, batch)
    trained_bytes = saved_activation_bytes(trained, criterion, batch)
    encoder_only = saved_activation_bytes_of_encoder(trained, batch)
    assert frozen_bytes < trained_bytes
    assert trained_bytes - frozen_bytes >= encoder_only * 0.99


def saved_activation_bytes_of_encoder(net, batch) -> int:
    """Distinct saved storages of the trainable encoder's forward alone (parameters left out)."""
    params = {p.untyped_storage().data_ptr() for p in net.parameters()}
    seen: dict[int, int] = {}

    def pack(t):
        ptr = t.untyped_storage().data_ptr()
        if ptr not in params:
            seen[ptr] = t.untyped_storage().nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        net.encode(batch["query_image"], batch["reference_image"])
    return sum(seen.values())
