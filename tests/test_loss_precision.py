"""In which dtype each loss term and the matcher cost are computed, for bf16 network outputs: the official
rule of ``docs/precision.md`` ("Loss precision in training"). The official criterion casts to float32 in
two places only, the matcher's L1 cost and the heatmap logits; everything else runs in the outputs' dtype,
promoted by the float32 targets, and under autocast by autocast's op lists. The test records the dtype of
each term's inputs and value without autocast (the DeepSpeed recipe: bf16 weights, bf16 outputs) and under
``torch.autocast('cpu', torch.bfloat16)``."""

from __future__ import annotations

import contextlib

import pytest
import torch

import gageo.losses.matcher as matcher_module
import gageo.losses.stages as stages_module
from gageo.losses import GAGeoCriterion
from gageo.models import build_gageo

BF16, FP32 = torch.bfloat16, torch.float32
B = 3

# quantity -> (dtype without autocast, dtype under CPU bf16 autocast), for bf16 network outputs and float32
# targets; official file:line in docs/precision.md
RULE: dict[str, tuple[torch.dtype, torch.dtype]] = {
    "matcher: predicted corners": (BF16, BF16),  # box_cxcywh_to_xyxy(pred_b), losses.py:68
    "matcher: objectness sigmoid": (BF16, BF16),  # losses.py:63
    "matcher: cost": (FP32, FP32),  # cdist(pred.float(), tgt.float()) losses.py:66 promotes C
    "loss_bbox": (FP32, FP32),  # l1_loss(bf16, fp32) losses.py:225: promoted; autocast: fp32 op
    "loss_giou: predicted corners": (BF16, BF16),  # losses.py:228
    "loss_giou": (FP32, FP32),  # generalized_box_iou promoted by the fp32 target box, losses.py:230-231
    "loss_class: logits": (BF16, BF16),  # losses.py:250, targets zeros_like(logits) :251
    "loss_class": (BF16, FP32),  # focal in bf16 (losses.py:86-95); autocast: its BCE is a fp32 op
    "loss_mask_bce": (FP32, FP32),  # bf16 logits, fp32 target (losses.py:299, :131): promoted
    "loss_mask_dice: probabilities": (BF16, BF16),  # mask_logits.sigmoid(), losses.py:305
    "loss_mask_dice: their sum": (BF16, BF16),  # inputs.sum(dim=1), losses.py:114
    "loss_mask_dice": (FP32, FP32),  # promoted by the fp32 target sums, losses.py:113-116
    "loss_heatmap": (FP32, FP32),  # heatmap_logits.float(), losses.py:329
    "loss_rotation": (FP32, BF16),  # float32 pose matrices; autocast: the matmul is bf16, losses.py:534
}


def _outputs_and_batch() -> tuple[dict, dict]:
    torch.manual_seed(0)
    net = build_gageo("tiny", num_object_tokens=2).eval()
    size = net.image_size
    g = torch.Generator().manual_seed(1)
    inputs = {"query_image": torch.rand(B, 3, size, size, generator=g),
              "reference_image": torch.rand(B, 3, size, size, generator=g),
              "prompt_type": "point", "prompt_point": torch.tensor([[30.0, 70.0], [90.0, 15.0], [5.0, 5.0]])}
    with torch.no_grad():
        out = net(inputs, return_aux=True)
    batch = {
        "target_box": torch.tensor([[0.5, 0.5, 0.2, 0.3], [0.3, 0.6, 0.1, 0.1], [0.7, 0.2, 0.3, 0.2]]),
        "target_mask": (torch.rand(B, 1, size, size, generator=g) > 0.5).float(),
        "camera_position": torch.rand(B, 2, generator=g),
        "rotation": torch.linalg.qr(torch.randn(B, 3, 3, generator=g)).Q,
    }
    return out, batch


def _to_bf16(value, key: str = ""):
    """bf16 network outputs; the rotation stays float32, as the official pose matrices do without autocast
    (``pi3_camera_head.py``: float32 4x4 poses; a bf16 rotation times a float32 target would not even run)."""
    if isinstance(value, dict):
        return {k: _to_bf16(v, k) for k, v in value.items()}
    if isinstance(value, list):
        return [_to_bf16(v) for v in value]
    if isinstance(value, torch.Tensor) and value.is_floating_point() and key != "rotation_matrix":
        return value.to(BF16)
    return value


def _recorded(monkeypatch, autocast: bool) -> dict[str, torch.dtype]:
    out, batch = _outputs_and_batch()
    out = _to_bf16(out)
    seen: dict[str, torch.dtype] = {}

    def spy(module, name, record):
        original = getattr(module, name)

        def wrapped(*args, **kwargs):
            result = original(*args, **kwargs)
            record(args, result)
            return result

        monkeypatch.setattr(module, name, wrapped)

    def first(key):  # the first call of a helper gets the predictions (the target comes second)
        return lambda args, result: seen.setdefault(key, args[0].dtype)

    spy(matcher_module, "box_cxcywh_to_xyxy", first("matcher: predicted corners"))
    spy(matcher_module, "sanitize_class_logits", lambda a, r: seen.setdefault("matcher: objectness sigmoid",
                                                                              r.sigmoid().dtype))
    spy(matcher_module.HungarianMatcher, "cost_matrix", lambda a, r: seen.setdefault("matcher: cost", r.dtype))
    spy(stages_module, "box_cxcywh_to_xyxy", first("loss_giou: predicted corners"))
    spy(stages_module, "sigmoid_focal_loss", lambda a, r: seen.setdefault("loss_class: logits", a[0].dtype))
    spy(stages_module, "dice_loss_layers", lambda a, r: (seen.setdefault("loss_mask_dice: probabilities", a[0].dtype),
                                                         seen.setdefault("loss_mask_dice: their sum",
                                                                         a[0].flatten(2).sum(-1).dtype)))
    criterion = GAGeoCriterion()
    context = torch.autocast("cpu", dtype=BF16) if autocast else contextlib.nullcontext()
    with context:
        losses = criterion(out, batch)
    for term in ("loss_bbox", "loss_giou", "loss_class", "loss_mask_bce", "loss_mask_dice", "loss_heatmap",
                 "loss_rotation"):
        seen[term] = losses[term].dtype
        for key, value in losses.items():  # every supervised layer computes its terms in the same dtype
            if key.startswith("inter_") and key.endswith(term):
                assert value.dtype == losses[term].dtype, key
    assert torch.isfinite(losses["loss"]) and losses["loss"].dtype == FP32
    return seen


@pytest.mark.parametrize("autocast", [False, True], ids=["bf16_weights", "cpu_autocast"])
def test_each_term_runs_in_the_official_dtype(monkeypatch, autocast):
    seen = _recorded(monkeypatch, autocast)
    expected = {k: v[int(autocast)] for k, v in RULE.items()}
    assert {k: str(v) for k, v in seen.items()} == {k: str(v) for k, v in expected.items()}


def test_float32_outputs_give_float32_everywhere(monkeypatch):
    out, batch = _outputs_and_batch()
    losses = GAGeoCriterion()(out, batch)
    assert all(v.dtype == FP32 for v in losses.values() if isinstance(v, torch.Tensor) and v.is_floating_point())
