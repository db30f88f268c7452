"""``GAGeoCriterion`` (and its ``StagedTerms``) on the edges of its input (issue 32): every refusal's exact
message (naming the stage or batch key and the shape or count at fault); the terms reaching the supervised
layers they belong to, also a layer whose shapes differ from the final outputs'; the metric entries
following the keys the batch and outputs carry; float64 batch entries giving float32 losses; the matched
query's mask; unbound per-layer weight lists; and every tensor made on the outputs' device (setting the
default device to 'meta' changes nothing, and meta outputs with a CPU batch stay on meta). Expected numbers
are worked out by hand.
"""

from __future__ import annotations

import math
import re
from types import SimpleNamespace

import pytest
import torch

from gageo.losses import TERMS, GAGeoCriterion
from gageo.losses.criterion import ALL_TERMS
from gageo.losses.functional import validate_target_boxes
from gageo.losses.matcher import HungarianMatcher

TARGET = [0.5, 0.5, 0.2, 0.2]  # xyxy (0.4, 0.4, 0.6, 0.6)
FAR = [0.9, 0.9, 0.1, 0.1]  # apart from TARGET
RZ90 = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # trace 1: cos 0, 90 degrees
LN3 = math.log(3.0)
# 2 x 2 heatmap, logits 0, GT on node (0, 0), sigma 0.05: pos log(1/2) / 4, neg log(1/2) / 4 (1 - t)^4
T1, T2 = math.exp(-1 / (2 * 0.05**2)), math.exp(-2 / (2 * 0.05**2))
HEATMAP_ONE = math.log1p(-(math.log(0.5) / 4) * (1 + 2 * (1 - T1) ** 4 + (1 - T2) ** 4))


def box_outputs(batch_size: int = 1) -> dict:
    return {"pred_boxes": torch.tensor([[TARGET]] * batch_size), "class_logits": torch.zeros(batch_size, 1, 1)}


def raised(exc_type, fn, *args) -> str:
    """The message of the ``exc_type`` that ``fn(*args)`` raises (a KeyError's own text, unquoted)."""
    with pytest.raises(exc_type) as info:
        fn(*args)
    return info.value.args[0]


# ------------------------------------------------------------------------------------------- refusals
def test_missing_keys_are_refused_naming_the_stage_and_the_key():
    boxes = box_outputs()
    batch = {"target_box": torch.tensor([TARGET])}
    crit = GAGeoCriterion(terms=("loss_bbox",))
    assert raised(KeyError, crit, boxes, {}) == "batch has no 'target_box'"
    assert raised(KeyError, crit, {"class_logits": torch.zeros(1, 1, 1)}, batch) == (
        "outputs has no 'pred_boxes', needed by the box / class / mask terms")
    assert raised(KeyError, crit, {"pred_boxes": torch.tensor([[TARGET]])}, batch) == (
        "outputs has no 'class_logits', needed by the box / class / mask terms")
    aux = {**boxes, "aux_outputs": [{"pred_boxes": torch.tensor([[TARGET]]), "layer": 3}]}
    assert raised(KeyError, GAGeoCriterion(terms=("loss_bbox",), supervision_weights={3: 1.0}), aux, batch) == (
        "outputs['aux_outputs'][0] (layer 3) has no 'class_logits', needed by the box / class / mask terms")
    no_layer = {**boxes, "aux_outputs": [{**boxes, "layer": 3}, dict(boxes)]}
    assert raised(KeyError, crit, no_layer, batch) == "outputs['aux_outputs'][1] has no 'layer' key"

    masks = GAGeoCriterion(terms=("loss_mask_bce",))
    assert raised(KeyError, masks, boxes, batch) == "outputs has no 'mask_logits', needed by the mask terms"
    assert raised(KeyError, masks, {**boxes, "mask_logits": torch.zeros(1, 1, 4, 4)}, batch) == (
        "batch has no 'target_mask', needed by the mask terms")

    heatmap = GAGeoCriterion(terms=("loss_heatmap",))
    assert raised(KeyError, heatmap, boxes, batch) == "outputs has no 'heatmap_logits', needed by the heatmap term"
    assert raised(KeyError, heatmap, {**boxes, "heatmap_logits": torch.zeros(1, 2, 2)}, batch) == (
        "batch has no 'camera_position', needed by the heatmap term")

    rotation = GAGeoCriterion(terms=("loss_rotation",))
    assert raised(KeyError, rotation, boxes, batch) == "outputs has no 'rotation_matrix', needed by the rotation term"
    assert raised(KeyError, rotation, {**boxes, "rotation_matrix": torch.eye(3)[None]}, batch) == (
        "batch has no 'rotation', needed by the rotation term")


def test_bad_shapes_counts_and_settings_are_refused_with_the_numbers():
    boxes = box_outputs(2)
    batch = {"target_box": torch.tensor([TARGET] * 2), "target_mask": torch.zeros(2, 1, 4, 4),
             "camera_position": torch.zeros(2, 2), "rotation": torch.eye(3).expand(2, 3, 3)}
    assert raised(ValueError, GAGeoCriterion(terms=("loss_mask_dice",)), {**boxes, "mask_logits": torch.zeros(2, 4, 4)},
                  batch) == "outputs['mask_logits'] must be [B,Q,H,W]; got (2, 4, 4)"
    assert raised(ValueError, GAGeoCriterion(terms=("loss_heatmap",)), {**boxes, "heatmap_logits": torch.zeros(2, 1, 2, 2)},
                  batch) == "heatmap_logits must be [B,H,W]; got (2, 1, 2, 2)"
    flags = {**batch, "has_rotation": torch.tensor([True, True, False])}
    assert raised(ValueError, GAGeoCriterion(terms=("loss_rotation",)), {**boxes, "rotation_matrix": torch.eye(3).expand(2, 3, 3)},
                  flags) == "batch['has_rotation'] has 3 entries for a batch of 2"
    assert raised(ValueError, GAGeoCriterion, ("loss_bbox", "loss_foo")) == (
        f"unknown loss term(s) ['loss_foo']; the terms are {list(ALL_TERMS)}")
    assert raised(ValueError, GAGeoCriterion(supervision_weights=(0.1, 0.3, 0.6)).layer_weights_for, [2, 4]) == (
        "supervision_weights [0.1, 0.3, 0.6] must have one weight per supervised layer of the network [2, 4] "
        "(model.net.settings.supervision_layers; or be a mapping layer -> weight)")
    assert raised(ValueError, HungarianMatcher(), torch.rand(2, 3, 5), torch.rand(2, 3, 1), torch.rand(2, 4)) == (
        "pred_boxes must be [B,Q,4]; got (2, 3, 5)")
    assert raised(ValueError, validate_target_boxes, torch.tensor([TARGET, [0.5, 0.5, 0.0, 0.5]])) == (
        "batch['target_box'][1] = [0.5, 0.5, 0.0, 0.5]: expected normalised (cx, cy, w, h) in [0, 1] with w, h > 0; "
        "check the dataset's crop / resize box clipping")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_target_box_bounds_are_inclusive(dtype):
    """Exactly -1e-4 and 1 + 1e-4 (as the dtype holds them) are inside the tolerance, clamped to [0, 1]."""
    edge = torch.tensor([[-1e-4, 0.5, 1.0 + 1e-4, 0.5]], dtype=dtype)
    assert validate_target_boxes(edge).tolist() == [[0.0, 0.5, 1.0, 0.5]]


# --------------------------------------------------------------------------------- routing of the terms
def test_rotation_and_heatmap_metrics_follow_the_keys_present():
    """Without their loss terms the rotation / heatmap metric entries appear exactly where the outputs and
    the batch both carry their inputs, and a missing input is no error."""
    crit = GAGeoCriterion(terms=("loss_bbox",))
    batch = {"target_box": torch.tensor([TARGET]), "rotation": torch.tensor([RZ90]),
             "camera_position": torch.tensor([[0.0, 0.0]])}
    full = {**box_outputs(), "rotation_matrix": torch.eye(3)[None], "heatmap_logits": torch.zeros(1, 2, 2)}
    losses = crit(full, batch)
    assert float(losses["rotation_error_deg"]) == pytest.approx(90.0, rel=1e-6)
    assert float(losses["heatmap_center_prob"]) == 0.5
    assert "loss_rotation" not in losses and "loss_heatmap" not in losses
    # outputs without the pose heads (batch with pose GT), and pose heads with a batch without pose GT
    for outputs, given in ((box_outputs(), batch), (full, {"target_box": batch["target_box"]})):
        entries = crit(outputs, given)
        assert "rotation_error_deg" not in entries and "heatmap_center_prob" not in entries


def test_heatmap_term_at_a_supervised_layer_only_over_samples_with_pose():
    """Sample 1 has no pose GT: its logits (all 2.0) must not enter the loss, the centre probability or the
    position error; a float64 camera_position gives float32 entries; layer 1 (not the last) carries the term."""
    heat = torch.stack([torch.zeros(2, 2), torch.full((2, 2), 2.0)])
    outputs = {**box_outputs(2), "heatmap_logits": heat, "position": torch.tensor([[0.3, 0.4], [0.9, 0.9]])}
    outputs["aux_outputs"] = [{"heatmap_logits": heat, "layer": 1}]
    batch = {"target_box": torch.tensor([TARGET] * 2), "has_pose": torch.tensor([True, False]),
             "camera_position": torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=torch.float64)}
    losses = GAGeoCriterion(terms=("loss_heatmap",), supervision_weights={1: 0.5, 2: 0.5})(outputs, batch)
    assert float(losses["loss_heatmap"]) == pytest.approx(HEATMAP_ONE, rel=1e-6)
    assert float(losses["inter_1_loss_heatmap"]) == pytest.approx(0.5 * HEATMAP_ONE, rel=1e-6)
    assert float(losses["heatmap_center_prob"]) == 0.5
    assert float(losses["pos_error"]) == pytest.approx(0.5, rel=1e-6)
    assert {losses[k].dtype for k in ("loss_heatmap", "heatmap_center_prob", "pos_error")} == {torch.float32}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_float64_ground_truth_gives_float32_losses(dtype):
    outputs = {"pred_boxes": torch.tensor([[[0.5, 0.5, 0.4, 0.2]]]), "class_logits": torch.zeros(1, 1, 1),
               "rotation_matrix": torch.eye(3)[None]}
    batch = {"target_box": torch.tensor([TARGET], dtype=dtype), "rotation": torch.tensor([RZ90], dtype=dtype)}
    losses = GAGeoCriterion(terms=("loss_bbox", "loss_rotation"))(outputs, batch)
    assert float(losses["loss_bbox"]) == pytest.approx(0.2, rel=1e-6)  # |0.4 - 0.2|
    assert float(losses["loss_rotation"]) == pytest.approx(1.0, rel=1e-6)  # 1 - cos 90 deg
    assert {losses[k].dtype for k in ("loss_bbox", "loss_rotation", "loss", "rotation_error_deg")} == {torch.float32}


def test_mask_terms_take_the_matched_query_and_dice_smooth():
    """Two queries, q1 matched (exact box); masks 1 x 2: q0 (-ln 3, ln 3), q1 (ln 3, -ln 3) -> prob q1
    (0.75, 0.25) against target (1, 0): BCE -ln 0.75 at both pixels; Dice with smooth 0.5:
    1 - (2 * 0.75 + 0.5) / (1 + 1 + 0.5) = 0.2; IoU 1 / (1 + 1e-8)."""
    outputs = {"pred_boxes": torch.tensor([[FAR, TARGET]]), "class_logits": torch.zeros(1, 2, 1),
               "mask_logits": torch.tensor([[[[-LN3, LN3]], [[LN3, -LN3]]]])}
    batch = {"target_box": torch.tensor([TARGET]), "target_mask": torch.tensor([[[[1.0, 0.0]]]])}
    losses = GAGeoCriterion(terms=("loss_mask_bce", "loss_mask_dice"), dice_smooth=0.5)(outputs, batch)
    assert float(losses["loss_mask_bce"]) == pytest.approx(-math.log(0.75), rel=1e-6)
    assert float(losses["loss_mask_dice"]) == pytest.approx(0.2, rel=1e-6)
    assert float(losses["mask_iou"]) == pytest.approx(1.0, rel=1e-7)
    # an empty prediction of an empty target scores 0 / (0 + 1e-8) = 0, not NaN
    empty = GAGeoCriterion(terms=("loss_mask_bce",))(
        {**outputs, "mask_logits": torch.full((1, 2, 1, 2), -5.0)}, {**batch, "target_mask": torch.zeros(1, 1, 1, 2)})
    assert float(empty["mask_iou"]) == 0.0


def test_a_supervised_layer_with_its_own_query_count_is_matched_on_its_own():
    """Final outputs with 1 query, layer 1 with 2 (so the two cannot be stacked): layer 1 matches q1
    (0.5, 0.5, 0.4, 0.2): L1 0.2, GIoU 0.5 (it encloses the target), times w_1 = 0.5."""
    outputs = {**box_outputs(), "aux_outputs": [{"pred_boxes": torch.tensor([[FAR, [0.5, 0.5, 0.4, 0.2]]]),
                                                 "class_logits": torch.zeros(1, 2, 1), "layer": 1}]}
    crit = GAGeoCriterion(terms=("loss_bbox", "loss_giou"), supervision_weights={1: 0.5, 2: 1.0})
    losses = crit(outputs, {"target_box": torch.tensor([TARGET])})
    assert float(losses["loss_bbox"]) == pytest.approx(0.0, abs=1e-7)
    assert float(losses["inter_1_loss_bbox"]) == pytest.approx(0.5 * 0.2, rel=1e-6)
    assert float(losses["inter_1_loss_giou"]) == pytest.approx(0.5 * 0.5, rel=1e-6)


def test_matcher_settings_decide_the_matched_query():
    """qA (0.5, 0.5, 0.4, 0.2): L1 0.2, GIoU 0.5; qB (0.6, 0.5, 0.2, 0.2): L1 0.1, GIoU 1/3 (inter 0.02,
    union 0.06 = enclosure). Cost with bbox weight 1: qA 0.2 - 0.5 w, qB 0.1 - w / 3, so qA wins iff the GIoU
    weight w > 0.6; the class weight is moot (equal logits). loss_bbox is the matched query's L1."""
    outputs = {"pred_boxes": torch.tensor([[[0.5, 0.5, 0.4, 0.2], [0.6, 0.5, 0.2, 0.2]]]),
               "class_logits": torch.zeros(1, 2, 1)}
    batch = {"target_box": torch.tensor([TARGET])}
    for giou_weight, l1 in ((0.0, 0.1), (0.5, 0.1), (0.7, 0.2), (3.0, 0.2)):
        crit = GAGeoCriterion(terms=("loss_bbox",), matcher_cost_class=0.5, matcher_cost_bbox=1.0,
                              matcher_cost_giou=giou_weight)
        assert (crit.matcher.cost_class, crit.matcher.cost_bbox, crit.matcher.cost_giou) == (0.5, 1.0, giou_weight)
        assert float(crit(outputs, batch)["loss_bbox"]) == pytest.approx(l1, rel=1e-5), giou_weight


def test_focal_settings_reach_the_class_term():
    # one positive query, logit 0: alpha (1 - p)^gamma ln 2 = 0.5 * 0.5^1 * ln 2
    losses = GAGeoCriterion(terms=("loss_class",), focal_alpha=0.5, focal_gamma=1.0)(
        box_outputs(), {"target_box": torch.tensor([TARGET])})
    assert float(losses["loss_class"]) == pytest.approx(0.25 * math.log(2), rel=1e-6)


def test_box_metric_entries_are_means_over_the_samples():
    """Three samples with centre offsets 0.1 (x), 0.2 (y), 0: bbox_center_l1 = 0.3 / 3, sizes exact."""
    outputs = {"pred_boxes": torch.tensor([[[0.5, 0.5, 0.2, 0.2]], [[0.3, 0.3, 0.2, 0.2]], [TARGET]]),
               "class_logits": torch.zeros(3, 1, 1)}
    batch = {"target_box": torch.tensor([[0.6, 0.5, 0.2, 0.2], [0.3, 0.5, 0.2, 0.2], TARGET])}
    losses = GAGeoCriterion(terms=("loss_bbox",))(outputs, batch)
    assert float(losses["bbox_center_l1"]) == pytest.approx(0.1, rel=1e-6)
    assert float(losses["bbox_size_l1"]) == pytest.approx(0.0, abs=1e-7)


# -------------------------------------------------------------------------------- supervised layers
def test_unbound_weight_lists_and_mappings_decide_the_pose_layers():
    """A weight list not yet bound to the network: its layers are the outputs' and the last of them has no
    pose terms; a mapping's last layer is its own largest, present in the outputs or not."""
    crit = GAGeoCriterion(terms=("loss_bbox", "loss_rotation"), supervision_weights=(0.25, 0.75))
    assert crit.expected_keys([4, 2]) == {"loss", "loss_bbox", "loss_rotation", "inter_2_loss_bbox",
                                          "inter_2_loss_rotation", "inter_4_loss_bbox"}
    outputs = {**box_outputs(), "rotation_matrix": torch.eye(3)[None]}
    outputs["aux_outputs"] = [{**outputs, "layer": 2}, {**outputs, "layer": 4}]
    batch = {"target_box": torch.tensor([TARGET]), "rotation": torch.tensor([RZ90])}
    losses = crit(outputs, batch)
    assert set(losses) >= {"inter_2_loss_rotation", "inter_4_loss_bbox"} and "inter_4_loss_rotation" not in losses
    assert float(losses["inter_2_loss_rotation"]) == pytest.approx(0.25 * 1.0, rel=1e-6)
    mapped = GAGeoCriterion(terms=("loss_bbox", "loss_rotation"), supervision_weights={2: 0.5, 4: 0.5, 6: 1.0})
    assert mapped.expected_keys([2, 4]) == {"loss", "loss_bbox", "loss_rotation", "inter_2_loss_bbox",
                                            "inter_2_loss_rotation", "inter_4_loss_bbox", "inter_4_loss_rotation"}
    assert "inter_4_loss_rotation" in mapped(outputs, batch)


def test_bind_network_and_the_module_repr():
    crit = GAGeoCriterion(weights={"loss_bbox": 2.5, "loss_rotation": 0.0}, supervision_weights=(0.25, 0.75))
    crit.bind_network(object())  # a network without supervised layers leaves the list as it is
    assert crit.supervision_weights == (0.25, 0.75)
    assert crit.extra_repr() == ("terms=(bbox=2.5, giou=2, class=2, mask_bce=2, mask_dice=5, heatmap=0.1, "
                                 "contrastive=0.1), supervision_weights=(0.25, 0.75)")
    crit.bind_network(SimpleNamespace(supervision_layers=[9, 3]))
    assert crit.supervision_weights == {3: 0.25, 9: 0.75}
    assert crit.extra_repr().endswith("supervision_weights={3: 0.25, 9: 0.75}")
    with pytest.raises(ValueError, match=re.escape("supervision_weights [0.25, 0.75] must have one weight")):
        GAGeoCriterion(supervision_weights=(0.25, 0.75)).bind_network(SimpleNamespace(supervision_layers=[1, 2, 3]))


def test_term_of_loss_keys():
    assert GAGeoCriterion.term_of("loss_giou") == "loss_giou"
    assert GAGeoCriterion.term_of("inter_4_loss_bbox") == "loss_bbox"
    assert GAGeoCriterion.term_of("inter_4_bbox_iou") is None and GAGeoCriterion.term_of("bbox_iou") is None


# --------------------------------------------------------------------------------------------- devices
def every_term_outputs():
    """Two samples, two queries (so masks are gathered), every input of every term, and supervised layer 1."""
    outputs = {"pred_boxes": torch.tensor([[FAR, TARGET], [TARGET, FAR]]),
               "class_logits": torch.tensor([[[0.5], [-0.5]], [[1.0], [0.0]]]),
               "mask_logits": torch.linspace(-2, 2, 2 * 2 * 4 * 4).view(2, 2, 4, 4),
               "heatmap_logits": torch.linspace(-1, 1, 2 * 3 * 3).view(2, 3, 3),
               "position": torch.tensor([[0.2, 0.3], [0.6, 0.9]]),
               "rotation_matrix": torch.tensor([RZ90, RZ90]).transpose(1, 2).contiguous(),
               "contrastive_loss": torch.tensor(0.75)}
    outputs["aux_outputs"] = [{**{k: v for k, v in outputs.items() if k != "contrastive_loss"}, "layer": 1}]
    target_mask = torch.zeros(2, 1, 8, 8)
    target_mask[:, :, 2:6, 1:5] = 1
    batch = {"target_box": torch.tensor([TARGET, TARGET]), "target_mask": target_mask,
             "camera_position": torch.tensor([[0.1, 0.4], [0.7, 0.8]]), "rotation": torch.eye(3).expand(2, 3, 3),
             "has_pose": [True, False], "has_rotation": torch.tensor([False, True])}
    return outputs, batch


def test_the_default_device_changes_nothing():
    """Every tensor is made on the outputs' device: with the default device set to 'meta' every entry is the
    same number on the CPU (a stray default-device tensor would be meta and fail or differ)."""
    outputs, batch = every_term_outputs()
    crit = GAGeoCriterion(supervision_weights={1: 0.5, 2: 1.0})
    reference = crit(outputs, batch)
    with torch.device("meta"):
        moved = crit(outputs, batch)
    assert set(moved) == set(reference)
    for key, value in reference.items():
        assert moved[key].device.type == "cpu" and torch.equal(moved[key], value), key
    # no active term: the total is a zero on the outputs' device
    silent, boxes, target = GAGeoCriterion(weights=dict.fromkeys(TERMS, 0.0)), box_outputs(), torch.tensor([TARGET])
    with torch.device("meta"):
        total = silent(boxes, {"target_box": target})["loss"]
    assert total.device.type == "cpu" and total.shape == () and float(total) == 0.0


def test_meta_outputs_with_a_cpu_batch_stay_on_meta():
    """A supervised layer's stage (no metric entries, so no host sync) on meta tensors, standing in for an
    accelerator, with the batch left on the CPU: every term is computed on meta."""
    outputs, batch = every_term_outputs()
    preds = {k: outputs[k][:, :1].to("meta") if k in ("pred_boxes", "class_logits", "mask_logits")
             else outputs[k].to("meta") for k in ("pred_boxes", "class_logits", "mask_logits", "heatmap_logits",
                                                  "rotation_matrix")}
    crit = GAGeoCriterion()
    stage = {"preds": preds, "terms": crit.layer_terms(pose=True), "with_metrics": False,
             "where": "outputs['aux_outputs'][0] (layer 1)", "layer": 1}
    cache = {"target_box": batch["target_box"].to("meta"), "masks": {}}
    found = crit._stages([stage], batch, cache)[0]
    assert set(found) == {"loss_bbox", "loss_giou", "loss_class", "loss_mask_bce", "loss_mask_dice", "loss_heatmap",
                          "loss_rotation"}
    assert {value.device.type for value in found.values()} == {"meta"}
