"""Geometry of area-search answers: a window's model outputs in map coordinates, and duplicate merging.

Everything a window predicts is in its model-input pixels (S x S, x right = east, y down = south, because
the raster is north-up) and goes to the map through the window's affine transform (``SearchWindow.
model_transform``): the box corners, the mask outline (``rasterio.features.shapes`` polygonises the
thresholded mask with the transform applied; the largest connected part is the footprint, the number of
parts and their total area are kept beside it) and the camera position.

Heading convention: degrees clockwise from grid north (the map CRS's +y axis; in UTM it differs from true
north by the meridian convergence, under 3 degrees inside a zone), in [0, 360). The model's rotation is
``R = R_satᵀ·R_query`` with the satellite frame x east, y south, z down (DESIGN §4, contracts §6); the
query's optical axis on the satellite image is ``R[:2, 2]`` = (east, south) components, so the heading is
``atan2(east, north) = atan2(R[0, 2], -R[1, 2])``. For a level camera this is ``yaw + 90`` (SynthCity's
``heading_deg``, with yaw from east towards south). A camera looking straight down has no heading (None).

Windows overlap, so one building is found by several windows: ``merge_candidates`` keeps the best-scoring
answer and drops every other whose footprint IoU with a kept one reaches ``nms_iou`` (greedy NMS on shapely
polygons), counting the dropped ones in the kept candidate's ``merged``. "Best" is the objectness, or with
``search.rank_by=objectness_and_coarse`` the ``rank_score`` of ``rank_scores``, which adds the window's coarse
retrieval score to it (both standardised over the query's windows); the candidate's ``score`` stays the
objectness either way, the value ``min_score`` thresholds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

__all__ = ["Candidate", "box_to_map", "heading_from_rotation_deg", "mask_footprint", "merge_candidates",
           "polygon_iou", "rank_scores"]


@dataclass(frozen=True)
class Candidate:
    """One answer of an area search, in the raster's map CRS (metres)."""

    score: float                                  # objectness of the best object query (sigmoid)
    footprint: Any                                # shapely Polygon (largest mask part); the box if the mask is empty
    box: tuple[float, float, float, float]        # (min x, min y, max x, max y)
    camera_xy: tuple[float, float]                # predicted query camera position
    heading_deg: float | None                     # clockwise from grid north; None for a nadir view
    window: int                                   # index of the window it came from
    window_box: tuple[float, float, float, float]
    mask_parts: int = 1                           # connected parts of the thresholded mask
    mask_area_m2: float = 0.0                     # their total area
    yaw_deg: float = 0.0                          # the model's angles (metrics convention)
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    object_query: int = 0
    merged: int = 0                               # duplicates from overlapping windows merged into it
    rank_score: float | None = None               # what orders it before merging (None: the score; rank_scores)

    @property
    def centre_xy(self) -> tuple[float, float]:
        c = self.footprint.centroid
        return (float(c.x), float(c.y))


def box_to_map(cxcywh: Sequence[float], model_side: int, transform: Any) -> tuple[float, float, float, float]:
    """Normalised cxcywh of the model input -> (min x, min y, max x, max y) in map coordinates (clipped to
    the window, as the predictor clips to the reference image)."""
    cx, cy, w, h = (float(v) for v in cxcywh)
    x1, x2 = np.clip([(cx - w / 2) * model_side, (cx + w / 2) * model_side], 0, model_side)
    y1, y2 = np.clip([(cy - h / 2) * model_side, (cy + h / 2) * model_side], 0, model_side)
    from gageo.search.raster import apply

    (ax, ay), (bx, by) = apply(transform, x1, y1), apply(transform, x2, y2)
    return (min(ax, bx), min(ay, by), max(ax, bx), max(ay, by))


def mask_footprint(mask: np.ndarray, transform: Any, simplify_px: float = 0.5) -> tuple[Any, int, float]:
    """(largest part as a shapely Polygon or None, number of parts, total area m²) of a bool mask.

    The pixel-staircase outline is simplified by ``simplify_px`` model pixels (Douglas-Peucker, topology
    kept): a cleaner polygon for GIS and a much cheaper IoU, at well under a pixel of change."""
    from rasterio.features import shapes
    from shapely.geometry import shape

    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return None, 0, 0.0
    parts = [shape(geom) for geom, value in shapes(mask.astype(np.uint8), mask=mask, connectivity=8,
                                                   transform=transform) if value == 1]
    areas = [p.area for p in parts]
    best = parts[int(np.argmax(areas))]
    if simplify_px > 0:
        best = best.simplify(simplify_px * abs(transform.a), preserve_topology=True)
    return best, len(parts), float(sum(areas))


def heading_from_rotation_deg(rotation: np.ndarray) -> float | None:
    """Heading (clockwise from grid north, degrees) of the query camera's optical axis; see the module."""
    r = np.asarray(rotation, dtype=np.float64)
    east, south = r[0, 2], r[1, 2]
    if math.hypot(east, south) < 1e-6:
        return None
    return float(math.degrees(math.atan2(east, -south)) % 360.0)


def polygon_iou(a: Any, b: Any) -> float:
    """Area IoU of two shapely geometries (0 when either is missing or empty, or their boxes are apart)."""
    if a is None or b is None or a.is_empty or b.is_empty:
        return 0.0
    ax0, ay0, ax1, ay1 = a.bounds
    bx0, by0, bx1, by1 = b.bounds
    if ax1 <= bx0 or bx1 <= ax0 or ay1 <= by0 or by1 <= ay0:  # cheap test first: most pairs are far apart
        return 0.0
    inter = a.intersection(b).area
    union = a.area + b.area - inter
    return float(inter / union) if union > 0 else 0.0


def _standardised(values: np.ndarray) -> np.ndarray:
    """(v - mean) / std over the query's windows; all zeros when they are all equal (one window)."""
    std = float(values.std())
    return np.zeros_like(values) if std == 0.0 else (values - values.mean()) / std


def rank_scores(objectness: Sequence[float], coarse: Sequence[float], coarse_weight: float,
                prior_distance_m: Sequence[float] | None = None, prior_weight: float = 0.0) -> list[float]:
    """``search.rank_by=objectness_and_coarse``: z(objectness) + coarse_weight * z(coarse score), each
    standardised over the same windows of one query (their scales differ: a sigmoid near 0.5 against a
    cosine), so the pieces of evidence count alike whatever the checkpoint's calibration. With a prior,
    ``prior_distance_m`` (each answer's footprint centre to the prior's centre) adds prior_weight *
    z(-distance): of the answers the prior's disc admits, the nearer ones are likelier."""
    obj = np.asarray(objectness, dtype=np.float64)
    crs = np.asarray(coarse, dtype=np.float64)
    if obj.shape != crs.shape:
        raise ValueError(f"rank_scores: {obj.size} objectness values for {crs.size} coarse scores")
    total = _standardised(obj) + float(coarse_weight) * _standardised(crs)
    if prior_distance_m is not None:
        dist = np.asarray(prior_distance_m, dtype=np.float64)
        if dist.shape != obj.shape:
            raise ValueError(f"rank_scores: {obj.size} objectness values for {dist.size} prior distances")
        total = total + float(prior_weight) * _standardised(-dist)
    return [float(v) for v in total]


def merge_candidates(candidates: Sequence[Candidate], nms_iou: float = 0.3,
                     top_k: int | None = None) -> list[Candidate]:
    """Greedy NMS by footprint IoU, best first (``rank_score`` where set, else ``score``); at most
    ``top_k`` kept (None = all)."""
    order = sorted(candidates, key=lambda c: (-(c.score if c.rank_score is None else c.rank_score), c.window))
    kept: list[Candidate] = []
    merged: list[int] = []
    for cand in order:
        for i, k in enumerate(kept):
            if polygon_iou(cand.footprint, k.footprint) >= nms_iou:
                merged[i] += 1
                break
        else:
            kept.append(cand)
            merged.append(0)
    out = [replace(k, merged=m) for k, m in zip(kept, merged)]
    return out if top_k is None else out[:top_k]
