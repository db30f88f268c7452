"""One SynthCity generation unit (one city x one setup): cameras, targets, written images and records.

``run_unit`` is what ``gageo.synthcity.generate`` runs once per (city, setup), in this process or in a
pool: it writes the city's raw satellite tiles (ground unit of a seen city), samples query cameras
(``ground_cameras`` along the streets, ``drone_cameras`` around buildings), renders each view, keeps the
buildings visible enough in the query and in the satellite (``select_targets``), cuts the satellite
window (a raw tile for train, a crop for val / test) and returns the CMA-Loc records with their per-record
metadata. Each unit draws from a generator seeded with (seed, city, setup) only, so its bytes do not
depend on the number of processes or the order the units run in.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from gageo.synthcity.annotate import annotate_mask, shape_category, size_category
from gageo.synthcity.camera import PinholeCamera, query_c2w_from_angles
from gageo.synthcity.city import TREE_ID_BASE
from gageo.synthcity.context import CityContext, city_context, raw_tiles, split_of, tile_name
from gageo.synthcity.geotiff import write_city_geodata
from gageo.synthcity.render import ViewResult, render_pinhole
from gageo.synthcity.settings import SynthCitySettings

SETUPS = ("ground", "drone")
_CROP_MARGIN_PX = 2      # the target box and the camera stay this far inside a crop
_CULL_RADIUS_M = 260.0


# ------------------------------------------------------------------------------------------ cameras
def ground_cameras(ctx: CityContext, settings: SynthCitySettings, rng: np.random.Generator):
    """Street cameras at fixed spacing along every street, in a seeded random order (lazy)."""
    city = ctx.city
    size = city.size_m
    margin = 12.0
    centre = np.array([size / 2, size / 2])
    cands = []
    for normal, offset, width in city.lines:
        tangent = np.array([-normal[1], normal[0]])
        foot = normal * (offset - normal @ centre) + centre
        t = np.arange(-size, size, settings.ground_spacing_m)
        lateral = rng.uniform(-(width / 2 - 1.0), width / 2 - 1.0, size=len(t))
        pts = foot + t[:, None] * tangent + lateral[:, None] * normal
        ok = (pts >= margin).all(1) & (pts <= size - margin).all(1)
        for p in pts[ok]:
            cands.append((p, normal, tangent))
    for k in rng.permutation(len(cands)):
        p, normal, tangent = cands[k]
        if rng.random() < 0.8:   # face the buildings beside the street, else look along it
            base = normal if rng.random() < 0.5 else -normal
            jitter = rng.uniform(-35, 35)
        else:
            base = tangent if rng.random() < 0.5 else -tangent
            jitter = rng.uniform(-20, 20)
        heading = math.degrees(math.atan2(-base[1], base[0])) + jitter   # yaw: from east towards south
        elevation = rng.uniform(*settings.ground_elevation_deg)
        yaw = _wrap(heading)
        pitch = 90.0 + elevation
        center = np.array([p[0], p[1], settings.ground_eye_height_m])
        cam = PinholeCamera(center, query_c2w_from_angles(yaw, pitch, 0.0), settings.query_size,
                            settings.ground_fov_deg)
        yield cam, (yaw, pitch, 0.0), None


def drone_cameras(ctx: CityContext, settings: SynthCitySettings, rng: np.random.Generator):
    """Three drone views 120 deg apart (random initial yaw) around each sampled building, pitch -45 deg.

    Buildings are visited in a seeded random order; small cities are visited again (new yaw offset and
    altitude) so that both setups reach their pair counts.
    """
    city = ctx.city
    ids = sorted(ctx.sat_boxes)
    tilt = math.radians(settings.drone_pitch_deg)
    order = np.concatenate([rng.permutation(len(ids)) for _ in range(3)]) if ids else []
    for k in order:
        b = city.building_index[ids[k]]
        offset = rng.uniform(0, 360)
        altitude = max(rng.uniform(*settings.drone_altitude_m), b.height + 12.0)
        look = np.array([*b.centroid, 0.5 * b.height])
        dist = (altitude - look[2]) / math.tan(tilt)
        for j in range(3):
            yaw = _wrap(offset + 120.0 * j)
            fwd = np.array([math.cos(math.radians(yaw)), -math.sin(math.radians(yaw))])
            cxy = look[:2] - dist * fwd
            if not ((cxy > 5).all() and (cxy < city.size_m - 5).all()):
                continue
            if city.height_at(cxy) > altitude - 3.0:
                continue
            pitch = 90.0 - settings.drone_pitch_deg
            cam = PinholeCamera(np.array([cxy[0], cxy[1], altitude]), query_c2w_from_angles(yaw, pitch, 0.0),
                                settings.query_size, settings.drone_fov_deg)
            yield cam, (yaw, pitch, 0.0), b.id


def _wrap(deg: float) -> float:
    return float((deg + 180.0) % 360.0 - 180.0)


# ------------------------------------------------------------------------------------------ annotation
def select_targets(ctx: CityContext, settings: SynthCitySettings, cam: PinholeCamera, view: ViewResult,
                   main_id: int | None) -> list[int]:
    """Buildings visible enough in the query and present in the satellite, main one first."""
    s = settings.query_size
    ids, counts = np.unique(view.instance, return_counts=True)
    cam_px = ctx.sat_cam.world_to_pixel(cam.center[:2])
    crop = settings.crop_size - 2 * _CROP_MARGIN_PX
    keep = []
    for bid, area in zip(ids.tolist(), counts.tolist()):
        if bid <= 0 or bid >= TREE_ID_BASE or bid not in ctx.sat_boxes:
            continue
        if area < settings.min_query_area_frac * s * s:
            continue
        if area / max(view.unoccluded.get(bid, area), 1) < settings.min_visible_frac:
            continue
        if ctx.sat_visible.get(bid, 0.0) < settings.min_sat_visible_frac:
            continue
        b = ctx.city.building_index[bid]
        verts = np.concatenate([np.column_stack([b.outline, np.zeros(len(b.outline))]),
                                np.column_stack([b.outline, np.full(len(b.outline), b.height)])])
        uv, z = cam.project(verts)
        if (z <= 0.1).any():
            continue
        x0, y0 = uv.min(0)
        x1, y1 = uv.max(0)
        inter = max(0.0, min(x1, s) - max(x0, 0)) * max(0.0, min(y1, s) - max(y0, 0))
        if 1.0 - inter / max((x1 - x0) * (y1 - y0), 1e-9) > settings.max_border_cut:
            continue
        c0, r0, c1, r1 = ctx.sat_boxes[bid]
        ux0, ux1 = min(c0, cam_px[0]), max(c1 + 1, cam_px[0])
        uy0, uy1 = min(r0, cam_px[1]), max(r1 + 1, cam_px[1])
        if ux1 - ux0 > crop or uy1 - uy0 > crop:
            continue
        keep.append((0 if bid == main_id else 1, -area, bid))
    keep.sort()
    return [bid for _, _, bid in keep]


def _choose_window(lo: float, hi: float, size: int, n_px: int, rng: np.random.Generator | None) -> int | None:
    """Integer offset o with [lo, hi] inside [o + m, o + size - m] and [o, o + size] inside [0, n_px]."""
    first = max(0, int(math.ceil(hi + _CROP_MARGIN_PX - size)))
    last = min(n_px - size, int(math.floor(lo - _CROP_MARGIN_PX)))
    if first > last:
        return None
    return int(rng.integers(first, last + 1)) if rng is not None else (first + last) // 2


# ------------------------------------------------------------------------------------------ units
def _write_image(path: Path, rgb: np.ndarray, settings: SynthCitySettings) -> None:
    params = [cv2.IMWRITE_JPEG_QUALITY, settings.jpeg_quality] if settings.image_format == "jpg" else []
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]), params):
        raise OSError(f"could not write {path}")


def _write_ids(path: Path, instance: np.ndarray) -> None:
    if not cv2.imwrite(str(path), instance.astype(np.uint16)):
        raise OSError(f"could not write {path}")


def run_unit(args: tuple[dict, str, int, str]) -> dict:
    settings_dict, root_str, index, setup = args
    settings = SynthCitySettings.from_any(settings_dict)
    root = Path(root_str)
    ctx = city_context(settings, index)
    city = ctx.city
    ext = settings.image_format
    cdir = root / "urban" / city.name
    subs = ("mono", "crop_sate") + (("sate",) if ctx.seen else ()) + (("ids",) if settings.write_instance_ids else ())
    for sub in subs:
        (cdir / sub).mkdir(parents=True, exist_ok=True)
    n_px = ctx.sat_cam.size
    tiles = raw_tiles(settings, n_px)
    if setup == "ground" and ctx.seen:
        for col, row in tiles:
            _write_image(cdir / "sate" / tile_name(col, row, ext),
                         ctx.sat.rgb[row:row + settings.raw_size, col:col + settings.raw_size], settings)
            if settings.write_instance_ids:
                _write_ids(cdir / "ids" / tile_name(col, row, "png"),
                           ctx.sat.instance[row:row + settings.raw_size, col:col + settings.raw_size])
    if setup == "ground" and settings.geotiff:   # once per city; draws nothing from any generator

        write_city_geodata(root, settings, index, ctx)
    target = (settings.ground_pairs_per_city if setup == "ground" else settings.drone_pairs_per_city)
    if not ctx.seen:
        target = settings.unseen_pairs_per_city
    rng = np.random.default_rng(np.random.SeedSequence([settings.seed, index, 2 + SETUPS.index(setup)]))
    cams = ground_cameras(ctx, settings, rng) if setup == "ground" else drone_cameras(ctx, settings, rng)
    records: list[tuple[str, dict, dict]] = []
    views = 0
    mesh = city.mesh
    centres = mesh.tris.mean(1)[:, :2]
    for view_index, (cam, angles, main_id) in enumerate(cams):
        if len(records) >= target:
            break
        near = np.linalg.norm(centres - cam.center[:2], axis=1) < _CULL_RADIUS_M
        view = render_pinhole(cam, mesh.select(near), city.ground, city.light)
        targets = select_targets(ctx, settings, cam, view, main_id)
        if not targets:
            continue
        split = split_of(ctx, city.building_index[targets[0]].centroid)
        targets = [t for t in targets if split_of(ctx, city.building_index[t].centroid) == split]
        targets = targets[: settings.max_targets_per_view]
        yaw, pitch, roll = angles
        compass = (yaw + 90.0) % 360.0   # heading clockwise from north (yaw is from east towards south)
        if setup == "ground":
            stem = f"r{int(round(yaw))}_{cam.center[0]:.2f},{cam.center[1]:.2f}_synth_{city.name}g{view_index:05d}" \
                   f"_d{int(round(compass)) % 360}_z3"
            sat_stem = stem.split("_", 1)[1]
        else:
            stem = f"drone_{cam.center[0]:.2f},{cam.center[1]:.2f}_{city.name}d{view_index:05d}" \
                   f"_h{int(round(cam.center[2]))}_p{int(round(settings.drone_pitch_deg))}"
            sat_stem = stem[len("drone_"):].rsplit("_p", 1)[0]
        mono_name = f"{stem}.{ext}"
        cam_px = ctx.sat_cam.world_to_pixel(cam.center[:2])
        wrote_view = False
        for bid in targets:
            q_mask = view.instance == bid
            q_ann = annotate_mask(q_mask)
            c0, r0, c1, r1 = ctx.sat_boxes[bid]
            lo_x, hi_x = min(c0, cam_px[0]), max(c1 + 1, cam_px[0])
            lo_y, hi_y = min(r0, cam_px[1]), max(r1 + 1, cam_px[1])
            if split == "train":
                # the raw tile containing target and camera with the largest margin
                best = None
                for col, row in tiles:
                    m = min(lo_x - col, lo_y - row, col + settings.raw_size - hi_x, row + settings.raw_size - hi_y)
                    if m >= _CROP_MARGIN_PX and (best is None or m > best[0]):
                        best = (m, col, row)
                if best is None:
                    continue
                _, wc, wr = best
                wsize = settings.raw_size
                sat_name = tile_name(wc, wr, ext)
            else:
                wc = _choose_window(lo_x, hi_x, settings.crop_size, n_px, rng)
                wr = _choose_window(lo_y, hi_y, settings.crop_size, n_px, rng)
                if wc is None or wr is None:
                    continue
                wsize = settings.crop_size
                sat_name = f"{sat_stem}_b{bid:04d}.{ext}"
            win_ids = ctx.sat.instance[wr:wr + wsize, wc:wc + wsize]
            s_mask = win_ids == bid
            s_ann = annotate_mask(s_mask)
            win_cam = ctx.sat_cam.sub_window(wc, wr, wsize)
            cam_pos = win_cam.world_to_pixel(cam.center[:2])
            if split != "train":
                _write_image(cdir / "crop_sate" / sat_name, ctx.sat.rgb[wr:wr + wsize, wc:wc + wsize], settings)
                if settings.write_instance_ids:
                    _write_ids(cdir / "ids" / f"{sat_name.rsplit('.', 1)[0]}.png", win_ids)
            if not wrote_view:
                _write_image(cdir / "mono" / mono_name, view.rgb, settings)
                if settings.write_instance_ids:
                    _write_ids(cdir / "ids" / f"{stem}.png", view.instance)
                wrote_view = True
            record = {
                "city": city.name,
                "mono_filename": mono_name,
                "sat_filename": sat_name,
                "mono_point": q_ann["point"],
                "mono_bbox": q_ann["bbox"],
                "mono_segmentation": q_ann["segmentation"],
                "sate_point": s_ann["point"],
                "sate_bbox": s_ann["bbox"],
                "sate_segmentation": s_ann["segmentation"],
                "relative_yaw": round(yaw, 4),
                "relative_pitch": round(pitch, 4),
                "relative_roll": round(roll, 4),
                "task_type": setup,
                "size_category": size_category(float(s_mask.sum()), settings.crop_size ** 2),
                "shape_category": shape_category(s_mask),
                "camera_position": [round(float(cam_pos[0]), 3), round(float(cam_pos[1]), 3)],
            }
            extra = {
                "building_id": int(bid),
                "building_shape": city.building_index[bid].shape,
                "building_height_m": round(city.building_index[bid].height, 6),
                "footprint_world": np.round(city.building_index[bid].outline, 6).tolist(),
                "view": f"{city.name}/{setup}/{view_index:05d}",
                "heading_deg": round(compass, 6),
                "query_camera": cam.to_json(),
                "satellite_camera": win_cam.to_json(),
                "satellite_window_px": [wc, wr, wsize],
                "style": city.style.name,
            }
            records.append((split, record, extra))
        views += int(wrote_view)
    return {"city": city.name, "setup": setup, "records": records, "views": views,
            "buildings": len(city.buildings), "trees": len(city.trees), "style": city.style.name,
            "tiles": len(tiles) if ctx.seen else 0}
