"""What one prediction is: the ``Prediction`` record of ``Predictor.predict_pair`` and the two encodings its
fields use (a mask as COCO RLE via pycocotools, the query camera's heading on the reference image).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pycocotools import mask as coco_mask

__all__ = ["Prediction", "encode_rle", "heading_from_rotation"]


def encode_rle(mask: np.ndarray) -> dict[str, Any]:
    """bool / {0,1} ``[H, W]`` -> COCO RLE ``{"size": [H, W], "counts": str}`` (pycocotools, compressed)."""
    rle = coco_mask.encode(np.asfortranarray(np.asarray(mask, dtype=np.uint8)))
    return {"size": [int(v) for v in rle["size"]], "counts": rle["counts"].decode("ascii")}


def heading_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """The query camera's optical axis (its z) in the reference camera frame, projected on the reference
    image plane: ``R[:2, 2]`` (x right, y down) for ``R = R_refᵀ·R_query``. Zero length = looking straight
    along the reference's axis (e.g. a nadir drone view)."""
    return np.asarray(rotation, dtype=np.float64)[:2, 2]


@dataclass(repr=False)
class Prediction:
    """One answer of ``Predictor.predict_pair``, in original reference pixels (x right, y down).

    ``record`` is the same JSON-ready dict that ``Predictor.predict`` returns (and ``src/predict.py``
    writes); ``to_json()`` gives it. ``overlay`` is the drawn panel when asked for. Its ``repr`` is one line:
    id, box, score, camera position and heading (the query camera's axis on the reference), no arrays."""

    box_xyxy: tuple[float, float, float, float]
    score: float
    mask: np.ndarray  # bool [H_ref, W_ref]
    camera_position: tuple[float, float]
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    rotation_matrix: np.ndarray  # [3, 3], reference camera <- query camera
    heading_xy: np.ndarray  # [2], the query camera's axis on the reference image, reference pixels
    heatmap: np.ndarray  # [h, w] camera-position heatmap (model resolution)
    object_query: int
    record: dict[str, Any]
    overlay: np.ndarray | None = None  # uint8 RGB panel

    @property
    def box_xywh(self) -> tuple[float, float, float, float]:
        x1, y1, x2, y2 = self.box_xyxy
        return (x1, y1, x2 - x1, y2 - y1)

    def to_json(self) -> dict[str, Any]:
        return dict(self.record)

    def __repr__(self) -> str:
        box = ", ".join(f"{v:.1f}" for v in self.box_xyxy)
        camera = ", ".join(f"{v:.1f}" for v in self.camera_position)
        heading = ", ".join(f"{float(v):.3g}" for v in self.heading_xy)
        return (f"Prediction(id={self.record.get('id')!r}, box_xyxy=({box}), score={self.score:.3f}, "
                f"camera_position=({camera}), heading_xy=({heading}))")
