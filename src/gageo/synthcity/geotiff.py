"""Georeferenced outputs of SynthCity: each city's whole orthophoto as a GeoTIFF, its building footprints as
GeoJSON, and per-record target footprints and cameras in map coordinates, for area search (issue 22).

A city's world frame (x east, y north, metres; ``gageo.synthcity.camera``) is placed in a projected CRS by a
pure translation: ``map = world + city_offset(index)``, in UTM zone 32N (EPSG:32632) with one city per
kilometre along the easting, so the orthophoto's pixel size is the satellite GSD in true metres and north
is up (the raster's rows run south). Files, all under ``<root>/geo/`` (nothing else is touched, so every
file of the CMA-Loc layout keeps its bytes)::

    <city>.tif                 the city's satellite render (RGB uint8, DEFLATE, tiled), CRS + transform
    <city>_buildings.geojson   every building footprint (WGS84 geometry as RFC 7946 asks; the map-CRS
                               ring, id, shape and height under ``properties``)
    <split>.json               per record of json/<split>.json, same order: city, orthophoto, target
                               building id, footprint and camera position in map coordinates, heading
    geo.json                   the CRS, each city's offset, pixel size and raster size

Written during generation with ``geotiff=true`` (a setting left out of the fingerprint at its default
``false``), or afterwards into any existing SynthCity folder by ``ensure_orthophotos`` (``python -m
gageo.synthcity geotiff out=DIR``): a city and its satellite render are rebuilt from the manifest's
settings and the city's own seed (the same bytes as during generation, about half a second per city at the
laptop sizes), and the records come from ``meta/<split>.json``. Needs the ``geo`` extra (rasterio).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from gageo.extras import require
from gageo.synthcity.context import city_context, city_names
from gageo.synthcity.manifest import MANIFEST, SPLIT_FILES, read_manifest, write_json
from gageo.synthcity.owned_files import adopt_new_files, present_files
from gageo.synthcity.settings import SynthCitySettings

GEO_DIR = "geo"
GEO_CRS = "EPSG:32632"            # WGS 84 / UTM zone 32N (metres)
_BASE_EASTING = 400_000.0         # the first city's west edge
_BASE_NORTHING = 5_300_000.0      # every city's south edge (about 47.8 deg N)
_CITY_SPACING_M = 1_000.0         # cities side by side along the easting, never overlapping (size <= 1 km)
_SPLITS = ("train", "val", "test", "unseen_test")


def _rasterio():
    require("geo", "SynthCity GeoTIFF output (data.synthcity.geotiff=true)")
    import rasterio  # the optional geo extra (checked above)

    return rasterio


def city_offset(index: int) -> tuple[float, float]:
    """(easting, northing) added to world (x, y) of city ``index`` to give its map coordinates."""
    return (_BASE_EASTING + _CITY_SPACING_M * index, _BASE_NORTHING)


def world_to_map(xy: Any, index: int) -> np.ndarray:
    """World metres [..., 2] of city ``index`` -> map coordinates in ``GEO_CRS``."""
    return np.asarray(xy, dtype=np.float64) + np.asarray(city_offset(index))


def orthophoto_transform(index: int, origin: tuple[float, float], gsd: float):
    """The affine pixel -> map transform of a city raster whose top-left corner is world ``origin``."""
    from affine import Affine

    e0, n0 = city_offset(index)
    return Affine(gsd, 0.0, e0 + origin[0], 0.0, -gsd, n0 + origin[1])


def geo_dir(root: str | os.PathLike) -> Path:
    return Path(root) / GEO_DIR


def _ring_feature(ring_map: np.ndarray, properties: dict[str, Any]) -> dict[str, Any]:
    from rasterio.warp import transform_geom

    ring = [[float(x), float(y)] for x, y in ring_map] + [[float(ring_map[0][0]), float(ring_map[0][1])]]
    native = {"type": "Polygon", "coordinates": [ring]}
    return {"type": "Feature", "geometry": transform_geom(GEO_CRS, "EPSG:4326", native),
            "properties": {**properties, "map_crs": GEO_CRS, "map_geometry": native}}


def write_city_geodata(root: str | os.PathLike, settings: Any, index: int, ctx: Any) -> Path:
    """Write ``<city>.tif`` and ``<city>_buildings.geojson`` of city ``index`` from its ``CityContext``."""
    rasterio = _rasterio()
    out = geo_dir(root)
    out.mkdir(parents=True, exist_ok=True)
    name = ctx.city.name
    rgb = np.ascontiguousarray(ctx.sat.rgb)
    cam = ctx.sat_cam
    transform = orthophoto_transform(index, cam.origin, cam.gsd)
    path = out / f"{name}.tif"
    profile = dict(driver="GTiff", width=rgb.shape[1], height=rgb.shape[0], count=3, dtype="uint8", crs=GEO_CRS,
                   transform=transform, compress="deflate", tiled=True, blockxsize=256, blockysize=256,
                   photometric="RGB")
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(np.moveaxis(rgb, -1, 0))
        dst.update_tags(city=name, style=ctx.city.style.name, source="SynthCity satellite render")
    features = [
        _ring_feature(world_to_map(b.outline, index),
                      {"building_id": int(b.id), "shape": b.shape, "height_m": round(float(b.height), 6),
                       "city": name, "in_satellite": int(b.id) in ctx.sat_boxes})
        for b in ctx.city.buildings
    ]
    collection = {"type": "FeatureCollection", "name": f"{name} building footprints", "map_crs": GEO_CRS,
                  "features": features}
    (out / f"{name}_buildings.geojson").write_text(json.dumps(collection) + "\n")
    return path


def geo_records(meta: Iterable[Mapping[str, Any]], records: Iterable[Mapping[str, Any]],
                city_index: Mapping[str, int]) -> list[dict[str, Any]]:
    """Per record: target footprint, camera and heading in map coordinates (from the ``meta`` entry)."""
    out = []
    for rec, extra in zip(records, meta, strict=True):
        index = city_index[rec["city"]]
        centre = extra["query_camera"]["center_world"]
        out.append({
            "city": rec["city"],
            "orthophoto": f"{GEO_DIR}/{rec['city']}.tif",
            "building_id": int(extra["building_id"]),
            "footprint_map": np.round(world_to_map(extra["footprint_world"], index), 6).tolist(),
            "camera_map": np.round(world_to_map(centre[:2], index), 6).tolist(),
            "camera_height_m": float(centre[2]),
            "heading_deg": float(extra["heading_deg"]),  # clockwise from grid north (= the map's +y)
            "task_type": rec["task_type"],
        })
    return out


def _city_indices(settings: Any) -> dict[str, int]:

    return {name: i for i, (name, _, _) in enumerate(city_names(settings))}


def write_geo_records(root: str | os.PathLike, settings: Any) -> None:
    """``geo/<split>.json`` for every split and ``geo/geo.json``, from ``json/`` and ``meta/`` of ``root``."""

    root = Path(root)
    out = geo_dir(root)
    out.mkdir(parents=True, exist_ok=True)
    indices = _city_indices(settings)
    for fname in SPLIT_FILES.values():
        records = json.loads((root / "json" / fname).read_text())
        meta = json.loads((root / "meta" / fname).read_text())
        if len(records) != len(meta):
            raise ValueError(f"{root / 'meta' / fname}: {len(meta)} entries for {len(records)} records in json/")
        (out / fname).write_text(json.dumps(geo_records(meta, records, indices)) + "\n")
    gsd = settings.gsd
    sides = {seen: int(round(settings.city_side_m(seen) / gsd)) for seen in (True, False)}
    cities = {name: {"index": i, "offset_map": list(city_offset(i)), "seen": seen, "orthophoto": f"{name}.tif",
                     "pixel_size_m": gsd, "size_px": [sides[seen], sides[seen]]}
              for i, (name, _, seen) in enumerate(city_names(settings))}
    (out / "geo.json").write_text(json.dumps({"crs": GEO_CRS, "cities": cities}, indent=1) + "\n")


def orthophoto_paths(root: str | os.PathLike, settings: Any) -> list[Path]:

    return [geo_dir(root) / f"{name}.tif" for name, _, _ in city_names(settings)]


def ensure_orthophotos(root: str | os.PathLike, cities: Iterable[str] | None = None) -> Path:
    """Write the ``geo/`` outputs into an existing SynthCity folder (only what is missing); return ``geo/``.

    ``cities`` limits the rebuilt orthophotos to those names (e.g. the unseen ones); the records are always
    written for every split. A folder without a complete SynthCity manifest is refused with its name.
    """

    root = Path(root)
    manifest = read_manifest(root)
    if not manifest or not manifest.get("complete"):
        raise FileNotFoundError(f"{root}: no complete SynthCity manifest (synthcity.json); generate it first")
    settings = SynthCitySettings.from_any(manifest["settings"])
    if settings.fingerprint() != manifest.get("fingerprint"):
        raise ValueError(f"{root}/synthcity.json: its settings give fingerprint {settings.fingerprint()}, not the "
                         f"recorded {manifest.get('fingerprint')} (another generator version?); regenerate it")
    before = present_files(root)
    wanted = set(cities) if cities is not None else None
    names = [n for n, _, _ in city_names(settings)]
    if wanted is not None and wanted - set(names):
        raise ValueError(f"{root}: no SynthCity cit(ies) {sorted(wanted - set(names))}; it has {names}")
    for index, name in enumerate(names):
        if (wanted is None or name in wanted) and not (geo_dir(root) / f"{name}.tif").is_file():
            write_city_geodata(root, settings, index, city_context(settings, index))
    if not all((geo_dir(root) / f).is_file() for f in ("geo.json", "unseen_test.json")):
        write_geo_records(root, settings)
    # listed as the generator's own, so that a regeneration may remove them (and only them)
    adopt_new_files(root, before, manifest, lambda m: write_json(root / MANIFEST, m))
    return geo_dir(root)


__all__ = ["GEO_CRS", "GEO_DIR", "city_offset", "ensure_orthophotos", "geo_records", "orthophoto_paths",
           "orthophoto_transform", "world_to_map", "write_city_geodata", "write_geo_records"]
