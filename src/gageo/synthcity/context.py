"""A SynthCity city ready for sampling: the seeded city, its satellite render and its spatial split.

``city_names`` fixes the name, style and seen / unseen role of every city of a settings object;
``city_context`` builds city ``index`` (``gageo.synthcity.city``), renders its nadir satellite image
(``gageo.synthcity.render``), measures each building's box and visible share in it, and draws the spatial
split: the city is cut into 80 m cells and a seeded share of the cells is val / test (``split_of``). It
is cached per process, one city at a time. ``raw_tiles`` / ``tile_name`` give the grid and file names of
the raw satellite tiles. Everything here is seeded from (seed, city index) only; the generation units
(``gageo.synthcity.units``) and the optional exports (``cvogl_export``, ``geotiff``) read cities from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gageo.synthcity.camera import OrthoSatellite
from gageo.synthcity.city import STYLE_ORDER, STYLES, TREE_ID_BASE, City, build_city
from gageo.synthcity.render import ViewResult, render_satellite
from gageo.synthcity.settings import SynthCitySettings

_CELL_M = 80.0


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
    n_px = int(round(settings.city_side_m(seen) / gsd))
    size_m = n_px * gsd
    # the cues of versions 2 and 3 come from a stream of their own (key 5: the others use 0..3), the rest is
    # version 1's
    cue_seed = np.random.SeedSequence([settings.seed, index, 5]) if settings.version >= 2 else None
    city = build_city(name, STYLES[style], np.random.SeedSequence([settings.seed, index, 0]), size_m, gsd, cue_seed,
                      cue_version=settings.version)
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
