"""The network with bf16 weights (DeepSpeed's bf16 mode: the module cast to bf16, no autocast) on float32
inputs, as the official forward allows by casting its inputs to the weights' dtype.

Tolerance (bf16 against the float32 model with the same weights): for every floating output, the largest
absolute difference is at most 5 % of that output's largest magnitude in the float32 model (taken as at
least 0.25, so near-zero outputs such as small angles or the heatmap probabilities get an absolute 0.0125).
Measured on the tiny preset: relative differences of 0.03 % (boxes) to 4 % (heatmap probabilities).
"""

from __future__ import annotations

import copy

import pytest
import torch

from gageo.models import build_gageo

B = 2
REL, FLOOR = 0.05, 0.25


def _inputs(size: int) -> dict:
    g = torch.Generator().manual_seed(1)
    return {
        "query_image": torch.rand(B, 3, size, size, generator=g),
        "reference_image": torch.rand(B, 3, size, size, generator=g),
        "prompt_point": torch.tensor([[30.0, 70.0], [90.0, 15.0]]),
        "prompt_box": torch.tensor([[10.0, 12.0, 30.0, 40.0], [50.0, 60.0, 20.0, 30.0]]),
        "prompt_mask": (torch.rand(B, 1, size, size, generator=g) > 0.5).float(),
        "contrastive_query_mask": (torch.rand(B, 1, size, size, generator=g) > 0.5).float(),
        "contrastive_reference_mask": (torch.rand(B, 1, size, size, generator=g) > 0.5).float(),
    }


def _floats(out: dict, prefix: str = "") -> dict[str, torch.Tensor]:
    """Every floating tensor of a network output, the aux outputs' flattened as aux{i}/name."""
    flat = {prefix + k: v for k, v in out.items() if isinstance(v, torch.Tensor) and v.is_floating_point()}
    for i, entry in enumerate(out.get("aux_outputs", [])):
        flat.update(_floats(entry, f"aux{i}/"))
    return flat


def _models(buffers: str):
    torch.manual_seed(0)
    ref = build_gageo("tiny").eval()
    low = copy.deepcopy(ref).to(torch.bfloat16).eval()
    if buffers == "float32":  # a DeepSpeed that casts the parameters only (0.20 without data_types.buffer_dtype)
        for module in low.modules():
            for name, buf in module._buffers.items():
                if buf is not None and buf.is_floating_point():
                    module._buffers[name] = buf.float()
    return ref, low


@pytest.mark.parametrize("buffers", ["bf16", "float32"])
@pytest.mark.parametrize("kind", ["point", "box", "mask"])
def test_bf16_weights_forward_matches_float32(kind, buffers):
    ref, low = _models(buffers)
    assert low.weight_dtype == torch.bfloat16 and ref.weight_dtype == torch.float32
    inputs = {**_inputs(ref.image_size), "prompt_type": kind}
    # each model's MoCo state starts equal and updates the same way (eval updates: the official quirk)
    expected = _floats(ref(inputs, return_aux=True))
    got = _floats(low(inputs, return_aux=True))
    assert set(got) == set(expected) and "contrastive_loss" in got and any(k.startswith("aux") for k in got)
    for name, want in expected.items():
        have = got[name]
        assert have.shape == want.shape, name
        if want.numel() == 0:
            continue
        assert torch.isfinite(have).all(), name
        err = (have.float() - want).abs().max().item()
        assert err <= REL * max(want.abs().max().item(), FLOOR), (name, err)
    # float32 on purpose: boxes (sigmoid), position (float32 soft-argmax axis), rotation (SVD)
    for name in ("pred_boxes", "position", "rotation_matrix", "yaw"):
        assert got[name].dtype == torch.float32, name
    assert got["mask_logits"].dtype == got["reference_features"].dtype == torch.bfloat16
    assert low.contrastive_head.queue.dtype == (torch.bfloat16 if buffers == "bf16" else torch.float32)


@pytest.mark.parametrize("kind", ["point", "box", "mask"])
def test_bf16_weights_backward_gives_finite_bf16_gradients(kind):
    _, low = _models("bf16")
    low.train()
    out = low({**_inputs(low.image_size), "prompt_type": kind}, return_aux=True)
    loss = sum(v.float().mean() for v in _floats(out).values() if v.numel())
    loss.backward()
    grads = {n: p.grad for n, p in low.named_parameters() if p.requires_grad and p.grad is not None}
    trainable = [n for n, p in low.named_parameters() if p.requires_grad]
    assert len(grads) > 0.8 * len(trainable), sorted(set(trainable) - set(grads))[:20]
    for name, grad in grads.items():
        assert grad.dtype == torch.bfloat16, name
        assert torch.isfinite(grad).all(), name
    assert any(g.abs().sum() > 0 for g in grads.values())


def test_bf16_weights_take_float32_cached_encoder_features():
    ref, low = _models("bf16")
    inputs = {**_inputs(ref.image_size), "prompt_type": "box"}
    features = ref.encode(inputs["query_image"], inputs["reference_image"])  # float32 features
    assert all(v.dtype == torch.float32 for v in features.values())
    cached = low({**inputs, "encoder_features": features})
    direct = low(inputs)
    assert low.encode(inputs["query_image"], inputs["reference_image"])["query_tokens"].dtype == torch.bfloat16
    err = (cached["pred_boxes"] - direct["pred_boxes"]).abs().max().item()
    assert err <= 0.01, err
