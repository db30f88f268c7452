"""Pictures of predictions a person can read at a glance: prompt overlays, result panels, grids.

Everything works on uint8 RGB numpy images ``[H, W, 3]`` in their own pixel frames and draws with
OpenCV. ``result_panel`` puts the query with its prompt beside the reference with the predicted box,
mask and camera position (a dot with a heading arrow) and the position heatmap; ``qualitative_grid``
stacks rows of (query with prompt | reference with ground truth | reference with prediction), the
figure researchers put in papers. Coordinates are always given in each image's own pixels; the panel
functions scale the image to the display height first and then draw, so lines and markers have the same
width in every panel whatever the source resolution. Colours: prompt yellow, ground truth green,
prediction red (camera magenta).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

PROMPT_COLOUR = (255, 220, 0)
GT_COLOUR = (40, 220, 60)
PRED_COLOUR = (235, 40, 40)
CAMERA_COLOUR = (230, 0, 230)


def _as_rgb_u8(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(np.round(img.astype(np.float32) * (255.0 if img.max() <= 1.0 else 1.0)), 0, 255)
        img = img.astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an RGB image [H,W,3], got shape {img.shape}")
    return np.ascontiguousarray(img.copy())


def _thickness(img: np.ndarray) -> int:
    return max(1, round(min(img.shape[:2]) / 160))


def blend_mask(image: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int], alpha: float = 0.45) -> np.ndarray:
    """Tint the pixels of ``mask`` (bool [H,W]) with ``colour`` and outline them."""
    img = _as_rgb_u8(image)
    m = np.asarray(mask, dtype=bool)
    if m.shape != img.shape[:2]:
        raise ValueError(f"mask shape {m.shape} does not match image shape {img.shape[:2]}")
    tint = np.array(colour, dtype=np.float32)
    img[m] = (img[m].astype(np.float32) * (1 - alpha) + tint * alpha).astype(np.uint8)
    contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(img, contours, -1, colour, _thickness(img))
    return img


def draw_box(image: np.ndarray, box_xyxy: Sequence[float], colour: tuple[int, int, int], label: str | None = None
             ) -> np.ndarray:
    img = _as_rgb_u8(image)
    x1, y1, x2, y2 = (int(round(float(v))) for v in box_xyxy)
    cv2.rectangle(img, (x1, y1), (x2, y2), colour, _thickness(img))
    if label:
        scale = max(0.3, min(img.shape[:2]) / 700)
        cv2.putText(img, label, (x1, max(10, y1 - 3)), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)
    return img


def draw_prompt(image: np.ndarray, prompt_type: str, prompt) -> np.ndarray:
    """Draw a point (x, y), a box (x, y, w, h) or a mask (bool [H,W]) prompt on the query image."""
    img = _as_rgb_u8(image)
    if prompt_type == "point":
        x, y = (int(round(float(v))) for v in prompt)
        r = max(3, _thickness(img) * 3)
        cv2.circle(img, (x, y), r, (0, 0, 0), -1)
        cv2.circle(img, (x, y), r - 1, PROMPT_COLOUR, -1)
    elif prompt_type == "box":
        x, y, w, h = (float(v) for v in prompt)
        img = draw_box(img, (x, y, x + w, y + h), PROMPT_COLOUR)
    elif prompt_type == "mask":
        img = blend_mask(img, np.asarray(prompt) > 0, PROMPT_COLOUR)
    else:
        raise ValueError(f"unknown prompt type {prompt_type!r} (point | box | mask)")
    return img


def draw_camera(image: np.ndarray, xy: Sequence[float], heading_xy: Sequence[float] | None,
                colour: tuple[int, int, int] = CAMERA_COLOUR) -> np.ndarray:
    """Camera position as a dot and, if given, its viewing direction projected on the image as an arrow.

    ``heading_xy`` is a direction in image pixels (x right, y down), e.g. the first two components of
    the query camera's optical axis expressed in the reference camera frame (``R[:2, 2]``).
    """
    img = _as_rgb_u8(image)
    x, y = float(xy[0]), float(xy[1])
    t = _thickness(img)
    cv2.circle(img, (int(round(x)), int(round(y))), 3 * t, colour, -1)
    if heading_xy is not None:
        d = np.asarray(heading_xy, dtype=np.float64)
        n = np.linalg.norm(d)
        if n > 1e-6:
            d = d / n * (min(img.shape[:2]) * 0.15)
            tip = (int(round(x + d[0])), int(round(y + d[1])))
            cv2.arrowedLine(img, (int(round(x)), int(round(y))), tip, colour, t, cv2.LINE_AA, tipLength=0.3)
    return img


def heatmap_image(heatmap: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Colour-map a non-negative heatmap to an RGB image of ``size`` = (H, W)."""
    h = np.asarray(heatmap, dtype=np.float32)
    h = (h - h.min()) / max(float(h.max() - h.min()), 1e-12)
    h = cv2.resize(h, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
    bgr = cv2.applyColorMap(np.round(h * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _fit_height(img: np.ndarray, height: int) -> np.ndarray:
    if img.shape[0] == height:
        return img
    w = max(1, round(img.shape[1] * height / img.shape[0]))
    return cv2.resize(img, (w, height), interpolation=cv2.INTER_AREA)


def hstack(images: Sequence[np.ndarray], height: int | None = None, gap: int = 4) -> np.ndarray:
    height = height or max(i.shape[0] for i in images)
    parts = []
    for i, img in enumerate(images):
        if i:
            parts.append(np.full((height, gap, 3), 255, np.uint8))
        parts.append(_fit_height(_as_rgb_u8(img), height))
    return np.concatenate(parts, axis=1)


CAPTION_HEIGHT = 22


def add_caption(image: np.ndarray, text: str, height: int = CAPTION_HEIGHT) -> np.ndarray:
    """A white strip of ``height`` pixels with ``text`` (black) above ``image``."""
    img = _as_rgb_u8(image)
    strip = np.full((height, img.shape[1], 3), 255, np.uint8)
    cv2.putText(strip, text, (4, height - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([strip, img], axis=0)


def result_panel(query: np.ndarray, reference: np.ndarray, prompt_type: str, prompt, prediction: dict,
                 ground_truth: dict | None = None, height: int = 384, caption: str | None = None) -> np.ndarray:
    """Query with prompt | reference with prediction (and ground truth) | position heatmap.

    ``prediction``: ``box_xyxy`` (reference pixels), ``mask`` (bool, reference size), ``camera_xy``
    (reference pixels), optional ``heading_xy`` and ``heatmap`` ([h, w], any size), optional ``score``.
    ``ground_truth`` may carry ``box_xyxy``, ``mask`` and ``camera_xy`` in the same frame. Each panel is
    scaled to ``height`` keeping its aspect ratio (4-pixel white gaps); ``caption`` adds a
    ``CAPTION_HEIGHT`` strip on top.
    """
    left = draw_prompt_scaled(query, prompt_type, prompt, height)
    ref, f = _scale_to_height(reference, height)
    if ground_truth:
        ref = draw_annotations(ref, _scaled_ann(ground_truth, f), GT_COLOUR, GT_COLOUR, alpha=0.25)
    pred = {k: v for k, v in prediction.items() if k != "heatmap"}
    ref = draw_annotations(ref, _scaled_ann(pred, f), PRED_COLOUR, CAMERA_COLOUR, alpha=0.35)
    panels = [left, ref]
    if prediction.get("heatmap") is not None:
        heat = heatmap_image(prediction["heatmap"], ref.shape[:2])
        if prediction.get("camera_xy") is not None:
            heat = draw_camera(heat, [float(v) * f for v in prediction["camera_xy"]], prediction.get("heading_xy"),
                               (255, 255, 255))
        panels.append(heat)
    panel = hstack(panels, height=height)
    return add_caption(panel, caption) if caption else panel


def _scaled_ann(ann: dict, f: float) -> dict:
    out = dict(ann)
    for key in ("box_xyxy", "camera_xy"):
        if out.get(key) is not None:
            out[key] = [float(v) * f for v in out[key]]
    return out


def qualitative_grid(rows: Sequence[dict], cell: int = 192) -> np.ndarray:
    """Rows of (query with prompt | reference with ground truth | reference with prediction).

    Each row: ``query``, ``reference``, ``prompt_type``, ``prompt``, ``gt`` (``box_xyxy``, ``mask``,
    ``camera_xy``, optional ``heading_xy``), ``pred`` (same keys) and an optional ``label`` written above
    the row. Images are scaled to ``cell`` pixels high before drawing, so line widths read the same in every
    cell; all coordinates are in each image's own pixels.
    """
    if not rows:
        raise ValueError("qualitative_grid needs at least one row")
    lines = []
    for row in rows:
        q = draw_prompt_scaled(row["query"], row["prompt_type"], row["prompt"], cell)
        gt_img = draw_annotations(row["reference"], row.get("gt") or {}, GT_COLOUR, GT_COLOUR, cell)
        pr_img = draw_annotations(row["reference"], row.get("pred") or {}, PRED_COLOUR, CAMERA_COLOUR, cell)
        line = hstack([q, gt_img, pr_img], height=cell)
        if row.get("label"):
            line = add_caption(line, str(row["label"]))
        lines.append(line)
    width = max(line.shape[1] for line in lines)
    padded = [np.pad(line, ((0, 4), (0, width - line.shape[1]), (0, 0)), constant_values=255) for line in lines]
    return np.concatenate(padded, axis=0)


def _scale_to_height(image: np.ndarray, height: int | None) -> tuple[np.ndarray, float]:
    img = _as_rgb_u8(image)
    if height is None or img.shape[0] == height:
        return img, 1.0
    f = height / img.shape[0]
    interp = cv2.INTER_LINEAR if f > 1 else cv2.INTER_AREA
    return cv2.resize(img, (max(1, round(img.shape[1] * f)), height), interpolation=interp), f


def _scale_mask(mask, shape: tuple[int, int]) -> np.ndarray:
    m = np.asarray(mask).astype(np.uint8)
    if m.shape != shape:
        m = cv2.resize(m, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
    return m > 0


def draw_prompt_scaled(image: np.ndarray, prompt_type: str, prompt, height: int | None) -> np.ndarray:
    """``draw_prompt`` on the image scaled to ``height`` (prompt given in the image's own pixels)."""
    img, f = _scale_to_height(image, height)
    if prompt_type == "mask":
        return draw_prompt(img, "mask", _scale_mask(prompt, img.shape[:2]))
    return draw_prompt(img, prompt_type, [float(v) * f for v in prompt])


def draw_annotations(image: np.ndarray, ann: dict, colour: tuple[int, int, int],
                     camera_colour: tuple[int, int, int], height: int | None = None, alpha: float = 0.4
                     ) -> np.ndarray:
    """Mask, box (with ``score`` label if present) and camera (dot + ``heading_xy`` arrow) of ``ann`` drawn
    on ``image`` scaled to ``height``; ``ann`` coordinates are in the image's own pixels."""
    img, f = _scale_to_height(image, height)
    if ann.get("mask") is not None:
        img = blend_mask(img, _scale_mask(ann["mask"], img.shape[:2]), colour, alpha=alpha)
    if ann.get("box_xyxy") is not None:
        score = ann.get("score")
        img = draw_box(img, [float(v) * f for v in ann["box_xyxy"]], colour,
                       None if score is None else f"{score:.2f}")
    if ann.get("camera_xy") is not None:
        img = draw_camera(img, [float(v) * f for v in ann["camera_xy"]], ann.get("heading_xy"), camera_colour)
    return img


def save_png(path, image: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG (creating the folder)."""
    from pathlib import Path

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(p), cv2.cvtColor(_as_rgb_u8(image), cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write image {p}")
