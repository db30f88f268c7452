"""Hand-computed oracles for every loss term and every matcher cost, in float32 and float64 (issue 32).

What ``tests/test_criterion_oracles.py`` does not pin: each matcher cost term alone (class, bbox L1, GIoU)
with its weight, assignments on 1 x 2 / 2 x 3 cost matrices where the weights decide (and ties); the focal
objectness per element on both labels and on the ``alpha >= 0`` branch at alpha = 0; Dice with its smooth
term; the heatmap target (linspace grid, nearest cell forced to 1, ``>= 1`` positives) and its log1p focal
loss with valid flags; the rotation cosine's clamp from both sides; the target-box tolerance +-1e-4 from
both sides; the bilinear-then-``> 0.5`` target-mask rule exactly at 0.5; the sanitising of non-finite
predictions; and the MoCo InfoNCE on hand-set encoders and queue. Every expected number is worked out here
with ``math`` (never by calling the code under test or a copy of it).
"""

from __future__ import annotations

import math

import pytest
import torch

from gageo.losses import GAGeoCriterion
from gageo.losses.functional import (
    dice_loss,
    dice_loss_layers,
    heatmap_focal_loss,
    heatmap_focal_loss_layers,
    heatmap_target,
    masked_mean,
    masked_mean_layers,
    resize_target_mask,
    rotation_cosine,
    rotation_geodesic_angle,
    sanitize_class_logits,
    sanitize_pred_boxes,
    sigmoid_focal_loss,
    sigmoid_focal_loss_sum,
    validate_target_boxes,
)
from gageo.losses.matcher import HungarianMatcher

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 2e-6, torch.float64: 1e-12}


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def focal(x: float, t: float, alpha: float = 0.25, gamma: float = 2.0) -> float:
    """RetinaNet focal loss of one logit, by hand."""
    p = sigmoid(x)
    ce = -(t * math.log(p) + (1 - t) * math.log(1 - p))
    p_t = p * t + (1 - p) * (1 - t)
    loss = ce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss *= alpha * t + (1 - alpha) * (1 - t)
    return loss


# ------------------------------------------------------------------------------------------------ matcher
TARGET = [0.5, 0.5, 0.2, 0.2]  # xyxy (0.4, 0.4, 0.6, 0.6), area 0.04
# q0 exact: L1 0, GIoU 1.  q1 (0.6, 0.5, 0.2, 0.4) = xyxy (0.5, 0.3, 0.7, 0.7): L1 0.1 + 0.2 = 0.3;
# inter (0.5..0.6) x (0.4..0.6) = 0.02, union 0.04 + 0.08 - 0.02 = 0.1, IoU 0.2; enclosure (0.4..0.7) x
# (0.3..0.7) = 0.12 -> GIoU 0.2 - 0.02 / 0.12 = 1/30.  q2 (0.9, 0.9, 0.1, 0.1) = xyxy (0.85..0.95): apart,
# L1 0.4 + 0.4 + 0.1 + 0.1 = 1.0; enclosure (0.4..0.95)^2 = 0.3025, union 0.05 -> GIoU -0.2525 / 0.3025.
BOXES = [[0.5, 0.5, 0.2, 0.2], [0.6, 0.5, 0.2, 0.4], [0.9, 0.9, 0.1, 0.1]]
L1 = [0.0, 0.3, 1.0]
GIOU = [1.0, 1 / 30, -0.2525 / 0.3025]
LOGITS = [0.0, math.log(3.0), -math.log(3.0)]  # sigmoid 0.5, 0.75, 0.25
PROB = [0.5, 0.75, 0.25]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(("weights", "per_query"), [
    ((0.0, 1.0, 0.0), L1),                                    # bbox L1 alone
    ((0.0, 3.0, 0.0), [3 * v for v in L1]),                   # its weight scales it
    ((0.0, 0.0, 1.0), [-g for g in GIOU]),                    # GIoU alone: minus the GIoU
    ((0.0, 0.0, 2.5), [-2.5 * g for g in GIOU]),
    ((1.0, 0.0, 0.0), [-p for p in PROB]),                    # class alone: minus the sigmoid
    ((4.0, 0.0, 0.0), [-4 * p for p in PROB]),
    ((1.0, 5.0, 2.0), [5 * a - 2 * g - p for a, g, p in zip(L1, GIOU, PROB)]),  # the official weights
])
def test_each_matcher_cost_term_with_its_weight(dtype, weights, per_query):
    cost_class, cost_bbox, cost_giou = weights
    matcher = HungarianMatcher(cost_class=cost_class, cost_bbox=cost_bbox, cost_giou=cost_giou)
    boxes = torch.tensor([BOXES], dtype=dtype)
    logits = torch.tensor([LOGITS], dtype=dtype)[..., None]
    costs = matcher.cost_matrix(boxes, logits, torch.tensor([TARGET], dtype=dtype))
    assert tuple(costs.shape) == (1, 3)
    assert costs[0].tolist() == pytest.approx(per_query, abs=10 * TOL[torch.float32])
    assert int(matcher(boxes, logits, torch.tensor([TARGET], dtype=dtype))[0]) == min(range(3), key=per_query.__getitem__)


# Dyadic boxes (exact in float32): target (0.5, 0.5, 0.25, 0.25) = xyxy (0.375..0.625)^2, area 1/16.
# q0 (0.5, 0.5, 0.5, 0.5) contains it: L1 0.5, IoU (1/16) / (1/4) = 0.25 = GIoU (enclosure = union).
# q1 (0.75, 0.5, 0.25, 0.25) touches it at x = 0.625: L1 0.25, IoU 0, enclosure 1/2 x 1/4 = union -> GIoU 0.
TARGET_D = [0.5, 0.5, 0.25, 0.25]
GIOU_VS_L1 = [[0.5, 0.5, 0.5, 0.5], [0.75, 0.5, 0.25, 0.25]]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(("weights", "expected_costs", "winner"), [
    ((1.0, 5.0, 2.0), [5 * 0.5 - 2 * 0.25 - 0.5, 5 * 0.25 - 0.0 - 0.5], 1),   # 1.5 vs 0.75: L1 decides
    ((1.0, 5.0, 10.0), [5 * 0.5 - 10 * 0.25 - 0.5, 5 * 0.25 - 0.5], 0),      # -0.5 vs 0.75: GIoU decides
    ((1.0, 0.0, 2.0), [-2 * 0.25 - 0.5, -0.5], 0),                           # no L1: GIoU alone
    ((1.0, 2.0, 2.0), [2 * 0.5 - 0.5 - 0.5, 2 * 0.25 - 0.5], 0),             # 0 vs 0: a tie -> query 0
    ((3.0, 2.0, 2.0), [2 * 0.5 - 0.5 - 1.5, 2 * 0.25 - 1.5], 0),             # the class cost shifts both alike
])
def test_the_weights_decide_the_assignment_1x2(dtype, weights, expected_costs, winner):
    matcher = HungarianMatcher(*weights)
    boxes = torch.tensor([GIOU_VS_L1], dtype=dtype)
    logits = torch.zeros(1, 2, 1, dtype=dtype)
    target = torch.tensor([TARGET_D], dtype=dtype)
    costs = matcher.cost_matrix(boxes, logits, target)
    assert costs[0].tolist() == expected_costs  # dyadic: exact
    assert matcher(boxes, logits, target).tolist() == [winner]
    # the same two queries in the other order: the winner follows its box (a tie still goes to query 0)
    swapped = matcher(boxes.flip(1), logits, target).tolist()
    assert swapped == [0 if expected_costs[0] == expected_costs[1] else 1 - winner]


@pytest.mark.parametrize("dtype", DTYPES)
def test_class_weight_decides_a_2x3_assignment(dtype):
    """Two samples x three queries. Sample 0: q0 the exact box with logit -3, q1 the L1-0.3 box with logit
    +3, q2 far. Sample 1: the queries in the order (far, exact, L1-0.3) and logits (3, -3, 0)."""
    s3 = sigmoid(3.0)
    boxes = torch.tensor([BOXES, [BOXES[2], BOXES[0], BOXES[1]]], dtype=dtype)
    logits = torch.tensor([[-3.0, 3.0, 0.0], [3.0, -3.0, 0.0]], dtype=dtype)[..., None]
    target = torch.tensor([TARGET, TARGET], dtype=dtype)
    # default weights (1, 5, 2): s0 costs q0 -2 - (1 - s3), q1 1.5 - 1/15 - s3, q2 5 - 2 GIOU[2] - 0.5
    default = HungarianMatcher()
    expected0 = [-2 - (1 - s3), 1.5 - 2 / 30 - s3, 5.0 - 2 * GIOU[2] - 0.5]
    costs = default.cost_matrix(boxes, logits, target)
    assert costs[0].tolist() == pytest.approx(expected0, abs=1e-5)
    assert costs[1].tolist() == pytest.approx([5.0 - 2 * GIOU[2] - s3, -2 - (1 - s3), 1.5 - 2 / 30 - 0.5], abs=1e-5)
    assert default(boxes, logits, target).tolist() == [0, 1]
    # class weight 10: s0 q1 = 1.5 - 1/15 - 10 s3 = -8.09 beats q0 = -2 - 10 (1 - s3) = -2.47
    heavy = HungarianMatcher(cost_class=10.0)
    # s1 under class weight 10: q0 (far, logit 3) = 5 - 2 GIOU[2] - 10 s3 = -2.86, q1 (exact, logit -3)
    # = -2 - 10 (1 - s3) = -2.47, q2 (L1 0.3, logit 0) = 1.5 - 1/15 - 5 = -3.57: q2
    assert heavy(boxes, logits, target).tolist() == [1, 2]
    assert heavy.cost_matrix(boxes, logits, target)[1].tolist() == pytest.approx(
        [5.0 - 2 * GIOU[2] - 10 * s3, -2 - 10 * (1 - s3), 1.5 - 2 / 30 - 5.0], abs=1e-5)


def test_matcher_one_query_non_finite_inputs_and_shape_checks():
    matcher = HungarianMatcher()
    assert matcher(torch.rand(3, 1, 4), torch.rand(3, 1, 1), torch.tensor([TARGET] * 3)).tolist() == [0, 0, 0]
    # NaN boxes become (0.5, 0.5, 0.5, 0.5), +inf logits 30, -inf -30 (costs stay finite)
    boxes = torch.tensor([[[float("nan")] * 4, [0.5, 0.5, 0.5, 0.5]]])
    logits = torch.tensor([[[float("-inf")], [30.0]]])
    costs = matcher.cost_matrix(boxes, logits, torch.tensor([TARGET]))
    assert costs[0, 0] > costs[0, 1] and bool(torch.isfinite(costs).all())
    assert matcher(boxes, logits, torch.tensor([TARGET])).tolist() == [1]
    with pytest.raises(ValueError, match=r"\[B,Q,4\]"):
        matcher(torch.rand(2, 3), torch.rand(2, 3, 1), torch.rand(2, 4))
    with pytest.raises(ValueError, match="does not match"):
        matcher(torch.rand(2, 3, 4), torch.rand(2, 2, 1), torch.rand(2, 4))
    # the official per-sample scipy assignment (used where a cost is not finite) picks the least cost
    inf_costs = torch.tensor([[2.0, float("inf"), 1.0], [0.5, 3.0, 4.0]])
    assert HungarianMatcher.scipy_assignment(torch.tensor([[2.0, 0.5, 1.0], [0.5, 3.0, 4.0]])).tolist() == [1, 0]
    with pytest.raises(ValueError):
        HungarianMatcher.scipy_assignment(torch.full((1, 2), float("nan")))
    assert HungarianMatcher.scipy_assignment(inf_costs).tolist() == [2, 0]


# ------------------------------------------------------------------------------------- focal objectness
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(("alpha", "gamma"), [(0.25, 2.0), (0.5, 1.0), (0.0, 2.0), (-1.0, 2.0), (0.25, 0.0)])
def test_sigmoid_focal_loss_per_element(dtype, alpha, gamma):
    xs = [-2.0, 0.0, 1.5, 3.0]
    ts = [1.0, 0.0, 1.0, 0.0]
    out = sigmoid_focal_loss(torch.tensor(xs, dtype=dtype), torch.tensor(ts, dtype=dtype), alpha, gamma)
    expected = [focal(x, t, alpha, gamma) for x, t in zip(xs, ts)]
    assert out.tolist() == pytest.approx(expected, rel=1e-5 if dtype == torch.float32 else 1e-12)
    total = sigmoid_focal_loss_sum(torch.tensor(xs, dtype=dtype), torch.tensor(ts, dtype=dtype), alpha, gamma)
    assert float(total) == pytest.approx(sum(expected), rel=1e-5)


def test_focal_alpha_zero_is_weighted_not_skipped():
    # alpha = 0 is on the ``alpha >= 0`` branch: positives weigh 0, negatives 1 - 0 = 1
    pos = sigmoid_focal_loss(torch.tensor([0.0]), torch.tensor([1.0]), alpha=0.0, gamma=2.0)
    neg = sigmoid_focal_loss(torch.tensor([0.0]), torch.tensor([0.0]), alpha=0.0, gamma=2.0)
    assert float(pos) == 0.0
    assert float(neg) == pytest.approx(math.log(2) * 0.25, rel=1e-6)
    # a negative alpha switches the weighting off: ln 2 * 0.5^2 on both labels
    off = sigmoid_focal_loss(torch.tensor([0.0, 0.0]), torch.tensor([1.0, 0.0]), alpha=-0.5, gamma=2.0)
    assert off.tolist() == pytest.approx([math.log(2) * 0.25] * 2, rel=1e-6)


def test_criterion_class_term_labels_the_matched_query_only():
    """Two queries: the matcher picks q1 (exact box); its logit 1.0 is the positive, q0's -1.0 a negative.
    loss_class = (focal(-1, 0) + focal(1, 1)) / num_boxes (1); in float64 and float32 alike."""
    for dtype in DTYPES:
        outputs = {"pred_boxes": torch.tensor([[[0.2, 0.2, 0.1, 0.1], TARGET]], dtype=dtype),
                   "class_logits": torch.tensor([[[-1.0], [1.0]]], dtype=dtype),
                   "mask_logits": torch.zeros(1, 2, 4, 4, dtype=dtype)}
        batch = {"target_box": torch.tensor([TARGET]), "target_mask": torch.zeros(1, 1, 4, 4)}
        losses = GAGeoCriterion(terms=("loss_bbox", "loss_giou", "loss_class"))(outputs, batch)
        assert float(losses["loss_class"]) == pytest.approx(focal(-1.0, 0.0) + focal(1.0, 1.0), rel=1e-6)
        assert float(losses["loss_bbox"]) == pytest.approx(0.0, abs=1e-7)
        assert float(losses["loss_giou"]) == pytest.approx(0.0, abs=1e-6)
        # the weighted total: 5 * 0 + 2 * 0 + 2 * class
        assert float(losses["loss"]) == pytest.approx(2 * (focal(-1.0, 0.0) + focal(1.0, 1.0)), abs=2e-6)


@pytest.mark.parametrize("dtype", DTYPES)
def test_box_terms_divide_by_the_batch_size(dtype):
    # s0: pred (0.5,0.5,0.4,0.2) vs target (0.5,0.5,0.2,0.2): L1 0.2; xyxy (0.3,0.4,0.7,0.6) contains the
    # target: IoU 0.04 / 0.08 = 0.5 = GIoU. s1 exact. -> loss_bbox 0.2 / 2, loss_giou (1 - 0.5) / 2
    outputs = {"pred_boxes": torch.tensor([[[0.5, 0.5, 0.4, 0.2]], [TARGET]], dtype=dtype),
               "class_logits": torch.zeros(2, 1, 1, dtype=dtype)}
    batch = {"target_box": torch.tensor([TARGET, TARGET])}
    losses = GAGeoCriterion(terms=("loss_bbox", "loss_giou"))(outputs, batch)
    assert float(losses["loss_bbox"]) == pytest.approx(0.1, rel=1e-6)
    assert float(losses["loss_giou"]) == pytest.approx(0.25, rel=1e-6)
    assert float(losses["loss"]) == pytest.approx(5 * 0.1 + 2 * 0.25, rel=1e-6)
    assert float(losses["bbox_iou"]) == pytest.approx(0.75, rel=1e-6)


# ------------------------------------------------------------------------------------------- masks / Dice
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("smooth", [1.0, 0.5])
def test_dice_loss_by_hand(dtype, smooth):
    prob = torch.tensor([[[0.5, 1.0], [0.0, 0.25]], [[0.0, 0.0], [0.0, 0.0]]], dtype=dtype)
    target = torch.tensor([[[1.0, 1.0], [0.0, 0.0]], [[0.0, 1.0], [0.0, 0.0]]], dtype=dtype)
    # s0: sum(p t) = 1.5, sum p = 1.75, sum t = 2; s1: 0, 0, 1
    d0 = 1 - (2 * 1.5 + smooth) / (1.75 + 2 + smooth)
    d1 = 1 - (0 + smooth) / (0 + 1 + smooth)
    assert float(dice_loss(prob, target, smooth)) == pytest.approx((d0 + d1) / 2, rel=1e-6)
    layers = dice_loss_layers(torch.stack([prob, 1 - prob]), target, smooth)
    # layer 1: s0 p = (0.5, 0, 1, 0.75): sum(p t) 0.5, sum p 2.25; s1 p = 1: sum(p t) 1, sum p 4
    e0 = 1 - (2 * 0.5 + smooth) / (2.25 + 2 + smooth)
    e1 = 1 - (2 * 1 + smooth) / (4 + 1 + smooth)
    assert layers.tolist() == pytest.approx([(d0 + d1) / 2, (e0 + e1) / 2], rel=1e-6)


def test_target_mask_resize_threshold_is_strictly_above_half():
    # 4 x 4 -> 2 x 2 bilinear (align_corners=False) averages each 2 x 2 block: 2 of 4 set = 0.5 (not
    # foreground), 3 of 4 = 0.75 (foreground), 4 of 4 = 1, 1 of 4 = 0.25
    mask = torch.zeros(1, 1, 4, 4)
    mask[0, 0, 0, 0:2] = 1                 # top-left block: 2 of 4
    mask[0, 0, 0:2, 2:4] = 1
    mask[0, 0, 1, 3] = 0                   # top-right block: 3 of 4
    mask[0, 0, 2:4, 0:2] = 1               # bottom-left: 4 of 4
    mask[0, 0, 3, 3] = 1                   # bottom-right: 1 of 4
    assert resize_target_mask(mask, (2, 2)).tolist() == [[[0.0, 1.0], [1.0, 0.0]]]
    # same size: only > 0.5 (a soft 0.5 is background), [B,H,W] accepted
    soft = torch.tensor([[[0.5, 0.51], [0.0, 1.0]]])
    assert resize_target_mask(soft, (2, 2)).tolist() == [[[0.0, 1.0], [0.0, 1.0]]]
    with pytest.raises(ValueError, match=r"\[B,1,H,W\]"):
        resize_target_mask(torch.zeros(1, 2, 4, 4), (2, 2))


def test_mask_bce_and_dice_terms_of_the_criterion_by_hand():
    """Mask logits ln 3 on the left column, -ln 3 on the right (prob 0.75 / 0.25), target left column of a
    2 x 2 mask: BCE = -ln 0.75 everywhere; Dice = 1 - (2 * 1.5 + 1) / (2 + 2 + 1) = 0.2."""
    logits = torch.tensor([[[[math.log(3), -math.log(3)], [math.log(3), -math.log(3)]]]])
    outputs = {"pred_boxes": torch.tensor([[TARGET]]), "class_logits": torch.zeros(1, 1, 1), "mask_logits": logits}
    target = torch.tensor([[[[1.0, 0.0], [1.0, 0.0]]]])
    losses = GAGeoCriterion(terms=("loss_mask_bce", "loss_mask_dice"))(outputs, {"target_box": torch.tensor([TARGET]),
                                                                               "target_mask": target})
    assert float(losses["loss_mask_bce"]) == pytest.approx(-math.log(0.75), rel=1e-6)
    assert float(losses["loss_mask_dice"]) == pytest.approx(0.2, rel=1e-6)
    assert float(losses["loss"]) == pytest.approx(2 * -math.log(0.75) + 5 * 0.2, rel=1e-6)
    assert float(losses["mask_iou"]) == pytest.approx(2 / (2 + 1e-8), rel=1e-7)  # prob 0.75 > 0.5: exact


# ---------------------------------------------------------------------------------------------- heatmap
def test_heatmap_target_grid_nearest_cell_and_gaussian():
    # 3 x 3 grid on linspace(0, 1, 3) = (0, 0.5, 1); position (x, y) = (0.5, 0.3), sigma 0.5
    target, row, col = heatmap_target(torch.tensor([[0.5, 0.3]], dtype=torch.float64), 3, 3, 0.5)
    assert (int(row[0]), int(col[0])) == (1, 1)  # round(0.3 * 2) = 1, round(0.5 * 2) = 1
    for r, gy in enumerate((0.0, 0.5, 1.0)):
        for c, gx in enumerate((0.0, 0.5, 1.0)):
            value = 1.0 if (r, c) == (1, 1) else math.exp(-((gx - 0.5) ** 2 + (gy - 0.3) ** 2) / (2 * 0.25))
            assert float(target[0, r, c]) == pytest.approx(value, rel=1e-12), (r, c)
    # the nearest cell rounds half to even (0.25 * 2 = 0.5 -> 0) and is clamped into the grid
    _, row, col = heatmap_target(torch.tensor([[0.25, 1.4], [-0.3, 0.75]]), 3, 3, 0.05)
    assert row.tolist() == [2, 2] and col.tolist() == [0, 0]
    # a non-square grid: 2 rows x 5 columns, x on 5 nodes, y on 2
    _, row, col = heatmap_target(torch.tensor([[0.6, 0.6]]), 2, 5, 0.1)
    assert (int(row[0]), int(col[0])) == (1, 2)  # round(0.6) = 1, round(0.6 * 4 = 2.4) = 2
    # sigma is floored at 1e-6 (no division by zero): only the node itself is 1
    target, _, _ = heatmap_target(torch.tensor([[0.0, 0.0]]), 2, 2, 0.0)
    assert target.tolist() == [[[1.0, 0.0], [0.0, 0.0]]]


@pytest.mark.parametrize("dtype", DTYPES)
def test_heatmap_focal_loss_by_hand(dtype):
    """2 x 2 grid (nodes 0 and 1), GT at node (x, y) = (1, 0), sigma 0.5, logits z: positives are the cells
    with target >= 1 (only that node); the others weigh (1 - t)^4 with t = exp(-d^2 / (2 sigma^2))."""
    logits = torch.tensor([[[0.0, 1.0], [-1.0, 2.0]]], dtype=dtype)
    loss, target, row, col = heatmap_focal_loss(logits, torch.tensor([[1.0, 0.0]], dtype=dtype), sigma=0.5)
    assert (int(row[0]), int(col[0])) == (0, 1)
    t_near = math.exp(-1 / 0.5)  # cells at distance 1: (0,0) and (1,1)
    t_far = math.exp(-2 / 0.5)  # (1,0): distance sqrt(2)
    pos = math.log(sigmoid(1.0)) * (1 - sigmoid(1.0)) ** 2
    neg = sum(math.log(1 - sigmoid(z)) * sigmoid(z) ** 2 * (1 - t) ** 4
              for z, t in ((0.0, t_near), (-1.0, t_far), (2.0, t_near)))
    assert float(loss) == pytest.approx(math.log1p(-(pos + neg) / 1), rel=1e-6)
    assert target.flatten().tolist() == pytest.approx([t_near, 1.0, t_far, t_near], rel=1e-6)


def test_heatmap_valid_flags_and_positive_count():
    # two samples, each GT on a node: positives 1 each. Sample 1 invalid -> only sample 0 counts, and
    # num_pos = 1 (not 2); all invalid -> a connected 0 (log1p(0))
    logits = torch.zeros(2, 2, 2, requires_grad=True)
    pos = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    # logits 0: every cell p = 1/2: pos log(1/2) / 4, neg log(1/2) / 4 (1 - t)^4
    t1, t2 = math.exp(-1 / (2 * 0.05**2)), math.exp(-2 / (2 * 0.05**2))
    one = -(math.log(0.5) / 4) * (1 + 2 * (1 - t1) ** 4 + (1 - t2) ** 4)
    both, _, _, _ = heatmap_focal_loss(logits, pos)
    assert float(both.detach()) == pytest.approx(math.log1p(2 * one / 2), rel=1e-6)
    first, _, _, _ = heatmap_focal_loss(logits, pos, valid=torch.tensor([True, False]))
    assert float(first.detach()) == pytest.approx(math.log1p(one), rel=1e-6)
    none, _, _, _ = heatmap_focal_loss(logits, pos, valid=torch.tensor([False, False]))
    assert float(none.detach()) == 0.0
    none.backward()
    assert logits.grad is not None
    with pytest.raises(ValueError, match=r"\[B,H,W\]"):
        heatmap_focal_loss(torch.zeros(2, 2), pos)


def test_heatmap_positive_threshold_is_ge_one():
    """The GT on a node gives exactly 1 there (the gaussian and the forced cell agree); a GT between nodes
    leaves the gaussian below 1 everywhere except the forced nearest cell, still one positive."""
    logits = torch.full((1, 2, 2), 3.0)
    on_node, target_on, _, _ = heatmap_focal_loss(logits, torch.tensor([[0.0, 0.0]]), sigma=1.0)
    between, target_between, _, _ = heatmap_focal_loss(logits, torch.tensor([[0.25, 0.0]]), sigma=1.0)
    assert float((target_on >= 1).sum()) == 1 and float((target_between >= 1).sum()) == 1
    p = sigmoid(3.0)
    pos = math.log(p) * (1 - p) ** 2
    # on node: others at distances 1, 1, sqrt 2 with sigma 1
    neg_on = math.log(1 - p) * p**2 * ((1 - math.exp(-0.5)) ** 4 * 2 + (1 - math.exp(-1.0)) ** 4)
    assert float(on_node) == pytest.approx(math.log1p(-(pos + neg_on)), rel=1e-6)
    # between: forced (0,0); (0,1) at 0.75; (1,0) at sqrt(0.25^2 + 1); (1,1) at sqrt(0.75^2 + 1)
    d = [0.75**2, 0.25**2 + 1, 0.75**2 + 1]
    neg_between = math.log(1 - p) * p**2 * sum((1 - math.exp(-x / 2)) ** 4 for x in d)
    assert float(between) == pytest.approx(math.log1p(-(pos + neg_between)), rel=1e-6)


# --------------------------------------------------------------------------------------------- rotation
def rz(theta: float) -> list[list[float]]:
    c, s = math.cos(theta), math.sin(theta)
    return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


def test_rotation_cosine_clamp_from_both_sides_float64():
    eye = torch.eye(3, dtype=torch.float64)[None]
    # 1 - cos(theta) = 2e-7: inside the clamp, kept; 0.5e-7: above 1 - 1e-7, clamped to it
    inside, above = math.acos(1 - 2e-7), math.acos(1 - 0.5e-7)
    cos_in = rotation_cosine(eye, torch.tensor([rz(inside)], dtype=torch.float64))
    cos_above = rotation_cosine(eye, torch.tensor([rz(above)], dtype=torch.float64))
    # trace = 1 + 2 cos(theta): (trace - 1) / 2 = cos(theta)
    assert float(cos_in) == pytest.approx(1 - 2e-7, abs=1e-15) and float(cos_in) < 1 - 1e-7
    assert float(cos_above) == 1 - 1e-7
    # the other end: a half turn minus a hair stays, a half turn is clamped to -1 + 1e-7
    near = math.acos(-1 + 2e-7)
    assert float(rotation_cosine(eye, torch.tensor([rz(near)], dtype=torch.float64))) == pytest.approx(-1 + 2e-7, abs=1e-15)
    assert float(rotation_cosine(eye, torch.tensor([rz(math.pi)], dtype=torch.float64))) == -1 + 1e-7
    # a quarter turn: cos 0; eps is a parameter
    assert float(rotation_cosine(eye, torch.tensor([rz(math.pi / 2)], dtype=torch.float64))) == pytest.approx(0, abs=1e-15)
    assert float(rotation_cosine(eye, eye, eps=0.25)) == 0.75
    # the product is R_pred^T R_gt: pred Rz(a), gt Rz(b) -> cos(b - a), not cos(a + b)
    a, b = 0.3, 1.0
    got = rotation_cosine(torch.tensor([rz(a)], dtype=torch.float64), torch.tensor([rz(b)], dtype=torch.float64))
    assert float(got) == pytest.approx(math.cos(b - a), abs=1e-14)


def test_rotation_cosine_float32_and_angle():
    eye = torch.eye(3)[None]
    bound = float(torch.tensor(1 - 1e-7, dtype=torch.float32))  # 1 - 1e-7 as float32 holds it: 0.99999988
    assert float(rotation_cosine(eye, eye)) == bound
    assert float(rotation_geodesic_angle(eye, eye)) == pytest.approx(math.acos(bound), rel=1e-4)
    # a rotation about x mixing two axes: Rx(t) vs identity, t = 1.2 rad -> angle 1.2
    c, s = math.cos(1.2), math.sin(1.2)
    rx = torch.tensor([[[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]])
    assert float(rotation_geodesic_angle(eye, rx)) == pytest.approx(1.2, rel=1e-5)


def test_masked_means_by_hand():
    values = torch.tensor([1.0, 2.0, 4.0])
    assert float(masked_mean(values, None)) == pytest.approx(7 / 3)
    assert float(masked_mean(values, torch.tensor([True, False, True]))) == 2.5
    assert float(masked_mean(values, torch.tensor([False, False, False]))) == 0.0
    layers = torch.tensor([[1.0, 2.0, 4.0], [3.0, 5.0, 9.0]])
    assert masked_mean_layers(layers, torch.tensor([False, True, True])).tolist() == [3.0, 7.0]
    assert masked_mean_layers(layers, None).tolist() == pytest.approx([7 / 3, 17 / 3])
    assert masked_mean_layers(layers, torch.tensor([False] * 3)).tolist() == [0.0, 0.0]


def test_rotation_term_one_minus_cos_and_angle_per_valid_sample():
    eye = torch.eye(3).expand(3, 3, 3).clone()
    gt = torch.tensor([rz(0.5), rz(1.0), rz(2.0)])
    outputs = {"pred_boxes": torch.tensor([[TARGET]] * 3), "class_logits": torch.zeros(3, 1, 1),
               "rotation_matrix": eye}
    batch = {"target_box": torch.tensor([TARGET] * 3), "rotation": gt, "has_rotation": torch.tensor([True, False, True])}
    smooth = GAGeoCriterion(terms=("loss_rotation",))(outputs, batch)
    assert float(smooth["loss_rotation"]) == pytest.approx(((1 - math.cos(0.5)) + (1 - math.cos(2.0))) / 2, rel=1e-5)
    assert float(smooth["rotation_error_deg"]) == pytest.approx(math.degrees((0.5 + 2.0) / 2), rel=1e-5)
    angle = GAGeoCriterion(terms=("loss_rotation",), smooth_rotation=False)(outputs, batch)
    assert float(angle["loss_rotation"]) == pytest.approx((0.5 + 2.0) / 2, rel=1e-5)
    assert float(smooth["loss"]) == pytest.approx(0.1 * float(smooth["loss_rotation"]), rel=1e-6)


def test_heatmap_term_and_metric_entries_of_the_criterion():
    # 2 x 2 logits all 0 and GT at node (0, 0): the same value as test_heatmap_valid_flags (sigma 0.05)
    t1, t2 = math.exp(-1 / (2 * 0.05**2)), math.exp(-2 / (2 * 0.05**2))
    one = -(math.log(0.5) / 4) * (1 + 2 * (1 - t1) ** 4 + (1 - t2) ** 4)
    outputs = {"pred_boxes": torch.tensor([[TARGET]]), "class_logits": torch.zeros(1, 1, 1),
               "heatmap_logits": torch.zeros(1, 2, 2), "position": torch.tensor([[0.3, 0.4]])}
    batch = {"target_box": torch.tensor([TARGET]), "camera_position": torch.tensor([[0.0, 0.0]]),
             "has_pose": torch.tensor([True])}
    losses = GAGeoCriterion(terms=("loss_heatmap",))(outputs, batch)
    assert float(losses["loss_heatmap"]) == pytest.approx(math.log1p(one), rel=1e-6)
    assert float(losses["loss"]) == pytest.approx(0.1 * math.log1p(one), rel=1e-6)
    assert float(losses["pos_error"]) == pytest.approx(0.5, rel=1e-6)
    assert float(losses["heatmap_center_prob"]) == 0.5
    custom = GAGeoCriterion(terms=("loss_heatmap",), heatmap_sigma=0.5, heatmap_focal_alpha=1.0,
                            heatmap_focal_beta=2.0)(outputs, batch)
    # sigma 0.5, alpha 1, beta 2: pos log(1/2) / 2, neg log(1/2) / 2 (1 - t)^2
    n1, n2 = math.exp(-1 / 0.5), math.exp(-2 / 0.5)
    value = -(math.log(0.5) / 2) * (1 + 2 * (1 - n1) ** 2 + (1 - n2) ** 2)
    assert float(custom["loss_heatmap"]) == pytest.approx(math.log1p(value), rel=1e-6)


# --------------------------------------------------------------------------------- input sanitising
def test_target_box_tolerance_from_both_sides():
    ok = torch.tensor([[-0.5e-4, 0.5, 1.0 + 0.5e-4, 1e-6]])
    assert validate_target_boxes(ok).tolist() == [[0.0, 0.5, 1.0, pytest.approx(1e-6)]]
    for bad in ([-2e-4, 0.5, 0.5, 0.5], [0.5, 1.0 + 2e-4, 0.5, 0.5], [0.5, 0.5, 0.0, 0.5], [0.5, 0.5, 0.5, -0.1]):
        with pytest.raises(ValueError, match=r"batch\['target_box'\]\[1\]"):
            validate_target_boxes(torch.tensor([[0.5, 0.5, 0.5, 0.5], bad]))
    # NaN counts as 0.5 (accepted), +inf as 1, -inf as 0 in a position (accepted) or a size (refused)
    assert validate_target_boxes(torch.tensor([[float("nan"), float("inf"), 0.5, 0.5]])).tolist() == [[0.5, 1.0, 0.5, 0.5]]
    assert validate_target_boxes(torch.tensor([[float("-inf"), 0.5, 0.5, 0.5]])).tolist() == [[0.0, 0.5, 0.5, 0.5]]
    with pytest.raises(ValueError, match="w, h > 0"):
        validate_target_boxes(torch.tensor([[0.5, 0.5, float("-inf"), 0.5]]), field="x")


def test_prediction_and_logit_sanitising():
    boxes = torch.tensor([[float("nan"), float("inf"), float("-inf"), 1.5], [-0.25, 0.25, 0.75, 1.0]])
    assert sanitize_pred_boxes(boxes).tolist() == [[0.5, 1.0, 0.0, 1.0], [0.0, 0.25, 0.75, 1.0]]
    logits = torch.tensor([float("nan"), float("inf"), float("-inf"), 40.0, -2.0])
    assert sanitize_class_logits(logits).tolist() == [0.0, 30.0, -30.0, 40.0, -2.0]


# ------------------------------------------------------------------------------------- contrastive InfoNCE
def test_infonce_on_hand_set_encoders_and_queue():
    """in_dim = proj_dim = 2, queue of 2; both encoders the identity (ReLU between): q = normalise(relu(
    pooled reference)), k = normalise(relu(pooled query)); loss = -log softmax([q.k, q.n1, q.n2] / T)[0].
    The patch grid is 2 x 2 (N = 4) and a cell counts where the mask pooled onto it is > 0.5."""
    from gageo.models.heads.contrastive import ContrastiveHead

    torch.manual_seed(0)
    head = ContrastiveHead(2, proj_dim=2, queue_size=2, momentum=0.5, temperature=0.5)
    with torch.no_grad():
        for enc in (head.encoder_q, head.encoder_k):
            enc[0].weight.copy_(torch.eye(2))
            enc[0].bias.zero_()
            enc[2].weight.copy_(torch.eye(2))
            enc[2].bias.zero_()
        head.queue.copy_(torch.tensor([[0.0, 0.6], [1.0, 0.8]]))  # columns n1 = (0, 1), n2 = (0.6, 0.8)
    ref = torch.tensor([[[3.0, 0.0], [1.0, 1.0], [5.0, 5.0], [0.0, 4.0]]])  # 4 patches
    qry = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [2.0, 2.0], [0.0, 0.0]]])
    ref_mask = torch.zeros(1, 1, 4, 4)
    ref_mask[0, 0, 0:2, 0:2] = 1          # cell (0,0): full
    ref_mask[0, 0, 0:2, 2] = 1            # cell (0,1): half (0.5) -> not counted
    ref_mask[0, 0, 2:4, 2:4] = 1
    ref_mask[0, 0, 3, 3] = 0              # cell (1,1): 3/4 -> counted
    qry_mask = torch.ones(1, 1, 4, 4)
    # reference pooled: mean of patches 0 and 3 = (1.5, 2) -> q = (0.6, 0.8); query pooled: mean of all =
    # (0.75, 0.75) -> k = (1, 1) / sqrt 2
    loss = head(ref, qry, ref_mask, qry_mask, update=False)
    qk = (0.6 + 0.8) / math.sqrt(2)
    logits = [qk / 0.5, 0.8 / 0.5, (0.36 + 0.64) / 0.5]
    expected = -logits[0] + math.log(sum(math.exp(v) for v in logits))
    assert float(loss.detach()) == pytest.approx(expected, rel=1e-6)
    # update=True: the EMA step keeps encoder_k (equal weights), then k is enqueued at the pointer (0)
    loss_updated = head(ref, qry, ref_mask, qry_mask, update=True)
    assert float(loss_updated.detach()) == pytest.approx(expected, rel=1e-6)
    assert head.queue[:, 0].tolist() == pytest.approx([1 / math.sqrt(2)] * 2) and int(head.queue_ptr) == 1


# ------------------------------------------------------------- defaults, layer axes, devices (mutation run)
def heatmap_focal_by_hand(layers, positions, height, width, sigma=0.05, alpha=2.0, beta=4.0, valid=None):
    """The log1p-damped CornerNet focal loss of each layer, cell by cell with ``math``: ``layers`` [L][B][H][W]
    logits, ``positions`` [(x, y)]; the nearest node (rounded half to even, clamped) is the one positive,
    every other cell a negative weighted (1 - t)^beta with t = exp(-d^2 / (2 sigma^2)); the sum over the valid
    samples is divided by their positive count (at least 1)."""
    ys = [r / (height - 1) for r in range(height)]
    xs = [c / (width - 1) for c in range(width)]
    valid = [True] * len(positions) if valid is None else valid
    num_pos = max(sum(valid), 1)
    out = []
    for grid in layers:
        total = 0.0
        for b, (x, y) in enumerate(positions):
            if not valid[b]:
                continue
            col = min(max(round(x * (width - 1)), 0), width - 1)
            row = min(max(round(y * (height - 1)), 0), height - 1)
            for r in range(height):
                for c in range(width):
                    p = sigmoid(grid[b][r][c])
                    if (r, c) == (row, col):
                        total += math.log(p) * (1 - p) ** alpha
                    else:
                        t = math.exp(-((xs[c] - x) ** 2 + (ys[r] - y) ** 2) / (2 * sigma * sigma))
                        total += math.log(1 - p) * p**alpha * (1 - t) ** beta
        out.append(math.log1p(-total / num_pos))
    return out


# 2 layers x 2 samples on a 3 x 21 grid (x nodes 0.05 apart, so sigma 0.05 reaches the neighbours); no
# position sits on a node, so the forced cell is the only one with target 1
HM_POS = [(0.52, 0.1), (0.13, 0.95)]
HM_LAYERS = [
    [[[0.1 * c - 1.0 + 0.5 * r for c in range(21)] for r in range(3)],
     [[0.6 - 0.07 * c - 0.3 * r for c in range(21)] for r in range(3)]],
    [[[0.5 - 0.05 * c for c in range(21)] for r in range(3)],
     [[-2.0 + 0.15 * c + r for c in range(21)] for r in range(3)]],
]


@pytest.mark.parametrize("dtype", DTYPES)
def test_heatmap_focal_loss_layers_defaults_and_each_layer_on_its_own(dtype):
    """The defaults are the official sigma 0.05, alpha 2, beta 4; each layer's loss sums only its own cells
    (two layers with different logits give their own values); float32 whatever the input dtype."""
    logits = torch.tensor(HM_LAYERS, dtype=dtype)
    loss, target, row, col = heatmap_focal_loss_layers(logits, torch.tensor(HM_POS, dtype=dtype))
    assert loss.dtype == torch.float32 and target.dtype == torch.float32
    assert loss.tolist() == pytest.approx(heatmap_focal_by_hand(HM_LAYERS, HM_POS, 3, 21), rel=1e-5)
    assert row.tolist() == [0, 2] and col.tolist() == [10, 3]  # round(0.2), round(1.9); round(10.4), round(2.6)


def test_heatmap_focal_loss_passes_alpha_and_beta_and_keeps_the_positive_out_of_the_negatives():
    """beta = 0 weighs every negative 1, so the positive cell (target 1, (1 - 1)^0 = 1) must not be a
    negative too; heatmap_focal_loss passes its own alpha and beta through."""
    grid = [[[0.3, -1.0, 2.0], [1.5, 0.0, -0.5]], [[-0.2, 0.8, 1.1], [0.4, -1.3, 0.9]]]
    pos = [(0.4, 0.3), (0.9, 0.8)]
    for alpha, beta in ((1.5, 0.0), (2.0, 2.5), (0.5, 1.0)):
        loss, _, _, _ = heatmap_focal_loss(torch.tensor(grid), torch.tensor(pos), sigma=0.3, alpha=alpha, beta=beta)
        expected = heatmap_focal_by_hand([grid], pos, 2, 3, sigma=0.3, alpha=alpha, beta=beta)[0]
        assert float(loss) == pytest.approx(expected, rel=1e-5), (alpha, beta)


def test_heatmap_focal_loss_layers_valid_as_numbers_and_shape_error():
    """A 0/1 valid mask of float64 numbers masks as the bools do and the loss stays float32."""
    loss, _, _, _ = heatmap_focal_loss_layers(torch.tensor(HM_LAYERS), torch.tensor(HM_POS),
                                              valid=torch.tensor([1.0, 0.0], dtype=torch.float64))
    assert loss.dtype == torch.float32
    expected = heatmap_focal_by_hand(HM_LAYERS, HM_POS, 3, 21, valid=[True, False])
    assert loss.tolist() == pytest.approx(expected, rel=1e-5)
    with pytest.raises(ValueError, match=r"heatmap_logits must be \[L,B,H,W\]; got \(2, 3\)"):
        heatmap_focal_loss_layers(torch.zeros(2, 3), torch.zeros(2, 2))


def test_heatmap_target_clamps_the_nearest_cell_into_the_grid_on_each_side():
    # 3 rows x 4 columns: x 1.3 -> round(3.9) = 4 -> column 3; y -0.4 -> round(-0.8) = -1 -> row 0
    target, row, col = heatmap_target(torch.tensor([[1.3, -0.4]], dtype=torch.float64), 3, 4, 0.5)
    assert (row.tolist(), col.tolist()) == ([0], [3])
    assert float(target[0, 0, 3]) == 1.0
    for r, gy in enumerate((0.0, 0.5, 1.0)):
        for c, gx in enumerate((0.0, 1 / 3, 2 / 3, 1.0)):
            if (r, c) != (0, 3):
                value = math.exp(-((gx - 1.3) ** 2 + (gy + 0.4) ** 2) / (2 * 0.25))
                assert float(target[0, r, c]) == pytest.approx(value, rel=1e-12), (r, c)
    # 5 rows x 2 columns: y 0.5 -> round(0.5 * 4) = row 2
    _, row, col = heatmap_target(torch.tensor([[0.2, 0.5]]), 5, 2, 0.1)
    assert (row.tolist(), col.tolist()) == ([2], [0])


def test_heatmap_tensors_follow_the_input_device():
    """Every tensor is made on the position's / logits' device, never the default one: the same numbers
    with the default device set to 'meta', and meta inputs (with a CPU valid mask) stay on meta."""
    logits, pos, valid = torch.tensor(HM_LAYERS), torch.tensor(HM_POS), torch.tensor([True, False])
    reference = heatmap_focal_loss_layers(logits, pos, valid)
    with torch.device("meta"):
        moved = heatmap_focal_loss_layers(logits, pos, valid)
    for want, got in zip(reference, moved):
        assert got.device.type == "cpu" and torch.equal(want, got)
    loss, target, row, col = heatmap_focal_loss_layers(logits.to("meta"), pos.to("meta"), valid)
    assert {t.device.type for t in (loss, target, row, col)} == {"meta"}
    assert tuple(loss.shape) == (2,) and tuple(target.shape) == (2, 3, 21)


def test_official_default_settings_of_focal_and_dice():
    xs, ts = [-2.0, 0.0, 1.5, 3.0], [1.0, 0.0, 1.0, 0.0]
    # alpha 0.25, gamma 2 when not given
    out = sigmoid_focal_loss(torch.tensor(xs), torch.tensor(ts))
    assert out.tolist() == pytest.approx([focal(x, t, 0.25, 2.0) for x, t in zip(xs, ts)], rel=1e-5)
    total = sigmoid_focal_loss_sum(torch.tensor(xs), torch.tensor(ts))
    assert float(total) == pytest.approx(sum(focal(x, t, 0.25, 2.0) for x, t in zip(xs, ts)), rel=1e-5)
    # Dice smooth 1 when not given (the inputs of test_dice_loss_by_hand)
    prob = torch.tensor([[[0.5, 1.0], [0.0, 0.25]], [[0.0, 0.0], [0.0, 0.0]]], dtype=torch.float64)
    target = torch.tensor([[[1.0, 1.0], [0.0, 0.0]], [[0.0, 1.0], [0.0, 0.0]]], dtype=torch.float64)
    expected = ((1 - 4 / 4.75) + (1 - 1 / 2)) / 2
    assert float(dice_loss(prob, target)) == pytest.approx(expected, rel=1e-12)
    assert dice_loss_layers(prob[None], target).tolist() == pytest.approx([expected], rel=1e-12)


def test_dice_loss_layers_with_a_target_per_layer():
    """target [L,B,H,W]: layer l against its own target (sums over pixels only, never over samples)."""
    prob = torch.tensor([[[[0.5, 1.0]], [[0.25, 0.0]]], [[[1.0, 1.0]], [[0.5, 0.5]]]], dtype=torch.float64)
    target = torch.tensor([[[[1.0, 0.0]], [[1.0, 1.0]]], [[[0.0, 1.0]], [[0.0, 0.0]]]], dtype=torch.float64)
    # layer 0: s0 (2*0.5 + 1)/(1.5 + 1 + 1), s1 (2*0.25 + 1)/(0.25 + 2 + 1); layer 1: s0 (2 + 1)/(2 + 1 + 1),
    # s1 1/(1 + 0 + 1)
    l0 = ((1 - 2 / 3.5) + (1 - 1.5 / 3.25)) / 2
    l1 = ((1 - 3 / 4) + (1 - 1 / 2)) / 2
    assert dice_loss_layers(prob, target, 1.0).tolist() == pytest.approx([l0, l1], rel=1e-12)


def test_masked_means_one_valid_sample_leading_axes_and_devices():
    layers = torch.tensor([[1.0, 2.0, 4.0], [3.0, 5.0, 9.0]])
    assert masked_mean_layers(layers, torch.tensor([False, True, False])).tolist() == [2.0, 5.0]
    assert float(masked_mean(layers[1], torch.tensor([False, False, True]))) == 9.0
    # any leading axes: the mean is over the last (sample) axis
    stacked = torch.stack([layers, 2 * layers])  # [2, 2, 3]
    assert masked_mean_layers(stacked, torch.tensor([True, False, True])).tolist() == [[2.5, 6.0], [5.0, 12.0]]
    assert masked_mean_layers(stacked, None).flatten().tolist() == pytest.approx([7 / 3, 17 / 3, 14 / 3, 34 / 3])
    # a valid mask on another device (CPU) than the values (meta) is moved to the values
    valid = torch.tensor([True, False, True])
    assert masked_mean(layers[0].to("meta"), valid).device.type == "meta"
    assert masked_mean_layers(layers.to("meta"), valid).device.type == "meta"


def test_rotation_geodesic_angle_passes_its_eps():
    eye = torch.eye(3, dtype=torch.float64)[None]
    assert float(rotation_geodesic_angle(eye, eye, eps=1e-3)) == pytest.approx(math.acos(1 - 1e-3), rel=1e-12)
    assert float(rotation_geodesic_angle(eye, eye)) == pytest.approx(math.acos(1 - 1e-7), rel=1e-9)


def test_target_mask_at_the_prediction_size_is_thresholded_not_resampled():
    """Same size: the mask is only thresholded (> 0.5), so a saturated +inf pixel stays foreground and a NaN
    pixel stays background without touching its neighbours (resampling would spread NaN)."""
    mask = torch.tensor([[[[float("inf"), 0.75, 0.0], [0.25, float("nan"), 1.0]]]])
    assert resize_target_mask(mask, (2, 3)).tolist() == [[[1.0, 1.0, 0.0], [0.0, 0.0, 1.0]]]


def test_scipy_assignment_returns_int64_indices():
    matched = HungarianMatcher.scipy_assignment(torch.tensor([[float("inf"), 2.0, 1.0], [0.5, float("inf"), 3.0]]))
    assert matched.dtype == torch.int64 and matched.tolist() == [2, 0]
