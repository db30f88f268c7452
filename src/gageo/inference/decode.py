"""Decoding: the network's float32 outputs for one row of a batch as a typed answer (``PairAnswer``).

The pure last step of the inference path (``gageo.inference.pipeline``, which re-exports both names): the best
object query (``gageo.postprocess.select_best``, the evaluator's rule) and what it predicts, with the box in
model pixels and in the reference image's pixels, the mask at the reference's size, the score, the camera
position, the rotation, the heading and the angles. No network, no I/O: only tensors in, numbers out, so that
its arithmetic is tested (and mutation-tested) on hand-made outputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch.nn.functional as F

from gageo.inference.prediction import heading_from_rotation
from gageo.models.io import NetOutputs
from gageo.postprocess import box_to_image_xyxy, select_best

__all__ = ["PairAnswer", "decode_answer"]


@dataclass(frozen=True, eq=False)
class PairAnswer:
    """The network's answer for one pair: its best object query and what it predicts, in the reference image's
    pixels (x right, y down; ``reference_size`` (W, H)) and, for the box, in model pixels (S x S)."""

    object_query: int
    score: float  # the query's objectness (bbox_scores)
    iou_pred: float | None
    box_cxcywh: tuple[float, float, float, float]  # normalised
    box_model_xyxy: tuple[float, float, float, float]  # model pixels, clipped to S x S
    box_xyxy: tuple[float, float, float, float]  # reference pixels, clipped to the image
    mask: np.ndarray  # bool [H, W] of the reference: logits (bilinear to its size) > the threshold
    camera_position: tuple[float, float]  # reference pixels
    camera_position_normalized: tuple[float, float]
    rotation_matrix: np.ndarray  # float32 [3, 3], R_refᵀ·R_query
    heading_xy: np.ndarray  # [2] the query camera's axis on the reference, reference pixels
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    heatmap: np.ndarray | None  # [S, S] camera-position heatmap (None when the outputs have none)
    reference_size: tuple[int, int]


def decode_answer(outputs: NetOutputs, i: int, image_size: int, reference_size: tuple[int, int],
                  mask_threshold: float = 0.0) -> PairAnswer:
    """Row ``i`` of float32 network outputs as a ``PairAnswer`` for a reference of ``reference_size`` (W, H);
    ``mask_threshold`` is a logit (0: probability 0.5, the evaluator's rule)."""
    wr, hr = reference_size
    s = image_size
    best = select_best({key: outputs[key][i : i + 1] for key in ("pred_boxes", "bbox_scores", "mask_logits")})
    k = int(best.index[0])
    box = tuple(float(v) for v in best.box_cxcywh[0].float())
    logits = best.mask_logits[0].float()  # type: ignore[index]
    if tuple(logits.shape) != (hr, wr):
        logits = F.interpolate(logits[None, None], size=(hr, wr), mode="bilinear", align_corners=False)[0, 0]
    px, py = (float(v) for v in outputs["position"][i].float())
    rotation = outputs["rotation_matrix"][i].float().cpu().numpy()
    iou, heatmap = outputs.get("iou_pred"), outputs.get("heatmap")
    yaw, pitch, roll = (math.degrees(float(outputs[name][i])) for name in ("yaw", "pitch", "roll"))  # type: ignore
    return PairAnswer(
        object_query=k, score=float(best.score[0].float()),  # type: ignore[index]
        iou_pred=None if iou is None else float(iou[i, k]), box_cxcywh=box,  # type: ignore[arg-type]
        box_model_xyxy=box_to_image_xyxy(box, s, s), box_xyxy=box_to_image_xyxy(box, wr, hr),
        mask=(logits > mask_threshold).cpu().numpy(), camera_position=(px * wr, py * hr),
        camera_position_normalized=(px, py), rotation_matrix=rotation,
        heading_xy=heading_from_rotation(rotation) * np.array([wr / s, hr / s]),  # model -> reference pixels
        yaw_deg=yaw, pitch_deg=pitch, roll_deg=roll,
        heatmap=None if heatmap is None else heatmap[i].float().cpu().numpy(), reference_size=(int(wr), int(hr)))
