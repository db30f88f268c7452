"""``GAGeoCriterion`` on hand-made outputs whose every term is worked out by hand (issue 21): the weighted
total is the sum of lambda x term (so a flipped sign or a wrong weight shows), the deep-supervision
stage weights and the pose terms at every supervised layer but the last, both branches of
``smooth_rotation``, samples without rotation ground truth, and the contrastive term. No reference data.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import lightning.pytorch as pl
import pytest
import torch

from gageo.losses import TERMS, GAGeoCriterion

LN2 = math.log(2.0)
RZ90 = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # trace 1: cos 0
RZ180 = [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]  # trace -1: cos clamped to -1 + 1e-7
EPS32 = float(torch.tensor(-1.0 + 1e-7)) + 1.0  # the clamp bound as float32 holds it


def hand_outputs():
    """Two samples, one query each, 8 x 8 masks.

    box: s0 pred (0.5,0.5,0.2,0.2) vs target (0.5,0.5,0.4,0.2): L1 0.2, IoU 0.04/0.08 = 0.5, GIoU 0.5 (the
    target encloses both); s1 exact: L1 0, GIoU 1.  -> loss_bbox = 0.2/2, loss_giou = (0.5 + 0)/2.
    class logit 0, positive: focal = alpha (1-p)^2 ln 2 = 0.25 * 0.25 * ln 2 per sample, summed / 2 boxes.
    mask logits 0: BCE ln 2 everywhere; Dice (prob 0.5): s0 target 16 px: 1 - (16 + 1)/(32 + 16 + 1);
    s1 empty target: 1 - 1/(32 + 1).
    rotation: pred identity; s0 gt quarter turn (cos 0), s1 gt half turn (cos -1 + eps), s2 has none.
    """
    outputs = {
        "pred_boxes": torch.tensor([[[0.5, 0.5, 0.2, 0.2]], [[0.25, 0.25, 0.25, 0.25]], [[0.5, 0.5, 0.5, 0.5]]]),
        "class_logits": torch.zeros(3, 1, 1),
        "mask_logits": torch.zeros(3, 1, 8, 8),
        "rotation_matrix": torch.eye(3).expand(3, 3, 3).clone(),
    }
    target_mask = torch.zeros(3, 1, 8, 8)
    target_mask[0, 0, 2:6, 2:6] = 1
    target_mask[2, 0, 0:8, 0:4] = 1
    batch = {
        "target_box": torch.tensor([[0.5, 0.5, 0.4, 0.2], [0.25, 0.25, 0.25, 0.25], [0.5, 0.5, 0.5, 0.5]]),
        "target_mask": target_mask,
        "rotation": torch.tensor([RZ90, RZ180, RZ90]),
        "has_rotation": torch.tensor([True, True, False]),
    }
    return outputs, batch


# per-term values of hand_outputs (3 samples: s2 is exact in box; its mask target is 32 px)
HAND = {
    "loss_bbox": 0.2 / 3,
    "loss_giou": 0.5 / 3,
    "loss_class": 3 * 0.25 * 0.25 * LN2 / 3,
    "loss_mask_bce": LN2,
    "loss_mask_dice": ((1 - 17 / 49) + (1 - 1 / 33) + (1 - 33 / 65)) / 3,  # s2: (32 + 1)/(32 + 32 + 1)
}
ROT_SMOOTH = ((1 - 0.0) + (1 - (-1 + EPS32))) / 2  # 1 - cos over s0, s1 (s2 has no rotation GT)
ROT_ANGLE = (math.pi / 2 + math.acos(-1 + EPS32)) / 2  # radians
WEIGHTS = {"loss_bbox": 5.0, "loss_giou": 2.0, "loss_class": 2.0, "loss_mask_bce": 2.0, "loss_mask_dice": 5.0,
           "loss_rotation": 0.1, "loss_contrastive": 0.1}


BASE_TERMS = ("loss_bbox", "loss_giou", "loss_class", "loss_mask_bce", "loss_mask_dice", "loss_rotation")


def _criterion(contrastive: bool = False, **kwargs) -> GAGeoCriterion:
    terms = (*BASE_TERMS, "loss_contrastive") if contrastive else BASE_TERMS
    return GAGeoCriterion(**{"terms": terms, **kwargs})


def test_every_term_and_the_weighted_total_by_hand():
    outputs, batch = hand_outputs()
    losses = _criterion()(outputs, batch)
    assert set(k for k in losses if k.startswith("loss")) == {"loss", *HAND, "loss_rotation"}
    for term, value in HAND.items():
        assert float(losses[term]) == pytest.approx(value, rel=1e-6), term
    assert float(losses["loss_rotation"]) == pytest.approx(ROT_SMOOTH, rel=1e-6)
    expected = sum(WEIGHTS[t] * v for t, v in HAND.items()) + 0.1 * ROT_SMOOTH
    assert float(losses["loss"]) == pytest.approx(expected, rel=1e-6)
    # metric entries: box IoU (0.5, 1, 1); no pixel has prob > 0.5, so mask IoU 0; rotation 90 and ~180 deg
    assert float(losses["bbox_iou"]) == pytest.approx(2.5 / 3, rel=1e-6)
    assert float(losses["bbox_giou"]) == pytest.approx(2.5 / 3, rel=1e-6)
    assert float(losses["bbox_center_l1"]) == pytest.approx(0.0, abs=1e-7)
    assert float(losses["bbox_size_l1"]) == pytest.approx(0.2 / 3, rel=1e-6)
    assert float(losses["bbox_pred_w_mean"]) == pytest.approx(0.95 / 3, rel=1e-6)
    assert float(losses["bbox_tgt_h_mean"]) == pytest.approx(0.95 / 3, rel=1e-6)
    assert float(losses["mask_iou"]) == 0.0
    assert float(losses["rotation_error_deg"]) == pytest.approx(math.degrees(ROT_ANGLE), rel=1e-5)


@pytest.mark.parametrize("weight", [0.1, 0.25])
def test_rotation_term_enters_the_total_with_its_positive_weight(weight):
    outputs, batch = hand_outputs()
    only = dict(loss_bbox=0.0, loss_giou=0.0, loss_class=0.0, loss_mask_bce=0.0, loss_mask_dice=0.0)
    losses = _criterion(weights={"loss_rotation": weight, **only})(outputs, batch)
    assert set(k for k in losses if k.startswith("loss")) == {"loss", "loss_rotation"}
    assert float(losses["loss"]) == pytest.approx(weight * ROT_SMOOTH, rel=1e-6) and float(losses["loss"]) > 0
    weighted = _criterion(weights={"loss_rotation": weight, **only}).weighted_terms(losses)
    assert float(weighted["loss_rotation"]) == pytest.approx(weight * ROT_SMOOTH, rel=1e-6)
    with pytest.raises(ValueError, match=">= 0"):
        GAGeoCriterion(weights={"loss_rotation": -weight})


def test_smooth_rotation_false_uses_the_angle_in_radians():
    outputs, batch = hand_outputs()
    smooth = _criterion(smooth_rotation=True)(outputs, batch)
    angle = _criterion(smooth_rotation=False)(outputs, batch)
    assert float(smooth["loss_rotation"]) == pytest.approx(ROT_SMOOTH, rel=1e-6)
    assert float(angle["loss_rotation"]) == pytest.approx(ROT_ANGLE, rel=1e-5)
    # the other terms do not depend on the branch
    for term in HAND:
        assert float(angle[term]) == float(smooth[term])
    assert float(angle["loss"]) - float(smooth["loss"]) == pytest.approx(0.1 * (ROT_ANGLE - ROT_SMOOTH), rel=1e-4)
    # gradients flow through both branches (identity prediction, quarter-turn target)
    for smooth_rotation in (True, False):
        pred = torch.eye(3)[None].clone().requires_grad_(True)
        out = {**{k: v[:1] for k, v in outputs.items()}, "rotation_matrix": pred}
        loss = _criterion(smooth_rotation=smooth_rotation)(out, {k: v[:1] for k, v in batch.items()})["loss_rotation"]
        loss.backward()
        assert pred.grad is not None and pred.grad.abs().sum() > 0


def test_no_rotation_ground_truth_gives_a_connected_zero():
    outputs, batch = hand_outputs()
    batch["has_rotation"] = torch.zeros(3, dtype=torch.bool)
    pred = outputs["rotation_matrix"].requires_grad_(True)
    losses = _criterion()(outputs, batch)
    assert float(losses["loss_rotation"]) == 0.0
    losses["loss_rotation"].backward()  # still part of the graph
    assert pred.grad is not None


def test_deep_supervision_stage_weights_and_pose_terms_per_layer():
    outputs, batch = hand_outputs()
    aux = {k: v for k, v in outputs.items()}
    outputs["aux_outputs"] = [{**aux, "layer": 1}, {**aux, "layer": 2}]
    criterion = _criterion(supervision_weights=(0.25, 0.75))
    criterion.bind_network(SimpleNamespace(supervision_layers=[1, 2]))
    losses = criterion(outputs, batch)
    # layer 1 carries the pose term, the last supervised layer (2) does not
    assert {k for k in losses if k.startswith("inter_1_")} == {f"inter_1_{t}" for t in (*HAND, "loss_rotation")}
    assert {k for k in losses if k.startswith("inter_2_")} == {f"inter_2_{t}" for t in HAND}
    for term, value in HAND.items():
        assert float(losses[f"inter_1_{term}"]) == pytest.approx(0.25 * value, rel=1e-6), term
        assert float(losses[f"inter_2_{term}"]) == pytest.approx(0.75 * value, rel=1e-6), term
    assert float(losses["inter_1_loss_rotation"]) == pytest.approx(0.25 * ROT_SMOOTH, rel=1e-6)
    final = sum(WEIGHTS[t] * v for t, v in HAND.items()) + 0.1 * ROT_SMOOTH
    expected = final * (1 + 1.0) - 0.1 * ROT_SMOOTH * 0.75  # stage weights sum to 1; layer 2 has no pose
    assert float(losses["loss"]) == pytest.approx(expected, rel=1e-6)
    assert criterion.expected_keys([1, 2]) == set(k for k in losses if k == "loss" or k.startswith(("loss_", "inter_")))
    # a supervised layer the weights do not name is refused, not skipped
    outputs["aux_outputs"].append({**aux, "layer": 5})
    with pytest.raises(ValueError, match=r"no weight for layer\(s\) \[5\]"):
        criterion(outputs, batch)


def test_contrastive_term_taken_from_the_network_output():
    outputs, batch = hand_outputs()
    outputs["contrastive_loss"] = torch.tensor(0.75)
    on = _criterion(contrastive=True)
    off = _criterion(contrastive=False)
    with_term, without = on(outputs, batch), off(outputs, batch)
    assert on.uses_contrastive and not off.uses_contrastive
    assert float(with_term["loss_contrastive"]) == 0.75 and "loss_contrastive" not in without
    assert float(with_term["loss"]) - float(without["loss"]) == pytest.approx(0.1 * 0.75, rel=1e-5)
    assert not _criterion(contrastive=True, weights={"loss_contrastive": 0.0}).uses_contrastive


def _train_one_step_without_moco_head():
    from torch.utils.data import DataLoader

    from gageo.engine.lit_module import GAGeoLitModule
    from gageo.metrics import GeoLocMetrics
    from gageo.models import build_gageo

    torch.manual_seed(0)
    size = 56
    g = torch.Generator().manual_seed(0)
    batch = {
        "query_image": torch.rand(2, 3, size, size, generator=g), "reference_image": torch.rand(2, 3, size, size, generator=g),
        "prompt_point": torch.tensor([[20.0, 30.0], [10.0, 12.0]]), "prompt_box": torch.tensor([[5.0, 6.0, 20.0, 10.0]] * 2),
        "prompt_mask": torch.zeros(2, 1, size, size), "target_mask": torch.zeros(2, 1, size, size),
        "target_box": torch.tensor([[0.5, 0.5, 0.2, 0.3], [0.3, 0.6, 0.1, 0.1]]),
        "camera_position": torch.tensor([[0.4, 0.6], [0.5, 0.5]]), "rotation": torch.eye(3).expand(2, 3, 3).clone(),
        "has_pose": torch.tensor([True, True]), "has_rotation": torch.tensor([True, True]), "prompt_type": "point",
    }
    batch["prompt_mask"][:, :, 10:30, 10:30] = 1
    batch["target_mask"][:, :, 20:40, 5:25] = 1
    net = build_gageo("tiny", image_size=size, contrastive=False, supervision_layers=[])
    criterion = GAGeoCriterion()
    module = GAGeoLitModule(net, criterion, lambda: GeoLocMetrics(image_size=size))
    recorded = []
    original = criterion.forward

    def spy(outputs, b):
        losses = original(outputs, b)
        recorded.append(set(losses))
        return losses

    criterion.forward = spy
    trainer = pl.Trainer(accelerator="cpu", devices=1, max_steps=1, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0)
    trainer.fit(module, train_dataloaders=DataLoader([batch], batch_size=None, collate_fn=lambda x: x))
    return recorded


def test_active_contrastive_term_without_network_contrastive_loss_is_refused():
    """A network without a MoCo head under a criterion whose contrastive term is on must be refused (at
    construction or at the first training step), not trained without the term."""
    with pytest.raises((ValueError, KeyError, RuntimeError)):
        recorded = _train_one_step_without_moco_head()
        assert recorded and all("loss_contrastive" in keys for keys in recorded)  # never reached once fixed


def test_defaults_are_the_official_recipe():
    criterion = GAGeoCriterion()
    assert criterion.weights == {"loss_bbox": 5.0, "loss_giou": 2.0, "loss_class": 2.0, "loss_mask_bce": 2.0,
                                 "loss_mask_dice": 5.0, "loss_heatmap": 0.1, "loss_rotation": 0.1,
                                 "loss_contrastive": 0.1}
    assert criterion.terms == TERMS and criterion.smooth_rotation
    assert criterion.uses_contrastive and criterion.supervision_weights == (0.1, 0.3, 0.6)
    criterion.bind_network(SimpleNamespace(supervision_layers=[4, 11, 17]))  # the official layers
    assert criterion.supervision_weights == {4: 0.1, 11: 0.3, 17: 0.6}
    assert [criterion.pose_supervised(layer, [4, 11, 17]) for layer in (4, 11, 17)] == [True, True, False]
    m = criterion.matcher
    assert (m.cost_class, m.cost_bbox, m.cost_giou) == (1.0, 5.0, 2.0)
    assert (criterion.focal_alpha, criterion.focal_gamma, criterion.heatmap_sigma, criterion.heatmap_focal_alpha,
            criterion.heatmap_focal_beta, criterion.dice_smooth) == (0.25, 2.0, 0.05, 2.0, 4.0, 1.0)
    assert criterion.active_terms == ("loss_bbox", "loss_giou", "loss_class", "loss_mask_bce", "loss_mask_dice",
                                      "loss_heatmap", "loss_rotation", "loss_contrastive")


def test_one_mask_term_alone_is_still_computed_at_every_layer():
    outputs, batch = hand_outputs()
    outputs["aux_outputs"] = [{**{k: v for k, v in outputs.items()}, "layer": 1}]
    for term in ("loss_mask_bce", "loss_mask_dice"):
        other = "loss_mask_dice" if term == "loss_mask_bce" else "loss_mask_bce"
        criterion = _criterion(supervision_weights={1: 0.5, 2: 0.5}, weights={other: 0.0})
        losses = criterion(outputs, batch)
        assert float(losses[f"inter_1_{term}"]) == pytest.approx(0.5 * HAND[term], rel=1e-6)
        assert f"inter_1_{'loss_mask_dice' if term == 'loss_mask_bce' else 'loss_mask_bce'}" not in losses


def test_flags_must_match_the_batch_size():
    outputs, batch = hand_outputs()
    two = {k: v[:2] for k, v in outputs.items()}
    losses = _criterion()(two, {k: v[:2] for k, v in batch.items()})
    assert float(losses["loss_rotation"]) == pytest.approx(ROT_SMOOTH, rel=1e-6)  # s0, s1 both with rotation GT
    with pytest.raises(ValueError, match="has_rotation"):
        _criterion()(two, {**{k: v[:2] for k, v in batch.items()}, "has_rotation": torch.tensor([True, True, True])})


def test_metric_entries_of_non_square_boxes_masks_and_positions():
    """Final-stage metric entries by hand: box sizes differ in w and h, a half-covered mask, the heatmap
    centre probability and the position error (only samples with pose GT)."""
    outputs = {
        "pred_boxes": torch.tensor([[[0.5, 0.5, 0.2, 0.1]], [[0.25, 0.5, 0.5, 0.125]]]),
        "class_logits": torch.zeros(2, 1, 1),
        "mask_logits": torch.full((2, 1, 8, 8), -5.0),
        "heatmap_logits": torch.zeros(2, 4, 4),
        "position": torch.tensor([[0.5, 0.5], [0.0, 0.0]]),
    }
    outputs["mask_logits"][:, :, 0:4] = 5.0  # rows 0-3: 32 px
    target_mask = torch.zeros(2, 1, 8, 8)
    target_mask[:, :, 0:8, 0:4] = 1  # columns 0-3: 32 px, 16 of them shared -> IoU 16 / 48
    batch = {"target_box": torch.tensor([[0.5, 0.5, 0.4, 0.3], [0.25, 0.5, 0.5, 0.125]]), "target_mask": target_mask,
             "camera_position": torch.tensor([[0.8, 0.9], [1.0, 1.0]]), "has_pose": torch.tensor([True, False])}
    losses = _criterion(weights={"loss_rotation": 0.0})(outputs, batch)
    assert float(losses["bbox_size_l1"]) == pytest.approx((0.2 + 0.2 + 0.0) / 2, rel=1e-6)
    assert float(losses["bbox_center_l1"]) == pytest.approx(0.0, abs=1e-7)
    assert float(losses["bbox_pred_w_mean"]) == pytest.approx(0.35, rel=1e-6)
    assert float(losses["bbox_pred_h_mean"]) == pytest.approx(0.1125, rel=1e-6)
    assert float(losses["bbox_tgt_w_mean"]) == pytest.approx(0.45, rel=1e-6)
    assert float(losses["bbox_tgt_h_mean"]) == pytest.approx(0.2125, rel=1e-6)
    assert float(losses["bbox_iou"]) == pytest.approx((0.02 / 0.12 + 1.0) / 2, rel=1e-6)
    assert float(losses["mask_iou"]) == pytest.approx(16 / 48, rel=1e-6)
    assert float(losses["heatmap_center_prob"]) == 0.5 and "loss_heatmap" not in losses
    assert float(losses["pos_error"]) == pytest.approx(0.5, rel=1e-6)  # (0.3, 0.4) off; sample 1 has no pose GT
    without_position = _criterion(weights={"loss_rotation": 0.0})(outputs, {k: v for k, v in batch.items() if k != "camera_position"})
    assert "heatmap_center_prob" not in without_position and "pos_error" not in without_position
