"""What an area search writes: a GeoJSON FeatureCollection of its candidates, a JSON record, an overview PNG.

GeoJSON layout (RFC 7946): one Feature per candidate, best first; ``geometry`` is the footprint polygon in
WGS84 longitude / latitude (``rasterio.warp.transform_geom`` from the raster's CRS), as the RFC requires of
GeoJSON, so any GIS or web map reads it. The raster's own CRS is stated at the top (``map_crs``, an EPSG code
or WKT) and every feature carries the exact native geometry under ``properties.map_geometry``
(``shapely.geometry.mapping``), the box ``box_map`` (min x, min y, max x, max y), the camera position
``camera_map`` (and ``camera_lonlat``), the heading in degrees clockwise from grid north
(``gageo.search.geometry``), the score, rank, window and the number of merged duplicates. A reader that
wants metres uses the ``map_*`` members; the RFC-7946 ``geometry`` is for display.

The overview is the whole raster read downsampled (``read_overview``) with the candidates drawn: footprint
outline and rank / score label (rank 1 red, the others orange), the camera as a dot with its heading
arrow, the prior disc (blue) and, when given, a ground truth (green).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

__all__ = ["draw_overview", "result_geojson", "result_record", "write_result"]

_RED, _ORANGE, _GREEN, _BLUE = (230, 30, 30), (255, 150, 0), (30, 200, 60), (60, 120, 255)


def _lonlat(crs: Any, x: float, y: float) -> list[float]:
    from rasterio.warp import transform

    xs, ys = transform(crs, "EPSG:4326", [x], [y])
    return [round(float(xs[0]), 8), round(float(ys[0]), 8)]


def _candidate_properties(result: Any, rank: int, cand: Any) -> dict[str, Any]:
    from shapely.geometry import mapping

    return {
        "rank": rank, "score": round(cand.score, 6), "query_id": result.query.id,
        "map_crs": result.area.crs_string, "map_geometry": mapping(cand.footprint),
        "footprint_area_m2": round(float(cand.footprint.area), 3),
        "centre_map": [round(v, 3) for v in cand.centre_xy],
        "box_map": [round(v, 3) for v in cand.box],
        "camera_map": [round(v, 3) for v in cand.camera_xy],
        "camera_lonlat": _lonlat(result.area.crs, *cand.camera_xy),
        "heading_deg": None if cand.heading_deg is None else round(cand.heading_deg, 3),
        "heading_convention": "degrees clockwise from grid north (the map CRS's +y axis)",
        "yaw_deg": round(cand.yaw_deg, 3), "pitch_deg": round(cand.pitch_deg, 3), "roll_deg": round(cand.roll_deg, 3),
        "window": cand.window, "window_map": [round(v, 3) for v in cand.window_box],
        "mask_parts": cand.mask_parts, "mask_area_m2": round(cand.mask_area_m2, 3),
        "merged_duplicates": cand.merged, "object_query": cand.object_query,
    }


def result_geojson(result: Any) -> dict[str, Any]:
    """The FeatureCollection of a ``SearchResult`` (module docstring)."""
    from rasterio.warp import transform_geom
    from shapely.geometry import mapping

    features = [{"type": "Feature", "id": rank,
                 "geometry": transform_geom(result.area.crs, "EPSG:4326", mapping(c.footprint)),
                 "properties": _candidate_properties(result, rank, c)}
                for rank, c in enumerate(result.candidates, start=1)]
    return {"type": "FeatureCollection", "name": f"gageo area search: {result.query.id}",
            "map_crs": result.area.crs_string, "area": str(result.area.path), "query": result.query.source,
            "prompt": {"type": result.query.prompt_type, result.query.prompt_type: result.query.prompt_original},
            "features": features}


def result_record(result: Any) -> dict[str, Any]:
    """A JSON-ready summary (one line of ``results.jsonl`` in batch mode)."""
    prior = None if result.prior is None else {"x": result.prior.x, "y": result.prior.y,
                                               "radius_m": result.prior.radius_m}
    return {
        "id": result.query.id, "query": result.query.source, "area": str(result.area.path),
        "map_crs": result.area.crs_string, "raster_size": [result.area.width, result.area.height],
        "pixel_size_m": result.area.pixel_size_m, "window_px": result.window_side_px,
        "window_m": round(result.window_m, 4), "windows_total": result.windows_total,
        "windows_searched": result.windows_searched, "window_answers": result.raw_candidates,
        "prior": prior, "precision": result.precision, "seconds": round(result.seconds, 4),
        "checkpoint": result.checkpoint,
        "prompt": {"type": result.query.prompt_type, result.query.prompt_type: result.query.prompt_original},
        "candidates": [_candidate_properties(result, rank, c) for rank, c in enumerate(result.candidates, start=1)],
    }


def _ring_px(geom: Any, area: Any, scale: float) -> list[np.ndarray]:
    from gageo.search.raster import map_to_pixel

    polys = getattr(geom, "geoms", [geom])
    out = []
    for p in polys:
        xs, ys = np.asarray(p.exterior.coords).T
        c, r = map_to_pixel(area.transform, xs, ys)
        out.append(np.round(np.stack([c, r], -1) * scale).astype(np.int32))
    return out


def draw_overview(result: Any, max_side: int = 1600, truth: dict[str, Any] | None = None) -> np.ndarray:
    """uint8 RGB overview of the area with the candidates (module docstring). ``truth``: optional
    ``{"footprint": shapely geometry, "camera_xy": (x, y)}`` in map coordinates."""
    from gageo.search.raster import map_to_pixel, read_overview

    area = result.area
    image, scale = read_overview(area, max_side)
    img = np.ascontiguousarray(image.copy())
    t = max(1, int(round(min(img.shape[:2]) / 400)))

    def px(x: float, y: float) -> tuple[int, int]:
        c, r = map_to_pixel(area.transform, x, y)
        return int(round(float(c) * scale)), int(round(float(r) * scale))

    if result.prior is not None:
        cv2.circle(img, px(result.prior.x, result.prior.y),
                   int(round(result.prior.radius_m / area.pixel_size_m * scale)), _BLUE, t, cv2.LINE_AA)
    if truth is not None:
        if truth.get("footprint") is not None:
            cv2.polylines(img, _ring_px(truth["footprint"], area, scale), True, _GREEN, 2 * t, cv2.LINE_AA)
        if truth.get("camera_xy") is not None:
            cv2.drawMarker(img, px(*truth["camera_xy"]), _GREEN, cv2.MARKER_CROSS, 8 * t, 2 * t)
    for rank, cand in reversed(list(enumerate(result.candidates, start=1))):
        colour = _RED if rank == 1 else _ORANGE
        cv2.polylines(img, _ring_px(cand.footprint, area, scale), True, colour, (2 if rank == 1 else 1) * t,
                      cv2.LINE_AA)
        cx, cy = px(*cand.camera_xy)
        cv2.circle(img, (cx, cy), 3 * t, colour, -1, cv2.LINE_AA)
        if cand.heading_deg is not None:
            a = np.radians(cand.heading_deg)
            length = 12 * t
            tip = (int(round(cx + length * np.sin(a))), int(round(cy - length * np.cos(a))))
            cv2.arrowedLine(img, (cx, cy), tip, colour, t, cv2.LINE_AA, tipLength=0.35)
        lx, ly = px(cand.footprint.bounds[0], cand.footprint.bounds[3])
        cv2.putText(img, f"{rank}:{cand.score:.3f}", (lx, max(10, ly - 3)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.35 * t, colour, t, cv2.LINE_AA)
    return img


def write_result(result: Any, out_dir: str | Path, overview: bool = True, overview_max_side: int = 1600,
                 truth: dict[str, Any] | None = None, stem: str | None = None) -> dict[str, str]:
    """Write ``<stem>.geojson``, ``<stem>.json`` and (optionally) ``<stem>_overview.png``; their paths."""
    from gageo.viz.overlay import save_png

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = stem or result.query.id
    paths = {"geojson": str(out / f"{stem}.geojson"), "json": str(out / f"{stem}.json")}
    Path(paths["geojson"]).write_text(json.dumps(result_geojson(result)) + "\n")
    Path(paths["json"]).write_text(json.dumps(result_record(result), indent=1) + "\n")
    if overview:
        paths["overview"] = str(out / f"{stem}_overview.png")
        save_png(paths["overview"], draw_overview(result, overview_max_side, truth))
    return paths


def summary_lines(results: Sequence[Any]) -> list[str]:
    lines = []
    for r in results:
        if not r.candidates:
            lines.append(f"{r.query.id}: no candidate")
            continue
        c = r.candidates[0]
        lines.append(f"{r.query.id}: best score {c.score:.3f} centre ({c.centre_xy[0]:.1f}, {c.centre_xy[1]:.1f}) "
                     f"camera ({c.camera_xy[0]:.1f}, {c.camera_xy[1]:.1f}) heading "
                     f"{'-' if c.heading_deg is None else f'{c.heading_deg:.1f}'} deg [{r.area.crs_string}]; "
                     f"{r.windows_searched}/{r.windows_total} windows, {r.seconds:.2f} s")
    return lines
