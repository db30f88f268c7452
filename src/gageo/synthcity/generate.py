"""Generate a SynthCity dataset in the official CMA-Loc layout and schema, and reuse it by fingerprint.

Output under ``root``::

    json/{train_all,val_all,test_all,unseen_test}.json     official records (one list per split)
    urban/<city>/mono/<file>        query views (ground: ``r{yaw}_..._z3``; drone: ``drone_..._p45``)
    urban/<city>/sate/<tile>        raw satellite tiles (raw_size px), referenced by train records
    urban/<city>/crop_sate/<file>   satellite crops (crop_size px) containing target and camera: val / test
    urban/<city>/ids/<file>.png     uint16 instance ids of every written view (``write_instance_ids``)
    meta/<split>.json               per record, same order: building id, exact cameras (intrinsics, poses)
    triplets/{seen,unseen}_triplets.json   ground -> drone triplets (University-1652 style; paths from root)
    geo/                            with ``geotiff``: city orthophoto GeoTIFFs, footprints, map-frame records
                                    (``gageo.synthcity.geotiff``)
    synthcity.json                  manifest: settings, fingerprint, statistics, ``complete`` flag

Work is split into units (one city x one setup), each seeded from (seed, city, setup) only, so the
bytes do not depend on the number of processes; records are concatenated in unit order. Seen cities are
split spatially: the city is cut into 80 m cells, a seeded share of the cells is val / test, and a view
belongs to the split of its main target (other targets of the view must share that split). The rotation
and image conventions are those of ``gageo.synthcity.camera``.
"""

from __future__ import annotations

import fcntl
import json
import math
import multiprocessing as mp
import os
import shutil
import time
from collections.abc import Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gageo.synthcity.annotate import annotate_mask, shape_category, size_category
from gageo.synthcity.camera import OrthoSatellite, PinholeCamera, query_c2w_from_angles
from gageo.synthcity.city import STYLE_ORDER, STYLES, TREE_ID_BASE, City, build_city
from gageo.synthcity.render import ViewResult, render_pinhole, render_satellite
from gageo.synthcity.settings import GENERATOR_VERSION, SynthCitySettings

SPLIT_FILES = {"train": "train_all.json", "val": "val_all.json", "test": "test_all.json",
               "unseen_test": "unseen_test.json"}
MANIFEST = "synthcity.json"
SETUPS = ("ground", "drone")
_CELL_M = 80.0
_CROP_MARGIN_PX = 2      # the target box and the camera stay this far inside a crop
_CULL_RADIUS_M = 260.0


# ------------------------------------------------------------------------------------------ cities
def city_names(settings: SynthCitySettings) -> list[tuple[str, str, bool]]:
    """(name, style, seen) of every city, seen first."""
    out = []
    for i in range(settings.cities + settings.unseen_cities):
        seen = i < settings.cities
        style = STYLE_ORDER[(i + settings.seed) % len(STYLE_ORDER)]
        name = f"SynthCity{i:02d}" if seen else f"SynthUnseen{i - settings.cities:02d}"
        out.append((name, style, seen))
    return out


@dataclass
class CityContext:
    """A generated city with its whole-city satellite render and per-building satellite statistics."""

    city: City
    sat_cam: OrthoSatellite
    sat: ViewResult
    sat_boxes: dict[int, tuple[int, int, int, int]]   # building id -> (col0, row0, col1, row1) inclusive
    sat_visible: dict[int, float]                      # building id -> visible / footprint pixels
    cell_split: np.ndarray                             # [n, n] split name per 80 m cell
    seen: bool


_CACHE: dict[tuple[str, int], CityContext] = {}


def clear_city_cache() -> None:
    """Forget the per-process cached city (benchmarks use it to time a cold build)."""
    _CACHE.clear()


def city_context(settings: SynthCitySettings, index: int) -> CityContext:
    """The city ``index`` of ``settings`` with its satellite render (cached: one city per process)."""
    key = (settings.fingerprint(), index)
    if key in _CACHE:
        return _CACHE[key]
    name, style, seen = city_names(settings)[index]
    gsd = settings.gsd
    n_px = int(round(settings.city_size_m / gsd))
    size_m = n_px * gsd
    city = build_city(name, STYLES[style], np.random.SeedSequence([settings.seed, index, 0]), size_m, gsd)
    sat_cam = OrthoSatellite((0.0, size_m), gsd, n_px)
    sat = render_satellite(sat_cam, city.mesh, city.ground.rgb, city.light)
    footprint = _footprint_counts(city, sat_cam)
    ids, rows, cols = _instance_pixels(sat.instance)
    boxes, visible = {}, {}
    for bid in city.building_index:
        sel = ids == bid
        if not sel.any():
            continue
        boxes[bid] = (int(cols[sel].min()), int(rows[sel].min()), int(cols[sel].max()), int(rows[sel].max()))
        visible[bid] = float(sel.sum()) / max(footprint.get(bid, 1), 1)
    n_cells = int(math.ceil(size_m / _CELL_M))
    rng = np.random.default_rng(np.random.SeedSequence([settings.seed, index, 1]))
    order = rng.permutation(n_cells * n_cells)
    n_test = int(round(settings.test_fraction * n_cells * n_cells))
    n_val = int(round(settings.val_fraction * n_cells * n_cells))
    cells = np.full(n_cells * n_cells, "train", dtype=object)
    cells[order[:n_test]] = "test"
    cells[order[n_test:n_test + n_val]] = "val"
    if not seen:
        cells[:] = "unseen_test"
    ctx = CityContext(city, sat_cam, sat, boxes, visible, cells.reshape(n_cells, n_cells), seen)
    _CACHE.clear()   # one city at a time per process keeps memory flat at paper-like sizes
    _CACHE[key] = ctx
    return ctx


def _instance_pixels(instance: np.ndarray):
    rows, cols = np.nonzero((instance > 0) & (instance < TREE_ID_BASE))
    return instance[rows, cols], rows, cols


def _footprint_counts(city: City, cam: OrthoSatellite) -> dict[int, int]:
    """Pixels each building's footprint covers in the satellite image when nothing occludes it."""
    from gageo.synthcity.render import rasterize

    roof = city.mesh.tris[..., 2].min(1) > 0.5       # roof triangles are above the ground, walls touch it
    roof &= city.mesh.instance < TREE_ID_BASE
    mesh = city.mesh.select(roof)
    xy, depth = cam.project(mesh.tris)
    s = cam.size
    return rasterize(xy, -depth, s, np.full(s * s, -np.inf), np.full(s * s, -1, np.int64), mesh.instance)


def split_of(ctx: CityContext, xy: np.ndarray) -> str:
    n = ctx.cell_split.shape[0]
    i = min(max(int(xy[1] // _CELL_M), 0), n - 1)
    j = min(max(int(xy[0] // _CELL_M), 0), n - 1)
    return str(ctx.cell_split[i, j])


def raw_tiles(settings: SynthCitySettings, n_px: int) -> list[tuple[int, int]]:
    """Top-left pixel offsets (col, row) of the raw satellite tiles of a city (half-tile overlap)."""
    raw = settings.raw_size
    n = max(int(math.ceil((n_px - raw) / (raw / 2))) + 1, 1)
    offs = np.unique(np.round(np.linspace(0, n_px - raw, n)).astype(int))
    return [(int(c), int(r)) for r in offs for c in offs]


def tile_name(col: int, row: int, ext: str) -> str:
    return f"tile_c{col:05d}_r{row:05d}.{ext}"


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


def _unit(args: tuple[dict, str, int, str]) -> dict:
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
        from gageo.synthcity.geotiff import write_city_geodata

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


# ------------------------------------------------------------------------------------------ driver
def _triplets(split_records: list[tuple[dict, dict]]) -> list[dict]:
    """Ground -> drone triplets: the first ground and first drone record of every building seen in both."""
    first: dict[tuple[str, int, str], tuple[dict, dict]] = {}
    for rec, extra in split_records:
        key = (rec["city"], extra["building_id"], rec["task_type"])
        first.setdefault(key, (rec, extra))
    out = []
    for (city, bid, task), (g, _) in first.items():
        if task != "ground" or (city, bid, "drone") not in first:
            continue
        d, _ = first[(city, bid, "drone")]
        out.append({
            "city": city,
            "building_id": bid,
            "ground_image": f"urban/{city}/mono/{g['mono_filename']}",
            "drone_image": f"urban/{city}/mono/{d['mono_filename']}",
            "satellite_image": f"urban/{city}/crop_sate/{d['sat_filename']}",
            "ground_image_point": {"x": g["mono_point"][0], "y": g["mono_point"][1]},
            "ground_image_bbox": g["mono_bbox"],
            "ground_segmentation": g["mono_segmentation"],
            "drone_image_point": {"x": d["mono_point"][0], "y": d["mono_point"][1]},
            "drone_image_bbox": d["mono_bbox"],
            "drone_segmentation": d["mono_segmentation"],
            "satellite_image_bbox": d["sate_bbox"],
            "satellite_segmentation": d["sate_segmentation"],
        })
    return out


def _dump(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, separators=(", ", ": ")) + "\n")


def _default_workers(settings: SynthCitySettings) -> int:
    return settings.workers if settings.workers > 0 else max(1, min(2, os.cpu_count() or 1))


def generate(root: str | os.PathLike, settings: SynthCitySettings | Mapping[str, Any] | None = None,
             progress: bool = True) -> Path:
    """Write a SynthCity dataset into ``root`` (which must be empty or a previous SynthCity output)."""
    settings = SynthCitySettings.from_any(settings)
    settings.validate()
    root = Path(root)
    _clear_previous(root)
    root.mkdir(parents=True, exist_ok=True)
    manifest = {"generator": GENERATOR_VERSION, "fingerprint": settings.fingerprint(),
                "settings": settings.recorded_dict(),  # bytes: no worker count, no default-valued later extras
                "complete": False}
    _dump(root / MANIFEST, manifest)
    units = [(settings.to_dict(), str(root), i, setup)
             for i in range(settings.cities + settings.unseen_cities) for setup in SETUPS]
    workers = min(_default_workers(settings), len(units))
    t0 = time.perf_counter()
    results = []
    with _progress(progress, len(units)) as advance:
        if workers <= 1:
            for u in units:
                results.append(_unit(u))
                advance(results[-1])
        else:
            ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
            with ctx.Pool(workers) as pool:
                for res in pool.imap(_unit, units, chunksize=1):
                    results.append(res)
                    advance(res)
    by_split: dict[str, list[tuple[dict, dict]]] = {k: [] for k in SPLIT_FILES}
    for res in results:
        for split, rec, extra in res["records"]:
            by_split[split].append((rec, extra))
    for split, fname in SPLIT_FILES.items():
        _dump(root / "json" / fname, [r for r, _ in by_split[split]])
        _dump(root / "meta" / fname, [e for _, e in by_split[split]])
    if settings.geotiff:
        from gageo.synthcity.geotiff import write_geo_records

        write_geo_records(root, settings)
    n_triplets = {}
    if settings.triplets:
        for name, split in (("seen", "test"), ("unseen", "unseen_test")):
            trip = _triplets(by_split[split])
            n_triplets[name] = len(trip)
            _dump(root / "triplets" / f"{name}_triplets.json", trip)
    manifest["stats"] = dataset_stats(by_split, results, n_triplets)
    manifest["complete"] = True
    _dump(root / MANIFEST, manifest)
    if progress:
        _print_summary(manifest["stats"], time.perf_counter() - t0)
    return root


def dataset_stats(by_split, results, n_triplets) -> dict:
    stats: dict[str, Any] = {"pairs": {}, "size_category": {}, "shape_category": {}, "cities": {}}
    for split, items in by_split.items():
        for setup in SETUPS:
            recs = [r for r, _ in items if r["task_type"] == setup]
            stats["pairs"][f"{split}/{setup}"] = len(recs)
            for key in ("size_category", "shape_category"):
                for r in recs:
                    k = f"{split}/{setup}/{r[key]}"
                    stats[key][k] = stats[key].get(k, 0) + 1
    for res in results:
        c = stats["cities"].setdefault(res["city"], {"style": res["style"], "buildings": res["buildings"],
                                                      "trees": res["trees"], "views": {}, "pairs": {}})
        c["views"][res["setup"]] = res["views"]
        c["pairs"][res["setup"]] = len(res["records"])
    stats["triplets"] = n_triplets
    stats["total_pairs"] = sum(len(v) for v in by_split.values())
    return stats


def _print_summary(stats: dict, seconds: float) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"SynthCity: {stats['total_pairs']} pairs in {seconds:.1f} s")
    table.add_column("split")
    for setup in SETUPS:
        table.add_column(setup, justify="right")
    for split in SPLIT_FILES:
        table.add_row(split, *(str(stats["pairs"][f"{split}/{s}"]) for s in SETUPS))
    Console(stderr=True).print(table)


@contextmanager
def _progress(enabled: bool, total: int):
    if not enabled:
        yield lambda res: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("[bold]SynthCity[/] {task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), transient=False) as bar:
        task = bar.add_task("cities x setups", total=total)

        def advance(res: dict) -> None:
            bar.update(task, advance=1, description=f"{res['city']} {res['setup']}: {len(res['records'])} pairs")

        yield advance


def _clear_previous(root: Path) -> None:
    """Remove a previous SynthCity output in ``root``; refuse to touch a folder that is not one."""
    if not root.exists():
        return
    entries = [p for p in root.iterdir() if p.name != ".synthcity.lock"]
    if not entries:
        return
    if not (root / MANIFEST).is_file():
        raise FileExistsError(f"{root} is not empty and holds no {MANIFEST}: refusing to overwrite it with "
                              f"SynthCity (choose an empty folder)")
    for name in ("json", "urban", "meta", "triplets", "geo", MANIFEST):
        p = root / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def read_manifest(root: str | os.PathLike) -> dict | None:
    path = Path(root) / MANIFEST
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return None


def is_complete(root: str | os.PathLike, settings: SynthCitySettings) -> bool:
    manifest = read_manifest(root)
    return bool(manifest and manifest.get("complete") and manifest.get("fingerprint") == settings.fingerprint()
                and all((Path(root) / "json" / f).is_file() for f in SPLIT_FILES.values()))


@contextmanager
def _lock(root: Path):
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".synthcity.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)   # one generator per folder (e.g. several DDP ranks)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def ensure_dataset(root: str | os.PathLike, settings: SynthCitySettings | Mapping[str, Any] | None = None,
                   progress: bool = True) -> Path:
    """Return ``root`` holding the SynthCity dataset for ``settings``, generating it only when needed.

    An existing output whose manifest is complete and whose fingerprint matches is reused as is (a quick
    check of one JSON file); a previous SynthCity output with other settings is replaced.
    """
    settings = SynthCitySettings.from_any(settings)
    root = Path(root)
    if is_complete(root, settings):
        return root
    with _lock(root):
        if not is_complete(root, settings):   # another process may have finished it meanwhile
            generate(root, settings, progress=progress)
    return root
