"""Metric values computed by hand (issue 21): boxes exactly on the Acc@50 / Acc@75 thresholds (dyadic
coordinates, so every float32 / float64 step is exact and ``>=`` decides), and a few samples whose every
reported metric is a literal number worked out in the comments, not taken from ``per_sample_metrics``.
Also the choice of the best-scoring query among several (``bbox_scores``, else ``class_logits``).
No reference data needed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gageo.box_ops import box_iou_px, sanitize_xyxy
from gageo.metrics import GeoLocMetrics
from gageo.metrics.functional import (
    DET_THRESHOLDS,
    mask_metrics,
    per_sample_metrics,
    position_error_px,
    rotation_error_deg,
    summarize_samples,
)

S = 16
DIAGONAL = math.sqrt(S**2 + S**2)  # 22.627416997969522: ME of a sample with an empty mask
ROT_FLOOR = math.degrees(math.acos(1 - 1e-7))  # 0.0256234...: identity vs identity (cosine clipped at 1 - 1e-7)
ROT_CEIL = math.degrees(math.acos(-1 + 1e-7))  # 179.974376...: a half turn
RZ90 = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # exact quarter turn about z: trace 1, cos 0
RZ180 = [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]


def _norm(x1, y1, x2, y2):
    """Pixel xyxy at S -> normalised cxcywh (exact for these dyadic numbers)."""
    return [(x1 + x2) / 2 / S, (y1 + y2) / 2 / S, (x2 - x1) / S, (y2 - y1) / S]


def hand_case():
    """Four samples at S = 16.

    box (pixels xyxy)          gt box          IoU              hits of the 10 mAcc thresholds
    A (0,0,8,4)                (0,0,8,8)       32/64 = 0.5      1 (0.5 only: 0.55 > 0.5)
    B (0,0,8,6)                (0,0,8,8)       48/64 = 0.75     5 (the float32 "0.75" threshold is 0.75000006)
    C (0,0,8,3.75)             (0,0,8,8)       30/64 = 0.46875  0
    D (4,4,12,12)              (4,4,12,12)     1                10
    mask (pred / gt)                     IoU    Dice   AAE  ME
    A rows 0-3 x cols 0-7 / rows 0-7 x cols 0-7   0.5    2/3    32   centroids (3.5,1.5) / (3.5,3.5): 2
    B empty / rows 0-7 x cols 0-7                  0      0      64   diagonal
    C empty / empty                                1      1      0    diagonal
    D rows 4-11 x cols 4-11 / rows 4-11 x cols 4-15  2/3  0.8    32   centroids (7.5,7.5) / (9.5,7.5): 2
    rotation (pred identity; has_rotation A, B, C): A identity 0.0256 deg, B quarter turn 90, C half turn 179.97
    position (S px; has_pose A, B, D): A (0.5,0.5) vs (0.75,0.5): 4; B vs (1.25,0.5) clipped to (1,0.5): 8;
    D (0.25,0.25) vs (0.4375,0.5): (3/16, 4/16) -> 5
    """
    pred = [_norm(0, 0, 8, 4), _norm(0, 0, 8, 6), _norm(0, 0, 8, 3.75), _norm(4, 4, 12, 12)]
    gt = [_norm(0, 0, 8, 8)] * 3 + [_norm(4, 4, 12, 12)]
    pred_mask = torch.full((4, 1, S, S), -10.0)
    gt_mask = torch.zeros(4, 1, S, S)
    pred_mask[0, 0, 0:4, 0:8] = 10.0
    gt_mask[0, 0, 0:8, 0:8] = 1
    gt_mask[1, 0, 0:8, 0:8] = 1
    pred_mask[3, 0, 4:12, 4:12] = 10.0
    gt_mask[3, 0, 4:12, 4:16] = 1
    outputs = {
        "pred_boxes": torch.tensor(pred)[:, None],
        "mask_logits": pred_mask,
        "rotation_matrix": torch.eye(3).expand(4, 3, 3).clone(),
        "position": torch.tensor([[0.5, 0.5], [0.5, 0.5], [0.9, 0.9], [0.25, 0.25]]),
    }
    batch = {
        "target_box": torch.tensor(gt),
        "target_mask": gt_mask,
        "rotation": torch.tensor([np.eye(3).tolist(), RZ90, RZ180, RZ90]),
        "has_rotation": torch.tensor([True, True, True, False]),
        "camera_position": torch.tensor([[0.75, 0.5], [1.25, 0.5], [0.0, 0.0], [0.4375, 0.5]]),
        "has_pose": torch.tensor([True, True, False, True]),
        "meta": {"task_type": ["drone", "drone", "ground", "ground"],
                 "size_category": ["small", "large", "small", "medium"]},
    }
    return outputs, batch


HAND_OVERALL = {
    "count": 4,
    "acc50": 3 / 4,  # A (exactly 0.5), B, D
    "acc75": 2 / 4,  # B (exactly 0.75), D
    "macc": (1 + 5 + 0 + 10) / 40,
    "box_miou": (0.5 + 0.75 + 0.46875 + 1.0) / 4,
    "mask_miou": (0.5 + 0.0 + 1.0 + 2 / 3) / 4,
    "mdice": (2 / 3 + 0.0 + 1.0 + 0.8) / 4,
    "aae": (32 + 64 + 0 + 32) / 4,
    "me": (2.0 + DIAGONAL + DIAGONAL + 2.0) / 4,
    "rot_err": (ROT_FLOOR + 90.0 + ROT_CEIL) / 3,  # = 90: the clipped ends add up to 180
    "pos_err": (4.0 + 8.0 + 5.0) / 3,
}


def test_every_reported_metric_of_a_hand_computed_case():
    outputs, batch = hand_case()
    metric = GeoLocMetrics(image_size=S, camera_diagnostics=False)  # the official names only
    metric.update(outputs, batch)
    result = metric.compute()
    assert set(k for k in result if "/" not in k) == set(HAND_OVERALL)
    for key, value in HAND_OVERALL.items():
        assert result[key] == pytest.approx(value, rel=1e-12, abs=1e-12), key
    assert result["acc50"] == 0.75 and result["acc75"] == 0.5 and result["macc"] == 0.4  # exact
    assert result["rot_err"] == pytest.approx(90.0, abs=1e-9)
    # groups: drone = A, B; ground = C, D; small = A, C; large = B; medium = D; no shape labels given
    assert result["task/drone/acc50"] == 1.0 and result["task/ground/acc50"] == 0.5
    assert result["task/drone/acc75"] == 0.5 and result["task/ground/macc"] == 0.5
    assert result["size/small/box_miou"] == pytest.approx((0.5 + 0.46875) / 2, abs=1e-15)
    assert result["size/small/count"] == 2 and result["size/medium/count"] == 1 and result["size/large/count"] == 1
    assert result["task/ground/pos_err"] == pytest.approx(5.0, abs=1e-6)  # C has no pose GT
    assert result["task/ground/rot_err"] == pytest.approx(ROT_CEIL, abs=1e-9)  # D has no rotation GT
    assert result["task/drone/rot_err"] == pytest.approx((ROT_FLOOR + 90.0) / 2, abs=1e-9)
    assert result["task×size/drone/large/macc"] == 0.5 and result["task×size/ground/medium/mask_miou"] == pytest.approx(2 / 3)
    assert result["task×size/ground/small/me"] == pytest.approx(DIAGONAL)
    assert "task×size/drone/medium/count" not in result and not any(k.startswith("shape") for k in result)


def test_per_sample_values_of_the_hand_case():
    outputs, batch = hand_case()
    gt_xyxy = np.array([[0, 0, 8, 8]] * 3 + [[4, 4, 12, 12]], np.float32)
    values = per_sample_metrics(
        outputs["pred_boxes"][:, 0].numpy(), gt_xyxy, torch.sigmoid(outputs["mask_logits"][:, 0]).numpy(),
        batch["target_mask"][:, 0].numpy(), S, outputs["rotation_matrix"].numpy(), batch["rotation"].numpy(),
        batch["has_rotation"].numpy(), outputs["position"].numpy(),
        np.clip(batch["camera_position"].numpy(), 0, 1), batch["has_pose"].numpy())
    assert values["det_iou"].tolist() == [0.5, 0.75, 0.46875, 1.0]
    assert values["det_hits"].tolist() == [1, 5, 0, 10]
    assert values["acc50"].tolist() == [1, 1, 0, 1] and values["acc75"].tolist() == [0, 1, 0, 1]
    np.testing.assert_allclose(values["mask_iou"], [0.5, 0.0, 1.0, 2 / 3], rtol=1e-15)
    np.testing.assert_allclose(values["mask_dice"], [2 / 3, 0.0, 1.0, 0.8], rtol=1e-15)
    assert values["mask_aae"].tolist() == [32, 64, 0, 32]
    np.testing.assert_allclose(values["mask_me"], [2.0, DIAGONAL, DIAGONAL, 2.0], rtol=1e-15)
    np.testing.assert_allclose(values["rot_err_deg"][:3], [ROT_FLOOR, 90.0, ROT_CEIL], rtol=1e-9)
    assert math.isnan(values["rot_err_deg"][3]) and math.isnan(values["pos_err_px"][2])
    np.testing.assert_allclose(values["pos_err_px"][[0, 1, 3]], [4.0, 8.0, 5.0], rtol=1e-7)
    np.testing.assert_array_equal(values["pred_box_xyxy"], [[0, 0, 8, 4], [0, 0, 8, 6], [0, 0, 8, 3.75], [4, 4, 12, 12]])


@pytest.mark.parametrize(("height", "iou", "acc50", "acc75", "hits"), [
    (4.0, 0.5, 1.0, 0.0, 1),  # exactly on Acc@50: a hit (>=)
    (6.0, 0.75, 1.0, 1.0, 5),  # exactly on Acc@75: a hit (>=); the float32 0.75 threshold is 0.75000006
    (3.75, 0.46875, 0.0, 0.0, 0),  # just under 0.5 (and above 0.45)
    (5.75, 0.71875, 1.0, 0.0, 5),  # just under 0.75
    (7.6, 0.95, 1.0, 1.0, 9),  # IoU 0.95 (float64 0.9499999...) misses the 0.95000011 threshold
    (8.0, 1.0, 1.0, 1.0, 10),
])
def test_boxes_on_and_near_the_thresholds(height, iou, acc50, acc75, hits):
    size = 64  # gt 0..32 x 0..32; prediction 0..32 x 0..4*height: IoU = height / 8
    pred = torch.tensor([[[16 / size, 2 * height / size, 32 / size, 4 * height / size]]])
    batch = {"target_box": torch.tensor([[0.25, 0.25, 0.5, 0.5]]), "target_mask": torch.zeros(1, 1, size, size)}
    metric = GeoLocMetrics(image_size=size)
    metric.update({"pred_boxes": pred, "mask_logits": torch.zeros(1, 1, size, size)}, batch)
    result = metric.compute()
    assert result["box_miou"] == pytest.approx(iou, abs=1e-7)
    assert (result["acc50"], result["acc75"], result["macc"]) == (acc50, acc75, hits / 10)


def test_iou_exactly_half_and_three_quarters_compare_with_ge():
    gt = np.array([[0, 0, 32, 32]] * 2, np.float32)
    pred = np.array([[0, 0, 32, 16], [0, 0, 32, 24]], np.float32)
    iou = box_iou_px(pred, gt)
    assert iou.tolist() == [0.5, 0.75]  # exact in float64, + 1e-16 below the last bit of the union
    assert float(DET_THRESHOLDS[0]) == 0.5 and float(DET_THRESHOLDS[5]) > 0.75


def test_box_sanitising_and_iou_by_hand():
    boxes = np.array([[8, 8, 4, 4], [-3, 2, 20, 70], [5, 5, 5, 9]], np.float32)
    np.testing.assert_array_equal(sanitize_xyxy(boxes, 16), [[4, 4, 8, 8], [0, 2, 15, 15], [5, 5, 6, 9]])
    iou = box_iou_px(np.array([[0, 0, 4, 4], [0, 0, 4, 4], [0, 0, 4, 4]], np.float32),
                     np.array([[2, 0, 6, 4], [4, 4, 8, 8], [0, 0, 2, 2]], np.float32))
    np.testing.assert_allclose(iou, [8 / 24, 0.0, 4 / 16], rtol=1e-15)


def test_mask_rules_by_hand():
    pred = np.zeros((3, 4, 6), bool)
    gt = np.zeros((3, 4, 6), bool)
    pred[0, 0:2, 0:3] = True  # 6 px, centroid (1, 0.5)
    gt[0, 0:2, 0:6] = True  # 12 px, centroid (2.5, 0.5)
    gt[1, 3, 5] = True  # empty prediction
    out = mask_metrics(pred, gt)
    np.testing.assert_allclose(out["mask_iou"], [0.5, 0.0, 1.0])
    np.testing.assert_allclose(out["mask_dice"], [12 / 18, 0.0, 1.0])
    np.testing.assert_allclose(out["mask_aae"], [6, 1, 0])
    np.testing.assert_allclose(out["mask_me"], [1.5, math.sqrt(52), math.sqrt(52)])
    with pytest.raises(ValueError, match=r"\[N,H,W\]"):
        mask_metrics(pred[0], gt[0])


def test_pose_errors_by_hand():
    assert rotation_error_deg(np.array([RZ90]), np.eye(3)[None]).tolist() == [90.0]
    assert rotation_error_deg(np.eye(3)[None], np.array([RZ180]))[0] == pytest.approx(ROT_CEIL, abs=1e-9)
    assert rotation_error_deg(np.eye(3)[None], np.eye(3)[None])[0] == pytest.approx(ROT_FLOOR, rel=1e-6)
    quarter_x = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    assert rotation_error_deg(quarter_x[None], np.array([RZ90]))[0] == pytest.approx(120.0, abs=1e-9)  # trace 0
    errors = position_error_px(np.array([[0.0, 0.0], [0.5, 0.5]]), np.array([[0.1875, 0.25], [0.5, 0.0]]), 32)
    np.testing.assert_allclose(errors, [10.0, 16.0], rtol=1e-7)


def test_summarize_samples_by_hand():
    outputs, batch = hand_case()
    gt_xyxy = np.array([[0, 0, 8, 8]] * 3 + [[4, 4, 12, 12]], np.float32)
    values = per_sample_metrics(
        outputs["pred_boxes"][:, 0].numpy(), gt_xyxy, torch.sigmoid(outputs["mask_logits"][:, 0]).numpy(),
        batch["target_mask"][:, 0].numpy(), S, outputs["rotation_matrix"].numpy(), batch["rotation"].numpy(),
        batch["has_rotation"].numpy(), outputs["position"].numpy(),
        np.clip(batch["camera_position"].numpy(), 0, 1), batch["has_pose"].numpy())
    summary = summarize_samples(values, batch["meta"])
    assert list(summary) == ["overall", "task/drone", "task/ground", "size/small", "size/medium", "size/large",
                             "task×size/drone/small", "task×size/drone/large", "task×size/ground/small",
                             "task×size/ground/medium"]
    overall = summary["overall"]
    assert overall["count"] == 4 and overall["det_acc50"] == 0.75 and overall["det_acc75"] == 0.5
    assert overall["det_avg_acc"] == pytest.approx(0.4) and overall["det_miou"] == HAND_OVERALL["box_miou"]
    assert overall["model_aae"] == 32.0 and overall["pos_err_px"] == pytest.approx(17 / 3)
    assert overall["rotation_error_deg"] == pytest.approx(90.0)
    assert overall["model_miou"] == pytest.approx(HAND_OVERALL["mask_miou"])
    assert overall["model_mdice"] == pytest.approx(HAND_OVERALL["mdice"])
    assert overall["model_me"] == pytest.approx(HAND_OVERALL["me"])
    assert summary["task/ground"]["pos_err_px"] == pytest.approx(5.0) and summary["task/ground"]["count"] == 2
    assert "rotation_error_deg" not in summary["size/medium"]  # D alone, without rotation GT
    # the task x size cells: A alone (drone, small), D alone (ground, medium)
    drone_small, ground_medium = summary["task×size/drone/small"], summary["task×size/ground/medium"]
    assert (drone_small["count"], drone_small["det_miou"], drone_small["det_avg_acc"]) == (1, 0.5, 0.1)
    assert drone_small["rotation_error_deg"] == pytest.approx(ROT_FLOOR) and drone_small["pos_err_px"] == 4.0
    assert (ground_medium["count"], ground_medium["det_acc75"], ground_medium["model_aae"]) == (1, 1.0, 32.0)
    assert ground_medium["pos_err_px"] == 5.0 and "rotation_error_deg" not in ground_medium


# ---------------------------------------------------------------------------------------------- several queries
def test_the_best_scoring_query_is_evaluated_not_query_0():
    """Three queries; ``bbox_scores`` favour query 2 for sample 0 and query 1 for sample 1. The chosen
    queries are exact (IoU 1, mask IoU 1); query 0 is wrong (IoU 0, empty mask)."""
    size = 16
    gt = torch.tensor([_norm(0, 0, 8, 8), _norm(8, 8, 16, 12)])
    wrong = _norm(12, 0, 16, 4)
    pred = torch.tensor([[wrong, _norm(0, 8, 4, 16), gt[0].tolist()], [wrong, gt[1].tolist(), _norm(0, 0, 2, 2)]])
    target_mask = torch.zeros(2, 1, size, size)
    target_mask[0, 0, 0:8, 0:8] = 1
    target_mask[1, 0, 8:12, 8:16] = 1
    mask_logits = torch.full((2, 3, size, size), -5.0)
    mask_logits[0, 2] = target_mask[0, 0] * 10 - 5
    mask_logits[1, 1] = target_mask[1, 0] * 10 - 5
    outputs = {"pred_boxes": pred, "mask_logits": mask_logits, "bbox_scores": torch.tensor([[0.9, 0.1, 0.95], [0.2, 0.8, 0.3]]),
               "class_logits": torch.tensor([[[5.0], [0.0], [-5.0]], [[5.0], [0.0], [-5.0]]])}
    batch = {"target_box": gt, "target_mask": target_mask}
    metric = GeoLocMetrics(size)
    metric.update(outputs, batch)
    result = metric.compute()
    assert (result["box_miou"], result["acc75"], result["macc"], result["mask_miou"], result["aae"], result["me"]) \
        == (1.0, 1.0, 1.0, 1.0, 0.0, 0.0)
    # without bbox_scores the class logits decide: query 0 for both samples (wrong box, empty mask)
    logits_only = GeoLocMetrics(size)
    logits_only.update({k: v for k, v in outputs.items() if k != "bbox_scores"}, batch)
    fallback = logits_only.compute()
    assert (fallback["box_miou"], fallback["acc50"], fallback["mask_miou"], fallback["aae"]) == (0.0, 0.0, 0.0, 48.0)
    # the class logits favouring query 2 for sample 0 and 1 for sample 1 give the exact answer again
    outputs["class_logits"] = torch.tensor([[[-1.0], [0.0], [3.0]], [[-1.0], [2.0], [1.0]]])
    by_logits = GeoLocMetrics(size)
    by_logits.update({k: v for k, v in outputs.items() if k != "bbox_scores"}, batch)
    assert by_logits.compute()["box_miou"] == 1.0


def test_update_samples_and_reset():
    metric = GeoLocMetrics(S, group_keys=())
    pred_prob = np.zeros((1, S, S), np.float32)
    pred_prob[0, :4, :8] = 0.75
    gt = np.zeros((1, S, S), np.float32)
    gt[0, :8, :8] = 1
    metric.update_samples(np.array([_norm(0, 0, 8, 4)], np.float32), np.array([[0, 0, 8, 8]], np.float32), pred_prob, gt)
    result = metric.compute()
    assert (result["acc50"], result["box_miou"], result["mask_miou"], result["count"]) == (1.0, 0.5, 0.5, 1)
    assert math.isnan(result["rot_err"]) and math.isnan(result["pos_err"])
    metric.reset()
    assert metric.compute()["count"] == 0


def test_update_samples_takes_groups_and_pose_like_update():
    """The hand case given in the official evaluator's terms (pixel GT boxes, probabilities, clipped
    camera) with its groups and pose: every reported value, per group too, is that of ``update``."""
    outputs, batch = hand_case()
    by_batch = GeoLocMetrics(S)
    by_batch.update(outputs, batch)
    by_samples = GeoLocMetrics(S)
    by_samples.update_samples(
        outputs["pred_boxes"][:, 0].numpy(), np.array([[0, 0, 8, 8]] * 3 + [[4, 4, 12, 12]], np.float32),
        torch.sigmoid(outputs["mask_logits"][:, 0]).numpy(), batch["target_mask"][:, 0].numpy(),
        groups=batch["meta"], pred_rotation=outputs["rotation_matrix"].numpy(), gt_rotation=batch["rotation"].numpy(),
        has_rotation=batch["has_rotation"].numpy(), pred_position=outputs["position"].numpy(),
        gt_position=np.clip(batch["camera_position"].numpy(), 0, 1), has_pose=batch["has_pose"].numpy())
    expected, got = by_batch.compute(), by_samples.compute()
    assert got["rot_err"] == pytest.approx(HAND_OVERALL["rot_err"]) and got["pos_err"] == pytest.approx(17 / 3)
    assert got["size/medium/count"] == 1 and got["task×size/ground/small/count"] == 1
    assert set(got) == set(expected)
    for key, value in expected.items():
        assert got[key] == value or (math.isnan(value) and math.isnan(got[key])), key


def test_bf16_outputs_give_the_float32_values_and_sizes_are_checked_separately():
    outputs, batch = hand_case()
    reference = GeoLocMetrics(image_size=S)
    reference.update(outputs, batch)
    low = GeoLocMetrics(image_size=S)
    low.update({**outputs, "mask_logits": outputs["mask_logits"].bfloat16(),
                "rotation_matrix": outputs["rotation_matrix"].bfloat16(), "position": outputs["position"].bfloat16()},
               {**batch, "has_pose": batch["has_pose"].int()})
    expected, got = reference.compute(), low.compute()
    assert set(got) == set(expected)
    for key, value in expected.items():  # dyadic values: bf16 holds them exactly
        assert got[key] == value or (math.isnan(value) and math.isnan(got[key])), key
    with pytest.raises(ValueError, match="S x S masks"):
        GeoLocMetrics(image_size=S).update({**outputs, "mask_logits": outputs["mask_logits"][..., :8]}, batch)
    with pytest.raises(ValueError, match="S x S masks"):
        GeoLocMetrics(image_size=S).update(outputs, {**batch, "target_mask": batch["target_mask"][..., :8, :]})


def _halves():
    """The hand case as two batches (A, B and C, D), for the accumulation tests."""
    outputs, batch = hand_case()
    parts = []
    for index in (slice(0, 2), slice(2, 4)):
        part_batch = {k: v[index] for k, v in batch.items() if k != "meta"}
        part_batch["meta"] = {k: v[index] for k, v in batch["meta"].items()}
        parts.append(({k: v[index] for k, v in outputs.items()}, part_batch))
    return parts


def _same(got: dict, expected: dict) -> None:
    assert set(got) == set(expected)
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, rel=1e-12) or (math.isnan(value) and math.isnan(got[key])), key


def test_updates_accumulate_and_merged_states_add_up():
    """Two updates give the one-batch result (the states add); two metrics merged as a DDP sync would
    (torchmetrics ``merge_state`` applies each state's reduction: a sum) give it too. The states keep
    float64 sums and int64 counts (exact counts at any data-set size)."""
    outputs, batch = hand_case()
    whole = GeoLocMetrics(S)
    whole.update(outputs, batch)
    expected = whole.compute()
    assert whole.sums.dtype == torch.float64 and whole.counts.dtype == torch.int64
    (out_a, batch_a), (out_b, batch_b) = _halves()
    twice = GeoLocMetrics(S)
    twice.update(out_a, batch_a)
    twice.update(out_b, batch_b)
    _same(twice.compute(), expected)
    first, second = GeoLocMetrics(S), GeoLocMetrics(S)
    first.update(out_a, batch_a)
    second.update(out_b, batch_b)
    first.merge_state(second)
    assert first.counts.dtype == torch.int64 and first.counts.shape == whole.counts.shape
    _same(first.compute(), expected)
    assert expected["count"] == 4 and expected["acc50"] == HAND_OVERALL["acc50"]


def test_pose_is_evaluated_only_when_both_sides_have_it():
    """A rotation / position in the outputs without its ground truth in the batch (or the reverse) is not
    evaluated: NaN, no error."""
    outputs, batch = hand_case()
    no_gt = {k: v for k, v in batch.items() if k not in ("rotation", "camera_position")}
    metric = GeoLocMetrics(S)
    metric.update(outputs, no_gt)
    result = metric.compute()
    assert math.isnan(result["rot_err"]) and math.isnan(result["pos_err"]) and result["count"] == 4
    no_pred = GeoLocMetrics(S)
    no_pred.update({k: v for k, v in outputs.items() if k not in ("rotation_matrix", "position")}, batch)
    result = no_pred.compute()
    assert math.isnan(result["rot_err"]) and math.isnan(result["pos_err"])
    assert result["box_miou"] == HAND_OVERALL["box_miou"]


def test_camera_is_clipped_to_the_tile_from_below_too():
    """GT camera (-0.5, 0.5) is clipped to (0, 0.5): against a prediction (0.25, 0.5) that is 0.25 S."""
    outputs, batch = hand_case()
    outputs["position"] = torch.tensor([[0.25, 0.5]] * 4)
    batch["camera_position"] = torch.tensor([[-0.5, 0.5]] * 4)
    batch["has_pose"] = torch.tensor([True, False, False, False])
    metric = GeoLocMetrics(S, group_keys=())
    metric.update(outputs, batch)
    assert metric.compute()["pos_err"] == 0.25 * S


def test_pose_given_as_none_to_update_samples_is_not_evaluated():
    outputs, batch = hand_case()
    metric = GeoLocMetrics(S, group_keys=())
    metric.update_samples(
        outputs["pred_boxes"][:, 0].numpy(), np.array([[0, 0, 8, 8]] * 3 + [[4, 4, 12, 12]], np.float32),
        torch.sigmoid(outputs["mask_logits"][:, 0]).numpy(), batch["target_mask"][:, 0].numpy(),
        pred_rotation=None, gt_rotation=None, has_rotation=None,
        pred_position=outputs["position"].numpy(), gt_position=np.clip(batch["camera_position"].numpy(), 0, 1),
        has_pose=None)
    result = metric.compute()
    assert math.isnan(result["rot_err"]) and result["count"] == 4
    # no has_pose: all four samples count; C: (0.9, 0.9) vs (0, 0) is 0.9 sqrt(2) S in float32
    c_error = float(np.linalg.norm(np.float32([0.9, 0.9])) * S)
    assert result["pos_err"] == pytest.approx((4.0 + 8.0 + c_error + 5.0) / 4, rel=1e-9)


def test_groups_compare_labels_exactly_and_a_missing_label_is_no_group():
    """Labels are compared as exact strings: "small\\x00" (a NUL-padded string) is not "small"; a missing
    label (None) is in no group, not even one named "None"."""
    outputs, batch = hand_case()
    metric = GeoLocMetrics(S, group_keys=("size_category",), group_values={"size_category": ("small", "None")})
    (out_a, batch_a), (out_b, batch_b) = _halves()
    batch_a["meta"] = {"size_category": ["small", "small\x00"]}
    batch_b["meta"] = {"size_category": [None, "small"]}
    metric.update(out_a, batch_a)
    metric.update(out_b, batch_b)
    result = metric.compute()
    assert result["size/small/count"] == 2 and result["count"] == 4 and "size/None/count" not in result
    assert result["size/small/box_miou"] == (0.5 + 1.0) / 2  # A and D


def test_custom_cross_groups_are_named_after_their_keys():
    outputs, batch = hand_case()
    metric = GeoLocMetrics(S, group_keys=("weather", "time"), cross_groups=(("weather", "time"),),
                           group_values={"weather": ("rain", "sun"), "time": ("day", "night")})
    batch["meta"] = {"weather": ["sun", "sun", "rain", "sun"], "time": ["day", "night", "day", "day"]}
    metric.update(outputs, batch)
    result = metric.compute()
    assert result["weather×time/sun/day/count"] == 2 and result["weather×time/rain/day/count"] == 1
    assert result["weather×time/sun/day/box_miou"] == (0.5 + 1.0) / 2 and result["time/night/acc75"] == 1.0
    assert "weather×time/rain/night/count" not in result


def test_a_metric_without_pose_ground_truth_computes_without_warnings():
    """No sample with a rotation / position GT: those means are NaN, said without numpy's 0 / 0 warning."""
    import warnings

    outputs, batch = hand_case()
    metric = GeoLocMetrics(S)
    metric.update({k: v for k, v in outputs.items() if k not in ("rotation_matrix", "position")}, batch)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = metric.compute()
    assert math.isnan(result["rot_err"]) and math.isnan(result["task/drone/pos_err"])
