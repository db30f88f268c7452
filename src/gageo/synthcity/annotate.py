"""Annotations of SynthCity views in the CMA-Loc conventions: COCO RLE masks, tight boxes, interior points.

Masks are encoded with pycocotools (``counts`` as str, ``size`` [H, W]); boxes are pixel xywh of the
tight box of the mask (pycocotools ``toBbox``: left column, top row, width, height); the point prompt is
the pixel of the mask farthest from its boundary (distance transform; ties resolved by raster order),
given as its (col, row) index, which SAM-style encoders shift to the pixel centre. The size and shape
categories use GAGeo's CVOGL-Seg rule on the satellite mask: area / image area < 0.05 small, < 0.20
medium, otherwise large; area / tight-box area >= 0.70 regular, otherwise irregular (the image area is
that of a satellite crop, so train and test records are categorised alike).
"""

from __future__ import annotations

import cv2
import numpy as np
from pycocotools import mask as mask_utils


def encode_rle(mask: np.ndarray) -> dict:
    """Binary mask [H,W] -> COCO RLE {"size": [H, W], "counts": str}."""
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(rle["size"][0]), int(rle["size"][1])], "counts": rle["counts"].decode("ascii")}


def decode_rle(rle: dict) -> np.ndarray:
    """COCO RLE (counts str or bytes) -> bool mask [H,W]."""
    counts = rle["counts"]
    return mask_utils.decode({"size": list(rle["size"]),
                              "counts": counts.encode("ascii") if isinstance(counts, str) else counts}).astype(bool)


def tight_box(mask: np.ndarray) -> list[float]:
    """Pixel xywh of the tight box of a non-empty mask (same as pycocotools toBbox)."""
    rows = np.nonzero(mask.any(1))[0]
    cols = np.nonzero(mask.any(0))[0]
    if len(rows) == 0:
        raise ValueError("tight_box of an empty mask")
    return [float(cols[0]), float(rows[0]), float(cols[-1] - cols[0] + 1), float(rows[-1] - rows[0] + 1)]


def interior_point(mask: np.ndarray) -> list[float]:
    """(col, row) of the mask pixel farthest from the mask boundary (the image border counts as boundary)."""
    padded = np.pad(mask.astype(np.uint8), 1)
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, 5)[1:-1, 1:-1]
    row, col = np.unravel_index(int(np.argmax(dist)), dist.shape)
    return [float(col), float(row)]


def size_category(area: float, image_area: float) -> str:
    frac = area / image_area
    return "small" if frac < 0.05 else ("medium" if frac < 0.20 else "large")


def shape_category(mask: np.ndarray) -> str:
    x, y, w, h = tight_box(mask)
    return "regular" if mask.sum() / (w * h) >= 0.70 else "irregular"


def annotate_mask(mask: np.ndarray) -> dict:
    """The three prompt forms of one mask: RLE, tight box, interior point."""
    return {"segmentation": encode_rle(mask), "bbox": tight_box(mask), "point": interior_point(mask)}
