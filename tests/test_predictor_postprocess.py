"""The predictor's post-processing with a stand-in network of exactly known outputs (issue 21): several
object queries whose scores favour one other than query 0, the mask logit threshold, the heading and
camera scaling to original reference pixels, clipping, degrees, and the LRU eviction of the per-image
encoder cache. Fast (no training, no reference data)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from gageo.data.transforms import decode_rle
from gageo.inference import Predictor, make_request
from gageo.inference.prediction import encode_rle, heading_from_rotation

S = 64


class MultiQueryNet(nn.Module):
    """Three object queries. ``best`` is the query the scores favour; each query has its own box, mask
    (a horizontal logit ramp ``column - offset`` restricted to the query's rows) and iou_pred."""

    image_size = S

    def __init__(self, best: int = 2, heading=(0.6, 0.8), yaw=0.5, position=(0.25, 0.75)):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(()))
        self.best, self.heading, self.yaw, self.position = best, heading, yaw, position
        self.encoded: list[int] = []
        self.boxes = torch.tensor([[0.1, 0.1, 0.1, 0.1], [0.5, 0.5, 0.25, 0.5], [0.75, 0.25, 0.5, 0.25]])

    def encode(self, query_image, reference_image):
        self.encoded.append(query_image.shape[0] + reference_image.shape[0])
        return {"reference_tokens": reference_image.mean(dim=(2, 3))[:, None],
                "query_tokens": query_image.mean(dim=(2, 3))[:, None]}

    def forward(self, inputs, return_aux=None):
        b = inputs["query_image"].shape[0]
        scores = torch.full((b, 3), 0.1)
        scores[:, self.best] = 0.9
        scores[:, 0] = 0.5
        columns = torch.arange(S, dtype=torch.float32)
        masks = torch.full((b, 3, S, S), -50.0)
        for k in range(3):
            masks[:, k, 16 * k : 16 * k + 16] = columns - 32.0 + 4 * k  # query k: rows 16k..16k+15
        rotation = torch.eye(3).expand(b, 3, 3).clone()
        rotation[:, 0, 2], rotation[:, 1, 2] = self.heading
        return {"pred_boxes": self.boxes.expand(b, 3, 4).clone(), "bbox_scores": scores,
                "class_logits": -scores[..., None], "iou_pred": torch.tensor([0.11, 0.22, 0.33]).expand(b, 3),
                "mask_logits": masks, "heatmap": torch.ones(b, S, S) / S**2,
                "position": torch.tensor(self.position).expand(b, 2), "rotation_matrix": rotation,
                "yaw": torch.full((b,), self.yaw), "pitch": torch.full((b,), -0.25), "roll": torch.zeros(b)}


def _image(path: Path, size: tuple[int, int], seed: int) -> Path:
    rng = np.random.default_rng(seed)
    cv2.imwrite(str(path), rng.integers(0, 255, size=(size[1], size[0], 3), dtype=np.uint8))
    return path


def _decoded(predictor: Predictor, request):
    items = [predictor._prepare(request)]
    out = predictor._run(items)
    return predictor._decode(items[0], out, 0)


@pytest.mark.parametrize("best", [2, 1])
def test_the_best_scoring_query_gives_box_mask_score_and_iou(tmp_path, best):
    query, reference = _image(tmp_path / "q.png", (S, S), 0), _image(tmp_path / "r.png", (S, S), 1)
    net = MultiQueryNet(best=best)
    result = Predictor(net).predict([make_request(query, reference, point=[10, 20])])[0]
    assert result["object_query"] == best
    assert result["score"] == pytest.approx(0.9) and result["iou_pred"] == pytest.approx([0.11, 0.22, 0.33][best])
    cx, cy, w, h = net.boxes[best].tolist()
    assert result["box_cxcywh_normalized"] == pytest.approx([cx, cy, w, h])
    assert result["box_xyxy"] == pytest.approx([(cx - w / 2) * S, (cy - h / 2) * S, (cx + w / 2) * S, (cy + h / 2) * S])
    mask = decode_rle(result["mask_rle"])
    rows = np.nonzero(mask.any(1))[0]
    assert rows.min() == 16 * best and rows.max() == 16 * best + 15  # the chosen query's mask
    # logit column - 32 + 4k > 0  <=>  column > 32 - 4k: 31 + 4k columns of 16 rows
    assert result["mask_area"] == int(mask.sum()) == 16 * (31 + 4 * best)


def test_mask_threshold_is_a_strict_logit_threshold(tmp_path):
    query, reference = _image(tmp_path / "q.png", (S, S), 0), _image(tmp_path / "r.png", (S, S), 1)
    request = make_request(query, reference, point=[10, 20])
    areas = {}
    for threshold in (0.0, 3.0, -2.5):
        result = Predictor(MultiQueryNet(best=2), mask_threshold=threshold).predict([request])[0]
        areas[threshold] = result["mask_area"]
    # query 2: logit column - 24 over rows 32..47; > t keeps the columns above 24 + t
    assert areas == {0.0: 16 * 39, 3.0: 16 * 36, -2.5: 16 * 42}


def test_camera_heading_angles_and_clipping_in_reference_pixels(tmp_path):
    query = _image(tmp_path / "q.png", (100, 50), 0)
    reference = _image(tmp_path / "r.png", (128, 32), 1)  # x2 wide, x0.5 high of the model's 64 x 64
    predictor = Predictor(MultiQueryNet(best=2, heading=(0.6, 0.8), yaw=0.5, position=(0.25, 0.75)))
    result, drawing = _decoded(predictor, make_request(query, reference, box=[10, 5, 40, 20]))
    np.testing.assert_allclose(drawing["heading_xy"], [0.6 * 2, 0.8 * 0.5], rtol=1e-6)
    assert result["camera_position"] == pytest.approx([0.25 * 128, 0.75 * 32])
    assert result["camera_position_normalized"] == pytest.approx([0.25, 0.75])
    assert result["yaw_deg"] == pytest.approx(math.degrees(0.5)) and result["pitch_deg"] == pytest.approx(-math.degrees(0.25))
    assert result["roll_deg"] == 0.0
    # query 2 box (0.75, 0.25, 0.5, 0.25): x 0.5..1.0, y 0.125..0.375 of the reference
    assert result["box_xyxy"] == pytest.approx([64.0, 4.0, 128.0, 12.0])
    assert result["box_xywh"] == pytest.approx([64.0, 4.0, 64.0, 8.0])
    assert result["prompt"]["model_pixels"] == pytest.approx([10 * 64 / 100, 5 * 64 / 50, 40 * 64 / 100, 20 * 64 / 50])
    assert drawing["mask"].shape == (32, 128)
    # a box past the right / top edges is clipped to the image
    predictor.net.boxes[2] = torch.tensor([0.9, 0.05, 0.5, 0.5])
    clipped, _ = _decoded(predictor, make_request(query, reference, point=[1, 1]))
    assert clipped["box_xyxy"] == pytest.approx([0.65 * 128, 0.0, 128.0, 0.3 * 32])


def test_heading_from_rotation_is_the_projected_optical_axis():
    rotation = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]])
    assert heading_from_rotation(rotation).tolist() == [3.0, 6.0]
    mask = np.zeros((5, 7), bool)
    mask[1:3, 2:6] = True
    rle = encode_rle(mask)
    assert rle["size"] == [5, 7] and np.array_equal(decode_rle(rle), mask)


def test_feature_cache_evicts_the_least_recently_used_image(tmp_path):
    q1, q2 = _image(tmp_path / "q1.png", (S, S), 1), _image(tmp_path / "q2.png", (S, S), 2)
    r1, r2 = _image(tmp_path / "r1.png", (S, S), 3), _image(tmp_path / "r2.png", (S, S), 4)
    net = MultiQueryNet()
    predictor = Predictor(net, cache_size=2, batch_size=1)
    predictor.predict([make_request(q1, r1, point=[5, 5])])
    assert predictor.encoded_images == 2 and len(predictor._cache) == 2
    # q1 is used again (most recent), r2 is new: r1 (least recently used) goes, not q1
    predictor.predict([make_request(q1, r2, point=[5, 5])])
    assert predictor.encoded_images == 3 and len(predictor._cache) == 2
    kept = {Path(k[0]).name for k in predictor._cache}
    assert kept == {"q1.png", "r2.png"}
    predictor.predict([make_request(q1, r2, point=[6, 6])])  # both cached: no encoder work
    assert predictor.encoded_images == 3
    predictor.predict([make_request(q2, r1, point=[6, 6])])  # both evicted / new
    assert predictor.encoded_images == 5 and {Path(k[0]).name for k in predictor._cache} == {"q2.png", "r1.png"}
    # a batch needing more images than the cache holds keeps them all for that batch
    big = Predictor(net, cache_size=1, batch_size=4)
    results = big.predict([make_request(q1, r1, point=[5, 5]), make_request(q2, r2, point=[5, 5])])
    assert len(results) == 2 and big.encoded_images == 4 and len(big._cache) == 4
    # without the cache every pair is encoded in its forward
    plain = Predictor(net, cache_features=False)
    plain.predict([make_request(q1, r1, point=[5, 5]), make_request(q1, r1, point=[6, 6])])
    assert plain.encoded_images == 4 and not plain._cache


def test_rounding_left_edge_clipping_and_a_net_without_view_keys(tmp_path):
    query = _image(tmp_path / "q.png", (300, 70), 0)
    reference = _image(tmp_path / "r.png", (S, S), 1)
    net = MultiQueryNet(best=2, heading=(0.123456789, 0.987654321))
    net.boxes[2] = torch.tensor([0.05, 0.5, 0.5, 0.25])  # x -0.2 .. 0.3: clipped to 0 on the left
    result, _ = _decoded(Predictor(net), make_request(query, reference, box=[10, 5, 40, 20]))
    # model pixels rounded to 4 decimals: 10 * 64 / 300 = 2.13333..., 5 * 64 / 70 = 4.571428...
    assert result["prompt"]["model_pixels"] == [2.1333, 4.5714, 8.5333, 18.2857]
    assert result["box_xyxy"] == pytest.approx([0.0, 24.0, 0.3 * S, 40.0])
    assert result["rotation_matrix"][0][2] == 0.123457 and result["rotation_matrix"][1][2] == 0.987654  # 6 decimals

    class NoViews(MultiQueryNet):
        def encode(self, query_image, reference_image):
            self.encoded.append(query_image.shape[0] + reference_image.shape[0])
            return {"tokens": torch.cat([query_image, reference_image]).mean(dim=(2, 3))}

        def forward(self, inputs, return_aux=None):
            assert "encoder_features" not in inputs
            return super().forward(inputs, return_aux)

    plain = NoViews()
    predictor = Predictor(plain)
    with pytest.warns(UserWarning, match="feature cache disabled"):
        predictor.predict([make_request(query, reference, point=[5, 5])])
    assert predictor.cache_features is False and not predictor._cache
    predictor.predict([make_request(query, reference, point=[6, 6])])  # no second attempt, no warning
    assert plain.encoded == [2]
