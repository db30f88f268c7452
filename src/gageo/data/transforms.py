"""Image, mask, box and rotation primitives shared by the dataset readers.

Everything here is a small pure function on numpy arrays / tensors with the exact arithmetic of the
official GAGeo loaders (verified bit-for-bit against ``reference/vectors/dataset_val.*``): images are
read and resized either with PIL (bilinear; the official training / validation ``CrossViewDataset``) or
with OpenCV (``INTER_LINEAR``; the official paper-test ``EvalDataset``), masks are COCO RLE decoded with
pycocotools and resized with OpenCV nearest-neighbour, and the rotation target is the ZYX Euler product
``Rz(yaw) Ry(pitch) Rx(roll)`` built in float64 and stored as float32. Failures raise ``DataError`` with
the offending file named, never an opaque library trace.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch
from PIL import Image, UnidentifiedImageError
from pycocotools import mask as coco_mask

RESIZE_LIBRARIES = ("pil", "cv2")


class DataError(RuntimeError):
    """A data file or record cannot be used; the message names the file (and record / field)."""


def is_file(path: Path) -> bool:
    """``Path.is_file`` that answers False instead of raising for a name the OS refuses (too long, NUL)."""
    try:
        return Path(path).is_file()
    except (OSError, ValueError):
        return False


def read_image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the image header only (cheap); raises ``DataError`` if unreadable."""
    path = Path(path)
    if not is_file(path):
        raise DataError(f"image file not found: {path}")
    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
        raise DataError(f"cannot decode image {path}: {exc}") from exc


def jpeg_is_truncated(path: Path, tail_bytes: int = 4096) -> bool:
    """True for a JPEG file whose last ``tail_bytes`` hold no end-of-image marker (FFD9): a file cut short.
    False for any other file."""
    with open(path, "rb") as fh:
        if fh.read(2) != b"\xff\xd8":
            return False
        end = fh.seek(0, os.SEEK_END)
        fh.seek(max(0, end - tail_bytes))
        return b"\xff\xd9" not in fh.read()


def load_rgb(path: Path, library: str = "cv2") -> np.ndarray:
    """Decode an image file to uint8 RGB ``[H, W, 3]`` with PIL or OpenCV (the official readers)."""
    path = Path(path)
    if not is_file(path):
        raise DataError(f"image file not found: {path}")
    if library == "pil":
        try:
            with Image.open(path) as im:
                return np.asarray(im.convert("RGB"))
        except (UnidentifiedImageError, OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
            raise DataError(f"cannot decode image {path}: {exc}") from exc
    if library == "cv2":
        # cv2.imread returns None on a bad file instead of raising, and decodes a JPEG cut short with a
        # grey fill and only a printed warning: refuse that one here.
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DataError(f"cannot decode image {path} (OpenCV returned no data)")
        if jpeg_is_truncated(path):
            raise DataError(f"cannot decode image {path}: JPEG file is truncated (no end-of-image marker)")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    raise ValueError(f"resize library must be one of {RESIZE_LIBRARIES}, got {library!r}")


def resize_rgb(image: np.ndarray, size: int, library: str = "cv2") -> np.ndarray:
    """Resize uint8 RGB to ``size x size`` (PIL BILINEAR or cv2 INTER_LINEAR); no-op when already there."""
    if image.shape[0] == size and image.shape[1] == size:
        return image
    if library == "pil":
        return np.asarray(Image.fromarray(image).resize((size, size), Image.BILINEAR))
    if library == "cv2":
        return cv2.resize(image, (size, size), interpolation=cv2.INTER_LINEAR)
    raise ValueError(f"resize library must be one of {RESIZE_LIBRARIES}, got {library!r}")


def image_to_tensor(image: np.ndarray) -> torch.Tensor:
    """uint8 ``[H, W, 3]`` -> float32 ``[3, H, W]`` in [0, 1] (same as torchvision ``to_tensor``)."""
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).float().div_(255.0)


def decode_rle(rle: dict) -> np.ndarray:
    """COCO RLE (``{"size": [H, W], "counts": str | list}``) -> uint8 ``[H, W]`` in {0, 1}."""
    counts = rle["counts"]
    height, width = (int(v) for v in rle["size"])
    if isinstance(counts, list):  # uncompressed RLE
        encoded = coco_mask.frPyObjects({"size": [height, width], "counts": counts}, height, width)
    else:
        encoded = {"size": [height, width], "counts": counts.encode("ascii") if isinstance(counts, str) else counts}
    with warnings.catch_warnings():
        # pycocotools 2.0.x triggers a numpy-2 copy-keyword DeprecationWarning inside decode()
        warnings.simplefilter("ignore", DeprecationWarning)
        return np.ascontiguousarray(coco_mask.decode(encoded), dtype=np.uint8)


def resize_mask(mask: np.ndarray, size: int) -> np.ndarray:
    """Nearest-neighbour resize of a {0,1} mask to ``size x size`` (cv2 INTER_NEAREST, as official)."""
    if mask.shape[0] == size and mask.shape[1] == size:
        return mask
    return cv2.resize(mask, (size, size), interpolation=cv2.INTER_NEAREST)


def mask_to_tensor(mask: np.ndarray) -> torch.Tensor:
    """{0,1} ``[H, W]`` -> float32 ``[1, H, W]``."""
    return torch.from_numpy((np.asarray(mask) > 0).astype(np.float32))[None]


def _clip_interval(start: np.float32, extent: np.float32, size: int) -> tuple[float, float]:
    """One axis of the official box clip: ``(lo, hi)`` as Python floats (float64) from float32 inputs."""
    limit = float(size)
    lo = min(max(float(start), 0.0), limit)  # a float32 value or a bound: exact in float64
    hi = min(max(float(start + extent), 0.0), limit)  # the far edge is summed in float32
    if hi <= lo:  # nothing left inside: a 1-px box around the (clamped) centre, built in float64
        centre = min(max(float(start + np.float32(0.5) * extent), 0.0), float(size - 1))
        lo, hi = max(0.0, centre - 0.5), min(limit, centre + 0.5)
    return lo, hi


def clip_xywh_to_cxcywh(box_xywh: np.ndarray, size: int) -> np.ndarray:
    """Clip a pixel xywh box to ``[0, size]`` and return normalised cxcywh (float32).

    The official ``CrossViewDataset`` steps, in their order and precision (``_clip_bbox_xywh`` then
    ``_normalize_bbox``): the box is rounded to float32; each far edge ``x + w`` is a float32 sum; the
    edges are clamped to ``[0, size]``; an axis with nothing left inside becomes a 1-px interval around
    its float32 centre ``x + 0.5 w`` clamped to ``[0, size - 1]``; the widths ``x2 - x1`` are float64
    differences rounded to float32; then ``cx = (x1 + w / 2) / size`` and ``w / size``, all float32.
    """
    x, y, w, h = np.asarray(box_xywh).astype(np.float32)[:4]
    x1, x2 = _clip_interval(x, w, size)
    y1, y2 = _clip_interval(y, h, size)
    bx, by, bw, bh = np.array([x1, y1, x2 - x1, y2 - y1], dtype=np.float32)
    limit, two = np.float32(size), np.float32(2)
    return np.array([(bx + bw / two) / limit, (by + bh / two) / limit, bw / limit, bh / limit], dtype=np.float32)


def xywh_to_xyxy(box_xywh: np.ndarray) -> np.ndarray:
    """float32 pixel xywh -> float32 pixel xyxy (unclipped)."""
    box = np.asarray(box_xywh, dtype=np.float32)
    return np.array([box[0], box[1], box[0] + box[2], box[1] + box[3]], dtype=np.float32)


def xyxy_to_cxcywh_normalised(box_xyxy: np.ndarray, size: int, clip: bool = True) -> np.ndarray:
    """float32 pixel xyxy -> normalised cxcywh; clipped to ``[0, size]`` first when ``clip``."""
    box = np.asarray(box_xyxy, dtype=np.float32)
    xywh = np.array([box[0], box[1], box[2] - box[0], box[3] - box[1]], dtype=np.float32)
    if clip:
        return clip_xywh_to_cxcywh(xywh, size)
    limit = np.float32(size)
    return np.array([xywh[0] + xywh[2] / 2, xywh[1] + xywh[3] / 2, xywh[2], xywh[3]], dtype=np.float32) / limit


def rotation_from_radians(yaw: float, pitch: float, roll: float) -> torch.Tensor:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` from radians, returned float32 ``[3, 3]``.

    The closed-form entries are evaluated one by one in float64 (numpy ``cos`` / ``sin``, left-to-right
    products, no fused multiply-add as a matrix product might use), then rounded to float32 once.
    """
    cz, sz = np.cos(np.float64(yaw)), np.sin(np.float64(yaw))
    cy, sy = np.cos(np.float64(pitch)), np.sin(np.float64(pitch))
    cx, sx = np.cos(np.float64(roll)), np.sin(np.float64(roll))
    matrix = np.array(
        [
            [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
            [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
            [-sy, cy * sx, cy * cx],
        ],
        dtype=np.float32,
    )
    return torch.from_numpy(matrix)


def rotation_from_degrees(yaw_deg: float, pitch_deg: float, roll_deg: float) -> torch.Tensor:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` from degrees (``radians`` in float64), float32 ``[3, 3]``."""
    return rotation_from_radians(*(math.radians(float(a)) for a in (yaw_deg, pitch_deg, roll_deg)))


def filled_box_mask(box_xyxy: np.ndarray, width: int, height: int) -> np.ndarray:
    """uint8 {0,1} ``[height, width]`` mask of the pixels whose centres lie inside the pixel xyxy box."""
    mask = np.zeros((height, width), dtype=np.uint8)
    x1, y1, x2, y2 = (float(v) for v in box_xyxy)
    # pixel c covers [c, c+1); its centre c + 0.5 is inside iff x1 <= c + 0.5 < x2
    c1, r1 = max(0, math.ceil(x1 - 0.5)), max(0, math.ceil(y1 - 0.5))
    c2, r2 = min(width, math.ceil(x2 - 0.5)), min(height, math.ceil(y2 - 0.5))
    if c2 > c1 and r2 > r1:
        mask[r1:r2, c1:c2] = 1
    return mask
