"""How often a building's satellite image leaves its heading undetermined: the rotation-symmetry check of SynthCity.

A building whose footprint maps onto itself under a quarter or half turn about its centroid (a rectangle
under 180°, a square also under 90°) shows the same outline whichever way the camera faces it; only what
is drawn on it (or around it) can tell the turns apart. ``building_symmetry`` samples the rendered city
satellite image on a grid in the building's own frame (half a pixel apart, nearest pixel) and compares it
with the same grid turned by 90°, 180° and 270°: the footprint overlap (IoU of the building's instance
pixels) says whether the outline is symmetric under the turn, the mean absolute RGB difference (0..255)
over the pixels that are the building in both says whether its roof looks the same. ``symmetry_summary``
counts, over a dataset's cities, the buildings whose outline is symmetric under some turn and those whose
roof is also (near-)identical under it: for those the satellite crop of the building itself does not
determine the heading. The ``ring`` variant compares the footprint together with ``ring_m`` metres of
ground around it (its own cast shadow, doorstep and the neighbours' edges) and reports its difference
only. ``scripts/synthcity_symmetry.py`` prints the table for dataset versions side by side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from gageo.synthcity.context import CityContext, city_context
from gageo.synthcity.settings import SynthCitySettings

__all__ = ["TURNS_DEG", "BuildingSymmetry", "building_symmetry", "symmetry_summary"]

TURNS_DEG = (90, 180, 270)


@dataclass(frozen=True)
class BuildingSymmetry:
    building_id: int
    shape: str
    iou: dict[int, float]            # turn (deg) -> footprint IoU with the turned footprint
    roof_diff: dict[int, float]      # turn -> mean |RGB difference| over the pixels that are the roof in both
    ring_diff: dict[int, float]      # turn -> mean |RGB difference| over the footprint and its ring of ground

    def symmetric_turns(self, min_iou: float) -> list[int]:
        return [t for t in TURNS_DEG if self.iou[t] >= min_iou]

    def identical_turns(self, min_iou: float, max_diff: float) -> list[int]:
        return [t for t in self.symmetric_turns(min_iou) if self.roof_diff[t] <= max_diff]


def _sample(ctx: CityContext, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(instance ids, RGB float) at the nearest satellite pixel of world points [N,2] (clamped inside)."""
    px = ctx.sat_cam.world_to_pixel(world)
    n = ctx.sat_cam.size
    col = np.clip(np.floor(px[:, 0]).astype(np.int64), 0, n - 1)
    row = np.clip(np.floor(px[:, 1]).astype(np.int64), 0, n - 1)
    return ctx.sat.instance[row, col], ctx.sat.rgb[row, col].astype(np.float32)


def building_symmetry(ctx: CityContext, building_id: int, ring_m: float = 3.0) -> BuildingSymmetry:
    """The footprint IoU and RGB differences of one building under each turn of ``TURNS_DEG``."""
    b = ctx.city.building_index[building_id]
    centre = b.centroid
    e0 = b.outline[1] - b.outline[0]   # edge 0 runs along the building's local +x for every shape
    e0 = e0 / np.linalg.norm(e0)
    e1 = np.array([-e0[1], e0[0]])
    reach = b.radius + ring_m
    step = ctx.sat_cam.gsd / 2.0
    axis = np.arange(-reach, reach + step / 2, step)
    gx, gy = np.meshgrid(axis, axis)
    local = np.column_stack([gx.ravel(), gy.ravel()])
    inside_disc = np.linalg.norm(local, axis=1) <= reach   # a disc: every turn keeps it in place
    local = local[inside_disc]

    def world(pts: np.ndarray) -> np.ndarray:
        return centre + pts[:, :1] * e0 + pts[:, 1:] * e1

    ids, rgb = _sample(ctx, world(local))
    mine = ids == building_id
    # the ring: grid points within ring_m of the footprint (pixel distance to the building's pixels, in a
    # window around its box: beyond it every point is farther than ring_m)
    c0, r0, c1, r1 = ctx.sat_boxes[building_id]
    margin = int(math.ceil(ring_m / ctx.sat_cam.gsd)) + 2
    r0, c0 = max(r0 - margin, 0), max(c0 - margin, 0)
    window = ctx.sat.instance[r0:r1 + margin + 1, c0:c1 + margin + 1] == building_id
    dist_m = cv2.distanceTransform((~window).astype(np.uint8), cv2.DIST_L2, 5) * ctx.sat_cam.gsd
    px = ctx.sat_cam.world_to_pixel(world(local))
    row = np.floor(px[:, 1]).astype(np.int64) - r0
    col = np.floor(px[:, 0]).astype(np.int64) - c0
    in_window = (row >= 0) & (row < window.shape[0]) & (col >= 0) & (col < window.shape[1])
    near = np.zeros(len(local), bool)
    near[in_window] = dist_m[row[in_window], col[in_window]] <= ring_m
    iou, roof_diff, ring_diff = {}, {}, {}
    for turn in TURNS_DEG:
        c, s = math.cos(math.radians(turn)), math.sin(math.radians(turn))
        turned = local @ np.array([[c, s], [-s, c]])   # each point turned by +turn about the centroid
        t_ids, t_rgb = _sample(ctx, world(turned))
        t_mine = t_ids == building_id
        both = mine & t_mine
        union = mine | t_mine
        iou[turn] = float(both.sum() / max(union.sum(), 1))
        diff = np.abs(rgb - t_rgb).mean(1)
        roof_diff[turn] = float(diff[both].mean()) if both.any() else float("inf")
        ring_diff[turn] = float(diff[near].mean()) if near.any() else float("inf")
    return BuildingSymmetry(building_id, b.shape, iou, roof_diff, ring_diff)


def symmetry_summary(settings: SynthCitySettings, cities: list[int] | None = None, min_iou: float = 0.9,
                     max_diff: float = 4.0, ring_m: float = 3.0) -> dict[str, float]:
    """Over the buildings fully seen in the satellite (``min_sat_visible_frac``) of the given cities (all by
    default): how many there are, the share whose footprint is symmetric under some turn, and the share whose
    roof is also identical (mean |RGB difference| <= ``max_diff``) under such a turn."""
    indices = range(settings.cities + settings.unseen_cities) if cities is None else cities
    rows: list[BuildingSymmetry] = []
    for index in indices:
        ctx = city_context(settings, index)
        for bid in sorted(ctx.sat_boxes):
            if ctx.sat_visible.get(bid, 0.0) >= settings.min_sat_visible_frac:
                rows.append(building_symmetry(ctx, bid, ring_m))
    n = len(rows)
    symmetric = [r for r in rows if r.symmetric_turns(min_iou)]
    identical = [r for r in symmetric if r.identical_turns(min_iou, max_diff)]
    roof = [min(r.roof_diff[t] for t in r.symmetric_turns(min_iou)) for r in symmetric]
    ring = [min(r.ring_diff[t] for t in r.symmetric_turns(min_iou)) for r in symmetric]
    return {"buildings": n, "symmetric": len(symmetric) / max(n, 1), "identical": len(identical) / max(n, 1),
            "identical_of_symmetric": len(identical) / max(len(symmetric), 1),
            "roof_diff_median": float(np.median(roof)) if roof else float("nan"),
            "roof_diff_min": float(np.min(roof)) if roof else float("nan"),
            "ring_diff_median": float(np.median(ring)) if ring else float("nan")}
