"""Hand-computed oracles for the pure numeric core of inference (issue 32, mutation testing): the best object
query and its box / mask / score (``gageo.postprocess``), a normalised box in an image's pixels, the COCO
RLE of a mask and the heading of a rotation (``gageo.inference.prediction``), and the decoding of one row of
network outputs into a ``PairAnswer`` (``gageo.inference.decode``). Every expected value is written out by
hand or comes from an independent implementation (pycocotools' decoder, OpenCV's bilinear resize); the
outputs are small hand-made tensors, no network runs. Fast: these tests run once per mutant."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from gageo.inference.decode import decode_answer
from gageo.inference.prediction import Prediction, encode_rle, heading_from_rotation
from gageo.postprocess import best_query_index, box_to_image_xyxy, select_best


# ------------------------------------------------------------------------------------------- postprocess
def test_best_query_index_by_scores_then_class_logits():
    boxes = torch.zeros(2, 3, 4)
    scores = torch.tensor([[0.1, 0.7, 0.2], [0.9, 0.3, 0.95]])
    logits = torch.tensor([[[5.0], [0.0], [1.0]], [[-1.0], [2.0], [0.0]]])  # argmax 0, 1: not the scores'
    index = best_query_index({"pred_boxes": boxes, "bbox_scores": scores, "class_logits": logits})
    assert index.tolist() == [1, 2] and index.dtype == torch.int64
    # without bbox_scores the first class logit decides
    assert best_query_index({"pred_boxes": boxes, "class_logits": logits}).tolist() == [0, 1]
    two_class = torch.tensor([[[0.0, 9.0], [3.0, 0.0], [1.0, 0.0]]])     # class 1 would pick query 0
    assert best_query_index({"pred_boxes": boxes[:1], "class_logits": two_class}).tolist() == [1]


def test_best_query_index_of_a_single_query_needs_no_scores():
    """One object query: index 0 for every sample (int64, on the boxes' device), without looking for scores."""
    index = best_query_index({"pred_boxes": torch.zeros(3, 1, 4)})
    assert index.tolist() == [0, 0, 0] and index.dtype == torch.int64
    meta = best_query_index({"pred_boxes": torch.empty(2, 1, 4, device="meta")})
    assert meta.device.type == "meta" and tuple(meta.shape) == (2,)
    for bad in (torch.zeros(3, 4), torch.zeros(1, 2, 3, 4)):
        with pytest.raises(ValueError, match=r"outputs\['pred_boxes'\] must be \[B,Q,4\]; got"):
            best_query_index({"pred_boxes": bad})


def test_select_best_takes_each_samples_own_query():
    boxes = torch.arange(2 * 3 * 4, dtype=torch.float32).reshape(2, 3, 4) / 100
    scores = torch.tensor([[0.2, 0.1, 0.6], [0.3, 0.8, 0.1]])
    masks = torch.arange(2 * 3 * 2 * 2, dtype=torch.float32).reshape(2, 3, 2, 2)
    best = select_best({"pred_boxes": boxes, "bbox_scores": scores, "mask_logits": masks})
    assert best.index.tolist() == [2, 1]
    assert torch.equal(best.box_cxcywh, torch.stack([boxes[0, 2], boxes[1, 1]]))
    assert torch.equal(best.mask_logits, torch.stack([masks[0, 2], masks[1, 1]]))
    assert torch.equal(best.score, torch.tensor([0.6, 0.8]))
    # no masks, no scores (the class logits choose): both fields None
    logits = torch.tensor([[[0.0], [1.0], [0.5]], [[2.0], [0.0], [1.0]]])
    bare = select_best({"pred_boxes": boxes, "class_logits": logits})
    assert bare.index.tolist() == [1, 0] and bare.mask_logits is None and bare.score is None
    assert torch.equal(bare.box_cxcywh, torch.stack([boxes[0, 1], boxes[1, 0]]))


def test_select_best_keeps_the_device():
    best = select_best({"pred_boxes": torch.empty(2, 1, 4, device="meta"),
                        "bbox_scores": torch.empty(2, 1, device="meta")})
    assert best.box_cxcywh.device.type == "meta" and best.score.device.type == "meta"


def test_box_to_image_xyxy_by_hand():
    # cx 0.5, cy 0.25, w 0.5, h 0.25 in a 200 x 80 image: x 50..150, y 10..30
    assert box_to_image_xyxy((0.5, 0.25, 0.5, 0.25), 200, 80) == (50.0, 10.0, 150.0, 30.0)
    # past every edge: clipped to [0, W] x [0, H], each side on its own axis
    assert box_to_image_xyxy((0.9, 0.1, 0.6, 0.4), 200, 80) == pytest.approx((120.0, 0.0, 200.0, 24.0))
    assert box_to_image_xyxy((0.1, 0.9, 0.4, 0.6), 200, 80) == pytest.approx((0.0, 48.0, 60.0, 80.0))
    assert box_to_image_xyxy(torch.tensor([0.5, 0.5, 2.0, 2.0]), 30, 40) == (0.0, 0.0, 30.0, 40.0)
    out = box_to_image_xyxy(np.array([0.5, 0.5, 0.2, 0.2], np.float32), 10, 10)
    assert all(type(v) is float for v in out)


# ------------------------------------------------------------------------------------------- prediction
def test_encode_rle_round_trips_through_pycocotools():
    from pycocotools import mask as coco_mask

    mask = np.zeros((5, 7), bool)
    mask[1:3, 2:6] = True
    mask[4, 0] = True
    rle = encode_rle(mask)
    assert rle["size"] == [5, 7] and all(type(v) is int for v in rle["size"])
    assert isinstance(rle["counts"], str)
    decoded = coco_mask.decode({"size": rle["size"], "counts": rle["counts"].encode("ascii")})
    assert np.array_equal(decoded.astype(bool), mask)
    assert coco_mask.area({"size": rle["size"], "counts": rle["counts"].encode("ascii")}) == 9
    # {0, 1} integers and a C-ordered view encode the same
    assert encode_rle(mask.astype(np.int64)) == rle and encode_rle(np.ascontiguousarray(mask.T).T) == rle


def test_heading_from_rotation_is_the_third_column_on_the_image_plane():
    rotation = np.arange(9, dtype=np.float32).reshape(3, 3)
    heading = heading_from_rotation(rotation)
    assert heading.tolist() == [2.0, 5.0] and heading.dtype == np.float64
    # a camera turned 30 deg about the reference's y axis looks sin 30 to the right (x) and not down (y)
    a = math.radians(30)
    turned = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    assert heading_from_rotation(turned) == pytest.approx([0.5, 0.0])
    assert heading_from_rotation(np.eye(3)).tolist() == [0.0, 0.0]   # looking along the reference's axis


def _prediction(record=None):
    return Prediction(box_xyxy=(10.0, 20.0, 40.5, 60.0), score=0.8766, mask=np.zeros((2, 2), bool),
                      camera_position=(3.14159, 2.0), yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0,
                      rotation_matrix=np.eye(3), heading_xy=np.array([0.123456, -2.0]),
                      heatmap=np.zeros((2, 2)), object_query=1, record={"id": "a7"} if record is None else record)


def test_prediction_xywh_json_and_repr():
    pred = _prediction()
    assert pred.box_xywh == (10.0, 20.0, 30.5, 40.0)
    record = pred.to_json()
    assert record == {"id": "a7"}
    record["id"] = "changed"                       # a copy: the prediction's record stays as it was
    assert pred.record == {"id": "a7"}
    assert repr(pred) == ("Prediction(id='a7', box_xyxy=(10.0, 20.0, 40.5, 60.0), score=0.877, "
                          "camera_position=(3.1, 2.0), heading_xy=(0.123, -2))")
    assert repr(_prediction(record={})).startswith("Prediction(id=None, ")


# ------------------------------------------------------------------------------------------- decode
S = 8


def _outputs(with_optional: bool = True) -> dict:
    """Two samples, three object queries; sample 1 favours query 2 (sample 0 query 1)."""
    boxes = torch.tensor([[[0.5, 0.5, 0.2, 0.2], [0.1, 0.1, 0.1, 0.1], [0.3, 0.3, 0.3, 0.3]],
                          [[0.5, 0.5, 0.5, 0.5], [0.2, 0.2, 0.2, 0.2], [0.75, 0.25, 0.5, 1.0]]])
    scores = torch.tensor([[0.1, 0.9, 0.2], [0.3, 0.2, 0.7]])
    ramp = torch.tensor([-3.0, -1.0, 1.0, 3.0])           # a logit ramp along x, 4 x 4 model-resolution mask
    masks = torch.zeros(2, 3, 4, 4)
    masks[1, 2] = ramp.expand(4, 4) + torch.tensor([[0.0], [0.25], [0.5], [0.75]])
    masks[1, 0] = 5.0                                     # another query's mask: must not be taken
    out = {
        "pred_boxes": boxes, "bbox_scores": scores, "mask_logits": masks,
        "position": torch.tensor([[0.0, 0.0], [0.25, 0.75]]),
        "rotation_matrix": torch.stack([torch.eye(3), torch.tensor([[1.0, 0.0, 0.6], [0.0, 1.0, -0.8],
                                                                      [0.0, 0.0, 1.0]])]).double(),
        "yaw": torch.tensor([0.0, math.pi / 2]), "pitch": torch.tensor([0.0, -math.pi / 4]),
        "roll": torch.tensor([0.0, math.pi]),
    }
    if with_optional:
        out["iou_pred"] = torch.tensor([[0.0, 0.1, 0.2], [0.3, 0.4, 0.55]])
        out["heatmap"] = torch.arange(2 * S * S, dtype=torch.float64).reshape(2, S, S)
    return out


def test_decode_answer_by_hand():
    out = _outputs()
    answer = decode_answer(out, 1, S, (16, 12), mask_threshold=0.0)
    assert answer.object_query == 2 and type(answer.object_query) is int
    assert answer.score == pytest.approx(0.7) and type(answer.score) is float
    assert answer.iou_pred == pytest.approx(0.55) and type(answer.iou_pred) is float
    assert answer.box_cxcywh == pytest.approx((0.75, 0.25, 0.5, 1.0))
    # x 0.5..1.0, y -0.25..0.75 -> clipped at the top; model 8 x 8, reference 16 x 12
    assert answer.box_model_xyxy == (4.0, 0.0, 8.0, 6.0)
    assert answer.box_xyxy == (8.0, 0.0, 16.0, 9.0)
    assert answer.camera_position == (4.0, 9.0) and answer.camera_position_normalized == (0.25, 0.75)
    assert answer.rotation_matrix.dtype == np.float32
    assert np.array_equal(answer.rotation_matrix, out["rotation_matrix"][1].float().numpy())
    # heading: R[:2, 2] = (0.6, -0.8) in model pixels, scaled by 16 / 8 and 12 / 8
    assert answer.heading_xy == pytest.approx([1.2, -1.2])
    assert (answer.yaw_deg, answer.pitch_deg, answer.roll_deg) == pytest.approx((90.0, -45.0, 180.0))
    assert answer.heatmap.dtype == np.float32 and np.array_equal(answer.heatmap, out["heatmap"][1].float().numpy())
    assert answer.reference_size == (16, 12)


def test_decode_answer_mask_is_bilinear_to_the_reference_then_thresholded():
    """The chosen query's 4 x 4 logits resized to the reference (12 x 16) by half-pixel bilinear (OpenCV's
    INTER_LINEAR is the independent oracle) and compared > the threshold."""
    out = _outputs()
    logits = out["mask_logits"][1, 2].numpy()
    resized = cv2.resize(logits, (16, 12), interpolation=cv2.INTER_LINEAR)
    for threshold in (0.0, 1.4, -2.1, 2.6):
        mask = decode_answer(out, 1, S, (16, 12), mask_threshold=threshold).mask
        assert mask.shape == (12, 16) and mask.dtype == bool
        assert np.array_equal(mask, resized > threshold)
    assert decode_answer(out, 1, S, (16, 12)).mask.sum() == (resized > 0).sum()   # default threshold 0
    # a logit equal to the threshold is not in the mask (strictly greater)
    same = decode_answer(out, 1, S, (4, 4), mask_threshold=1.0).mask
    assert np.array_equal(same, logits > 1.0) and not same[0, 2]
    assert same.shape == (4, 4)


def test_decode_answer_of_row_0_and_without_optional_outputs():
    answer = decode_answer(_outputs(with_optional=False), 0, S, (8, 8))
    assert answer.object_query == 1 and answer.score == pytest.approx(0.9)
    assert answer.iou_pred is None and answer.heatmap is None
    assert answer.box_model_xyxy == pytest.approx((0.4, 0.4, 1.2, 1.2))
    assert answer.camera_position == (0.0, 0.0)
    assert answer.heading_xy.tolist() == [0.0, 0.0]
    assert answer.yaw_deg == 0.0 and not answer.mask.any()
    full = decode_answer(_outputs(), 0, S, (8, 8))
    assert full.iou_pred == pytest.approx(0.1) and np.array_equal(full.heatmap, _outputs()["heatmap"][0].numpy())
