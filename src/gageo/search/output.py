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
outline and rank / score label (rank 1 red, then orange to yellow by rank), the camera as a dot with its
heading arrow, the prior disc (blue) and, when given, a ground truth (green). A title bar states the query,
found / not found and the best score (against ``min_score``), a legend explains the colours and a scale bar
gives metres. ``search_log_lines`` is ``search.log``: the settings, then per query the windows each stage
scored and the seconds of each stage.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

__all__ = ["draw_overview", "rank_colour", "result_geojson", "result_record", "scale_bar_m", "search_log_lines",
           "write_result"]

_RED, _ORANGE, _GREEN, _BLUE = (230, 30, 30), (255, 150, 0), (30, 200, 60), (60, 120, 255)
_WHITE, _BLACK, _YELLOW = (255, 255, 255), (0, 0, 0), (255, 235, 0)


def rank_colour(rank: int, count: int) -> tuple[int, int, int]:
    """Rank 1 red; ranks 2 .. count from orange to yellow, so the order shows without reading the labels."""
    if rank == 1:
        return _RED
    f = 0.0 if count <= 2 else (rank - 2) / (count - 2)
    return tuple(int(round(a + f * (b - a))) for a, b in zip(_ORANGE, _YELLOW, strict=True))  # type: ignore


def scale_bar_m(width_m: float) -> float:
    """A round scale-bar length (1, 2 or 5 x 10^n metres) of at most a quarter of ``width_m``."""
    import math

    target = width_m / 4.0
    base = 10.0 ** math.floor(math.log10(target))
    return max(m * base for m in (1.0, 2.0, 5.0) if m * base <= target)


def _lonlat(crs: Any, x: float, y: float) -> list[float]:
    from rasterio.warp import transform

    xs, ys = transform(crs, "EPSG:4326", [x], [y])
    return [round(float(xs[0]), 8), round(float(ys[0]), 8)]


def _candidate_properties(result: Any, rank: int, cand: Any) -> dict[str, Any]:
    from shapely.geometry import mapping

    return {
        "rank": rank, "score": round(cand.score, 6), "query_id": result.query.id,
        "rank_score": None if cand.rank_score is None else round(cand.rank_score, 6),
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


def _found(result: Any) -> dict[str, Any]:
    """Found or not, the best window score (before ``min_score``) and the threshold: shown with every result."""
    best = getattr(result, "best_score", None)
    return {"found": bool(result.candidates), "best_score": None if best is None else round(float(best), 6),
            "min_score": getattr(result, "min_score", None)}


def _stages(result: Any) -> dict[str, Any]:
    return {"windows_full": getattr(result, "windows_full", result.windows_searched),
            "coarse_top_k": None if getattr(result, "settings", None) is None else result.settings.coarse_top_k,
            "coarse_score": None if getattr(result, "settings", None) is None else result.settings.coarse_score,
            "rank_by": None if getattr(result, "settings", None) is None else result.settings.rank_by,
            "stage_seconds": {k: round(v, 4) for k, v in (getattr(result, "stage_seconds", None) or {}).items()}}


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
            **_found(result), "features": features}


def result_record(result: Any) -> dict[str, Any]:
    """A JSON-ready summary (one line of ``results.jsonl`` in batch mode)."""
    prior = None if result.prior is None else {"x": result.prior.x, "y": result.prior.y,
                                               "radius_m": result.prior.radius_m}
    return {
        "id": result.query.id, "query": result.query.source, "area": str(result.area.path),
        "map_crs": result.area.crs_string, "raster_size": [result.area.width, result.area.height],
        "pixel_size_m": result.area.pixel_size_m, "window_px": result.window_side_px,
        "window_m": round(result.window_m, 4), "windows_total": result.windows_total,
        "windows_searched": result.windows_searched, **_stages(result), "window_answers": result.raw_candidates,
        **_found(result),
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


def _text(img: np.ndarray, text: str, org: tuple[int, int], size: float, colour: tuple, t: int) -> None:
    """Text with a dark outline, legible on any imagery."""
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, size, _BLACK, t + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, size, colour, t, cv2.LINE_AA)


def _legend_size(entries: list[tuple[str, tuple, str]], t: int) -> tuple[int, int]:
    (tw, _), _ = cv2.getTextSize(max((e[2] for e in entries), key=len), cv2.FONT_HERSHEY_SIMPLEX, 0.4 * t, t)
    return 30 * t + tw + 8 * t, 16 * t * len(entries) + 8 * t


def _legend(img: np.ndarray, entries: list[tuple[str, tuple, str]], x0: int, y0: int, t: int
            ) -> tuple[int, int, int, int]:
    """A legend box with its top-left corner at (x0, y0); ``entries``: (kind, colour, label) with kind
    line / dot / disc / cross. Returns its (x0, y0, x1, y1)."""
    row = 16 * t
    w, h = _legend_size(entries, t)
    x1, y1 = x0 + w, y0 + h
    cv2.rectangle(img, (x0, y0), (x1, y1), (245, 245, 245), -1)
    cv2.rectangle(img, (x0, y0), (x1, y1), _BLACK, 1)
    for i, (kind, colour, label) in enumerate(entries):
        cy = y0 + 4 * t + row * i + row // 2
        sx = x0 + 6 * t
        if kind == "line":
            cv2.line(img, (sx, cy), (sx + 18 * t, cy), colour, 2 * t)
        elif kind == "dot":
            cv2.circle(img, (sx + 9 * t, cy), 3 * t, colour, -1, cv2.LINE_AA)
            cv2.arrowedLine(img, (sx + 9 * t, cy), (sx + 18 * t, cy - 5 * t), colour, t, cv2.LINE_AA, tipLength=0.35)
        elif kind == "disc":
            cv2.circle(img, (sx + 9 * t, cy), 6 * t, colour, t, cv2.LINE_AA)
        else:
            cv2.drawMarker(img, (sx + 9 * t, cy), colour, cv2.MARKER_CROSS, 10 * t, 2 * t)
        cv2.putText(img, label, (sx + 24 * t, cy + 4 * t), cv2.FONT_HERSHEY_SIMPLEX, 0.4 * t, _BLACK, t, cv2.LINE_AA)
    return x0, y0, x1, y1


def _title_height(t: int) -> int:
    return 20 * t


def _scale_bar(img: np.ndarray, metres_per_px: float, t: int, bottom: int, map_w: int
               ) -> tuple[int, int, int, float]:
    """A black-and-white bar of a round length (at most a quarter of the map's ``map_w`` pixels) in the map's
    bottom-left corner (the map ends at row ``bottom``); (x0, x1, y, metres)."""
    metres = scale_bar_m(map_w * metres_per_px)
    length = int(round(metres / metres_per_px))
    x0, y = 10 * t, bottom - 12 * t
    cv2.rectangle(img, (x0 - 3 * t, y - 18 * t), (x0 + length + 3 * t, y + 5 * t), (245, 245, 245), -1)
    cv2.rectangle(img, (x0, y - 2 * t), (x0 + length - 1, y + 2 * t), _BLACK, -1)
    cv2.rectangle(img, (x0, y - 2 * t), (x0 + length // 2 - 1, y + 2 * t), _WHITE, -1)
    cv2.rectangle(img, (x0, y - 2 * t), (x0 + length - 1, y + 2 * t), _BLACK, 1)
    label = f"{metres:g} m"
    cv2.putText(img, label, (x0, y - 6 * t), cv2.FONT_HERSHEY_SIMPLEX, 0.4 * t, _BLACK, t, cv2.LINE_AA)
    return x0, x0 + length - 1, y, metres


def overview_title(result: Any) -> str:
    found = _found(result)
    best = "-" if found["best_score"] is None else f"{found['best_score']:.3f}"
    if found["found"]:
        head = f"found, best score {result.candidates[0].score:.3f} ({len(result.candidates)} candidates)"
    else:
        head = f"NOT FOUND: best score {best} < min_score {found['min_score']}"
    return f"{result.query.id}: {head}; full network on {getattr(result, 'windows_full', result.windows_searched)}" \
           f"/{result.windows_total} windows"


def draw_overview(result: Any, max_side: int = 1600, truth: dict[str, Any] | None = None) -> np.ndarray:
    """uint8 RGB overview of the area with the candidates (module docstring): a title bar above the map,
    the legend in a panel to its right (so that neither hides any of the raster), the scale bar on the map's
    bottom-left corner. ``truth``: optional ``{"footprint": shapely geometry, "camera_xy": (x, y)}`` in map
    coordinates."""
    from gageo.search.raster import map_to_pixel, read_overview

    area = result.area
    image, scale = read_overview(area, max_side)
    t = max(1, int(round(min(image.shape[:2]) / 400)))
    title_h = _title_height(t)
    count = len(result.candidates)
    entries: list[tuple[str, tuple, str]] = [("line", rank_colour(r, count), f"rank {r}")
                                             for r in range(1, min(count, 3) + 1)]
    if count > 3:
        entries.append(("line", rank_colour(count, count), f"... rank {count}"))
    entries.append(("dot", _RED, "camera + heading"))
    if result.prior is not None:
        entries.append(("disc", _BLUE, f"prior {result.prior.radius_m:g} m"))
    if truth is not None:
        entries.append(("line", _GREEN, "ground truth"))
        entries.append(("cross", _GREEN, "true camera"))
    legend_w, legend_h = _legend_size(entries, t)
    map_h, map_w = image.shape[:2]
    canvas = np.full((title_h + max(map_h, legend_h + 12 * t), map_w + legend_w + 12 * t, 3), 40, np.uint8)
    canvas[title_h : title_h + map_h, :map_w] = image
    img = np.ascontiguousarray(canvas)

    def px(x: float, y: float) -> tuple[int, int]:
        c, r = map_to_pixel(area.transform, x, y)
        return int(round(float(c) * scale)), int(round(float(r) * scale)) + title_h

    def ring(geom: Any) -> list[np.ndarray]:
        return [r + np.array([0, title_h], np.int32) for r in _ring_px(geom, area, scale)]

    if result.prior is not None:
        cv2.circle(img, px(result.prior.x, result.prior.y),
                   int(round(result.prior.radius_m / area.pixel_size_m * scale)), _BLUE, t, cv2.LINE_AA)
    if truth is not None:
        if truth.get("footprint") is not None:
            cv2.polylines(img, ring(truth["footprint"]), True, _GREEN, 2 * t, cv2.LINE_AA)
        if truth.get("camera_xy") is not None:
            cv2.drawMarker(img, px(*truth["camera_xy"]), _GREEN, cv2.MARKER_CROSS, 8 * t, 2 * t)
    for rank, cand in reversed(list(enumerate(result.candidates, start=1))):
        colour = rank_colour(rank, count)
        cv2.polylines(img, ring(cand.footprint), True, colour, (2 if rank == 1 else 1) * t, cv2.LINE_AA)
        cx, cy = px(*cand.camera_xy)
        cv2.circle(img, (cx, cy), 3 * t, colour, -1, cv2.LINE_AA)
        if cand.heading_deg is not None:
            a = np.radians(cand.heading_deg)
            length = 12 * t
            tip = (int(round(cx + length * np.sin(a))), int(round(cy - length * np.cos(a))))
            cv2.arrowedLine(img, (cx, cy), tip, colour, t, cv2.LINE_AA, tipLength=0.35)
        lx, ly = px(cand.footprint.bounds[0], cand.footprint.bounds[3])
        _text(img, f"{rank}:{cand.score:.3f}", (lx, max(title_h + 10, ly - 3)), 0.35 * t, colour, t)
    img[:title_h] = 40   # labels near the top edge stay off the title bar
    title = overview_title(result)
    size = 0.4 * t
    (tw, _), _ = cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, size, t)
    size *= min(1.0, (img.shape[1] - 10 * t) / max(tw, 1))   # the whole title fits the width
    cv2.putText(img, title, (5 * t, title_h - 6 * t), cv2.FONT_HERSHEY_SIMPLEX, size,
                _WHITE if count else (255, 120, 120), t, cv2.LINE_AA)
    _legend(img, entries, map_w + 6 * t, title_h + 6 * t, t)
    _scale_bar(img, area.pixel_size_m / scale, t, title_h + map_h, map_w)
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


def search_log_lines(settings: Any, results: Sequence[Any]) -> list[str]:
    """``search.log``: every search setting, then per query the windows of each stage (total, after the
    prior, after the coarse stage) and the wall seconds of each stage."""
    from dataclasses import asdict

    lines = ["settings: " + ", ".join(f"{k}={v}" for k, v in asdict(settings).items())]
    for r in results:
        stages = getattr(r, "stage_seconds", None) or {}
        found = _found(r)
        lines.append(
            f"{r.query.id}: windows total {r.windows_total}, after prior {r.windows_searched}, after coarse "
            f"{getattr(r, 'windows_full', r.windows_searched)} (full network); seconds "
            + ", ".join(f"{k} {v:.3f}" for k, v in stages.items())
            + f"; found {found['found']}, best score {found['best_score']}, min_score {found['min_score']}")
    return lines


def summary_lines(results: Sequence[Any]) -> list[str]:
    lines = []
    for r in results:
        if not r.candidates:
            best = getattr(r, "best_score", None)
            lines.append(f"{r.query.id}: not found (best score {'-' if best is None else f'{best:.3f}'} < "
                         f"min_score {getattr(r, 'min_score', None)})")
            continue
        c = r.candidates[0]
        lines.append(f"{r.query.id}: best score {c.score:.3f} centre ({c.centre_xy[0]:.1f}, {c.centre_xy[1]:.1f}) "
                     f"camera ({c.camera_xy[0]:.1f}, {c.camera_xy[1]:.1f}) heading "
                     f"{'-' if c.heading_deg is None else f'{c.heading_deg:.1f}'} deg [{r.area.crs_string}]; "
                     f"{getattr(r, 'windows_full', r.windows_searched)}/{r.windows_total} windows, {r.seconds:.2f} s")
    return lines
