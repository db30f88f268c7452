"""Procedural cities: street layout, ground raster, buildings (extruded footprints) and trees, as meshes.

A city is drawn from a *style* (density, height distribution, palette, street spacing / width /
orientation, regular or irregular street grid, footprint shapes and rotations, tree density) and a
seeded random generator; the same (style, seed) always gives the same city. Streets are two families of
straight lines (perpendicular for grid styles, with per-line angle jitter for irregular ones); the ground
raster paints roads (with dashed centre lines), sidewalks and open ground at the satellite GSD, in the
satellite's north-up pixel frame. Buildings are rectangles, L and U footprints placed by rejection
sampling on an occupancy raster (never on streets, never touching each other); their facade, roof and
window colours are drawn per building from the city palette with the roof colour tied to the facade
colour, so a building is recognisable across views while neighbours can still look alike. Trees stand on
open ground and sidewalks, never over a roof, so a building's satellite mask is its whole footprint.
Buildings and trees cast shadows (from the city's sun) into the ground raster, which every view shares.

Dataset versions 2 and 3 add cues that tell a building's sides apart in both views (``gageo.synthcity.buildings``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from gageo.synthcity.buildings import (
    DOORSTEP_RGB,
    SHADOW_FACTOR,
    Building,
    Tree,
    building_mesh,
    draw_cues,
    rgb_from_hsv,
    tree_mesh,
)
from gageo.synthcity.render import GroundMap, Lighting, Mesh

TREE_ID_BASE = 50_000      # instance ids of trees start here (buildings are 1..N); fits uint16 id images
_OCC_RES = 0.5             # metres per pixel of the placement raster
_PARK_RGB = np.array([0.3, 0.5, 0.25], np.float32)


@dataclass(frozen=True)
class CityStyle:
    name: str
    block_m: tuple[float, float]          # street spacing range
    road_m: float                         # road width
    sidewalk_m: float
    irregular_deg: float                  # per-line angle jitter (0 = perfect grid)
    building_m: tuple[float, float]       # footprint side range
    height_m: tuple[float, float]         # height range (log-uniform)
    shapes: tuple[float, float, float]    # probabilities of rect / L / U
    rotation_jitter_deg: float            # building rotation relative to the street grid
    fill: float                           # fraction of the placement attempts kept (density)
    hues: tuple[float, ...]               # facade hue centres (0..1)
    saturation: tuple[float, float]
    value: tuple[float, float]
    roof_tint: tuple[float, float, float]  # RGB mixed into roof colours
    ground_rgb: tuple[float, float, float]  # open ground
    tree_density: float                   # trees per 1000 m^2 of open ground
    park_fraction: float


STYLES: dict[str, CityStyle] = {
    "downtown": CityStyle("downtown", (50, 66), 12.0, 3.0, 0.0, (13, 30), (14, 45), (0.5, 0.3, 0.2), 0.0, 0.95,
                          (0.58, 0.08, 0.12, 0.62, 0.0, 0.33), (0.15, 0.55), (0.45, 0.9), (0.5, 0.5, 0.55),
                          (0.45, 0.47, 0.42), 0.25, 0.08),
    "oldtown": CityStyle("oldtown", (40, 58), 8.0, 2.5, 8.0, (11, 24), (9, 24), (0.4, 0.35, 0.25), 10.0, 0.95,
                         (0.05, 0.1, 0.13, 0.0, 0.55, 0.3), (0.3, 0.7), (0.55, 0.95), (0.6, 0.3, 0.2),
                         (0.52, 0.5, 0.4), 0.35, 0.1),
    "suburb": CityStyle("suburb", (48, 62), 9.0, 2.0, 4.0, (10, 17), (6, 13), (0.55, 0.35, 0.1), 20.0, 0.8,
                        (0.15, 0.55, 0.95, 0.35, 0.75, 0.08), (0.25, 0.6), (0.6, 0.98), (0.35, 0.35, 0.4),
                        (0.38, 0.55, 0.3), 0.9, 0.12),
    "industrial": CityStyle("industrial", (58, 76), 12.0, 2.0, 0.0, (16, 32), (7, 18), (0.7, 0.25, 0.05), 0.0, 0.9,
                            (0.6, 0.0, 0.1, 0.45, 0.8), (0.05, 0.45), (0.5, 0.92), (0.75, 0.75, 0.78),
                            (0.5, 0.48, 0.44), 0.15, 0.05),
    "harbour": CityStyle("harbour", (44, 60), 10.0, 2.5, 12.0, (12, 26), (8, 35), (0.45, 0.35, 0.2), 25.0, 0.92,
                         (0.0, 0.58, 0.15, 0.45, 0.9, 0.7), (0.35, 0.8), (0.55, 0.95), (0.3, 0.3, 0.35),
                         (0.5, 0.52, 0.46), 0.4, 0.08),
}
STYLE_ORDER = ("downtown", "oldtown", "suburb", "industrial", "harbour")


@dataclass
class City:
    name: str
    style: CityStyle
    size_m: float
    gsd: float
    street_angle_deg: float
    lines: list[tuple[np.ndarray, float, float]]   # (unit normal, offset, road width) per street line
    ground: GroundMap
    buildings: list[Building]
    trees: list[Tree]
    light: Lighting
    mesh: Mesh = field(repr=False)
    building_index: dict[int, Building] = field(default_factory=dict, repr=False)

    def road_distance(self, xy: np.ndarray) -> np.ndarray:
        """Distance (m) from points [...,2] to the nearest street centre line."""
        d = np.full(xy.shape[:-1], np.inf)
        for normal, offset, _ in self.lines:
            d = np.minimum(d, np.abs(xy @ normal - offset))
        return d

    def height_at(self, xy: np.ndarray) -> float:
        """Height of the building covering the point (0 on open ground)."""
        from matplotlib.path import Path as MplPath

        for b in self.buildings:
            if np.linalg.norm(b.centroid - xy) <= b.radius and MplPath(b.outline).contains_point(xy):
                return b.height
        return 0.0


def _contrast_roof(roof: np.ndarray, grounds: tuple[np.ndarray, ...], min_diff: float = 0.15) -> np.ndarray:
    """Darken (or lighten) a roof whose colour would vanish into the open ground around it."""
    if min(float(np.abs(roof - g).max()) for g in grounds) >= min_diff:
        return roof
    return np.clip(roof * 0.55 if roof.mean() > 0.35 else roof + 0.3, 0.0, 1.0).astype(np.float32)


def _line_coord(xs: np.ndarray, ys: np.ndarray, normal: np.ndarray, offset: float, signed: bool = False):
    """|p . normal - offset| on the raster grid (rows = ys, cols = xs), by broadcasting (float32)."""
    d = (np.float32(normal[1]) * ys - np.float32(offset))[:, None] + np.float32(normal[0]) * xs[None, :]
    return d if signed else np.abs(d)


def _footprint(shape: str, w: float, d: float, rng: np.random.Generator) -> tuple[np.ndarray, list[np.ndarray]]:
    """Local outline (ccw, centred on the bounding box) and rectangle pieces of a footprint."""
    def rect(x0, y0, x1, y1):
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)

    if shape == "L":
        a, b = w * rng.uniform(0.35, 0.6), d * rng.uniform(0.35, 0.6)
        outline = np.array([[0, 0], [w, 0], [w, d - b], [w - a, d - b], [w - a, d], [0, d]], float)
        rects = [rect(0, 0, w, d - b), rect(0, d - b, w - a, d)]
    elif shape == "U":
        a, b = w * rng.uniform(0.3, 0.45), d * rng.uniform(0.35, 0.6)
        c = (w - a) / 2
        outline = np.array([[0, 0], [w, 0], [w, d], [w - c, d], [w - c, d - b], [c, d - b], [c, d], [0, d]], float)
        rects = [rect(0, 0, w, d - b), rect(0, d - b, c, d), rect(w - c, d - b, w, d)]
    else:
        outline = rect(0, 0, w, d)
        rects = [rect(0, 0, w, d)]
    centre = np.array([w / 2, d / 2])
    return outline - centre, [r - centre for r in rects]


def _fill_poly(img: np.ndarray, poly_m: np.ndarray, value: int, origin_top: float, res: float) -> None:
    pts = np.stack([poly_m[:, 0] / res, (origin_top - poly_m[:, 1]) / res], -1)
    cv2.fillPoly(img, [np.round(pts * 16).astype(np.int32)], value, lineType=cv2.LINE_8, shift=4)


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cells: int) -> np.ndarray:
    coarse = rng.standard_normal((cells, cells)).astype(np.float32)
    return cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def build_city(name: str, style: CityStyle, seed_seq: np.random.SeedSequence, size_m: float, gsd: float,
               cue_seed: np.random.SeedSequence | None = None, cue_version: int = 2) -> City:
    """Generate one city (layout, ground raster, buildings, trees, mesh) deterministically.

    ``cue_seed`` given (dataset versions 2 and 3, ``cue_version``): every building also gets its
    ``BuildingCues``, drawn from a generator of that seed alone, so that everything drawn without cues stays
    the same."""
    rng = np.random.default_rng(seed_seq)
    angle = float(rng.uniform(0.0, 90.0))
    centre = np.array([size_m / 2, size_m / 2])

    # ---- streets: two families of lines
    lines: list[tuple[np.ndarray, float, float]] = []
    reach = size_m * 0.75
    for family in (0, 1):
        base = math.radians(angle + 90.0 * family)
        pos = -reach + rng.uniform(0, style.block_m[1])
        while pos < reach:
            a = base + math.radians(rng.uniform(-style.irregular_deg, style.irregular_deg))
            normal = np.array([math.cos(a), math.sin(a)])
            width = style.road_m * (1.0 if rng.random() < 0.7 else rng.uniform(0.7, 1.2))
            lines.append((normal, float(normal @ centre + pos), float(width)))
            pos += rng.uniform(*style.block_m) + width

    # ---- ground raster at the satellite GSD (north up; row 0 = y top)
    n_px = int(round(size_m / gsd))
    res = size_m / n_px
    idx = (np.arange(n_px) + 0.5) * res
    xs, ys = idx.astype(np.float32), (size_m - idx).astype(np.float32)   # pixel-centre x (cols), y (rows)
    road = np.zeros((n_px, n_px), bool)
    walk = np.zeros((n_px, n_px), bool)
    mark = np.zeros((n_px, n_px), bool)
    for normal, offset, width in lines:
        dist = _line_coord(xs, ys, normal, offset)
        road |= dist < width / 2
        walk |= dist < width / 2 + style.sidewalk_m
        rows, cols = np.nonzero(dist < max(0.2, res * 0.6))   # dashed centre line: only near the line
        along = xs[cols] * np.float32(-normal[1]) + ys[rows] * np.float32(normal[0])
        dash = np.mod(along, 6.0) < 3.0
        mark[rows[dash], cols[dash]] = True
    walk &= ~road
    noise = _smooth_noise(rng, (n_px, n_px), 24) * 0.05 + _smooth_noise(rng, (n_px, n_px), 90) * 0.03
    ground_rgb = np.empty((n_px, n_px, 3), np.float32)
    ground_rgb[:] = np.asarray(style.ground_rgb, np.float32)
    # parks: some blocks turn green
    park_noise = _smooth_noise(rng, (n_px, n_px), 6)
    park = park_noise > np.quantile(park_noise, 1.0 - style.park_fraction)
    ground_rgb[park & ~walk & ~road] = _PARK_RGB
    ground_rgb[walk] = np.array([0.68, 0.67, 0.64], np.float32)
    ground_rgb[road] = np.array([0.27, 0.27, 0.29], np.float32)
    ground_rgb[road & mark] = np.array([0.85, 0.85, 0.8], np.float32)
    ground_rgb = np.clip(ground_rgb * (1.0 + noise[..., None]), 0, 1)

    # ---- buildings: rejection sampling on an occupancy raster (streets and neighbours are obstacles)
    occ_n = int(math.ceil(size_m / _OCC_RES))
    occ_idx = (np.arange(occ_n) + 0.5) * _OCC_RES
    oxs, oys = occ_idx.astype(np.float32), (size_m - occ_idx).astype(np.float32)
    blocked = np.zeros((occ_n, occ_n), np.uint8)
    for normal, offset, width in lines:
        blocked |= (_line_coord(oxs, oys, normal, offset) < width / 2 + style.sidewalk_m + 1.0).astype(np.uint8)
    margin = 6.0
    border = int(margin / _OCC_RES)
    blocked[:border] = 1
    blocked[-border:] = 1
    blocked[:, :border] = 1
    blocked[:, -border:] = 1
    buildings: list[Building] = []
    block_area = size_m * size_m
    attempts = int(block_area / (style.building_m[0] * style.building_m[1]) * 8) + 200
    gap = 2.0
    for _ in range(attempts):
        shape = rng.choice(["rect", "L", "U"], p=np.asarray(style.shapes) / sum(style.shapes))
        w, d = rng.uniform(*style.building_m, size=2)
        if shape != "rect":
            w, d = max(w, style.building_m[0] * 1.3), max(d, style.building_m[0] * 1.3)
        rot = angle + 90.0 * rng.integers(0, 4) + rng.uniform(-style.rotation_jitter_deg, style.rotation_jitter_deg)
        c, s = math.cos(math.radians(rot)), math.sin(math.radians(rot))
        rmat = np.array([[c, -s], [s, c]])
        pos = rng.uniform(margin, size_m - margin, size=2)
        col, row = int(pos[0] / _OCC_RES), int((size_m - pos[1]) / _OCC_RES)
        if blocked[min(row, occ_n - 1), min(col, occ_n - 1)]:
            continue
        placed = None
        for scale in (1.0, 0.82, 0.68):   # shrink until it fits the free space around the position
            sw, sd = w * scale, d * scale
            if min(sw, sd) < style.building_m[0] * 0.75:
                break
            outline, rects = _footprint(str(shape), float(sw), float(sd), rng)
            grown = outline * ((max(sw, sd) + 2 * gap) / max(sw, sd))
            k = int(math.ceil((max(sw, sd) * 0.75 + gap) / _OCC_RES)) + 2
            r0, c0 = max(row - k, 0), max(col - k, 0)
            window = blocked[r0:row + k + 1, c0:col + k + 1]
            test = np.zeros_like(window)
            local = grown @ rmat.T + pos - np.array([c0 * _OCC_RES, -r0 * _OCC_RES])
            _fill_poly(test, local, 1, size_m, _OCC_RES)
            if not (test & window).any():
                placed = (outline, rects)
                break
        if placed is None or rng.random() > style.fill:
            continue
        outline, rects = placed
        outline_w = outline @ rmat.T + pos
        _fill_poly(blocked, outline_w, 1, size_m, _OCC_RES)
        bid = len(buildings) + 1
        hue = float(rng.choice(style.hues)) + rng.normal(0, 0.025)
        sat = rng.uniform(*style.saturation)
        val = rng.uniform(*style.value)
        facade = rgb_from_hsv(hue, sat, val)
        # roof colour tied to the facade colour: same hue family, darker, mixed with the style's roof tint
        mix = rng.uniform(0.2, 0.45)
        roof = np.clip((facade * (1 - mix) + np.asarray(style.roof_tint, np.float32) * mix) * rng.uniform(0.8, 0.95)
                       + rng.normal(0, 0.02, 3), 0.05, 1).astype(np.float32)
        roof = _contrast_roof(roof, (np.asarray(style.ground_rgb, np.float32), _PARK_RGB))
        window = np.clip(facade * 0.25 + np.array([0.1, 0.14, 0.2]) * rng.uniform(0.6, 1.2), 0, 1).astype(np.float32)
        heights = np.exp(rng.uniform(math.log(style.height_m[0]), math.log(style.height_m[1])))
        buildings.append(Building(bid, outline_w, [r @ rmat.T + pos for r in rects], float(heights),
                                  facade, roof, window, int(rng.integers(1, 5)), str(shape)))

    # ---- trees: open ground and sidewalks, crowns never over a roof
    roofs = np.zeros_like(blocked)
    for b in buildings:
        _fill_poly(roofs, b.outline, 1, size_m, _OCC_RES)
    keep_off = cv2.dilate(roofs, np.ones((13, 13), np.uint8))   # 3 m clearance around roofs
    line_n = np.array([n for n, _, _ in lines])
    line_o = np.array([o for _, o, _ in lines])
    line_half = np.array([w / 2 for _, _, w in lines])
    open_frac = 1.0 - float(keep_off.mean())
    n_trees = int(style.tree_density * open_frac * block_area / 1000.0)
    trees: list[Tree] = []
    for _ in range(n_trees * 10):
        if len(trees) >= n_trees:
            break
        xy = rng.uniform(margin, size_m - margin, size=2)
        r = rng.uniform(2.0, 3.8)
        col, row = int(xy[0] / _OCC_RES), int((size_m - xy[1]) / _OCC_RES)
        k = int(math.ceil(r / _OCC_RES)) + 1
        win = keep_off[max(row - k, 0):row + k + 1, max(col - k, 0):col + k + 1]
        # crowns stay clear of the carriageway (street cameras never stand inside a crown)
        if win.any() or (np.abs(line_n @ xy - line_o) - line_half < 0.9 * r).any():
            continue
        green = rgb_from_hsv(rng.uniform(0.22, 0.33), rng.uniform(0.45, 0.7), rng.uniform(0.3, 0.55))
        trees.append(Tree(TREE_ID_BASE + len(trees), xy, float(r), float(r * rng.uniform(1.8, 3.0)), green))
        keep_off[max(row - k, 0):row + k + 1, max(col - k, 0):col + k + 1] = 1

    sun_az = math.radians(rng.uniform(0, 360))
    sun_el = math.radians(rng.uniform(50, 70))
    light = Lighting(np.array([math.cos(sun_el) * math.cos(sun_az), math.cos(sun_el) * math.sin(sun_az),
                               math.sin(sun_el)]))
    # ---- cast shadows on the ground raster (seen alike from the satellite, the drone and the street)
    shadow = np.zeros(ground_rgb.shape[:2], np.uint8)
    reach_xy = -np.array([math.cos(sun_az), math.sin(sun_az)]) / math.tan(sun_el)   # metres per metre of height
    if cue_seed is not None:
        cue_rng = np.random.default_rng(cue_seed)
        doorsteps = np.zeros(ground_rgb.shape[:2], np.uint8)
        for b in buildings:
            b.cues = draw_cues(b, cue_rng, reach_xy, cue_version)
            _fill_poly(doorsteps, b.cues.doorstep, 1, size_m, res)
        # on the ground: painted before the shadows, which darken the doorsteps like the rest of the ground
        ground_rgb[doorsteps > 0] = DOORSTEP_RGB
    for b in buildings:
        for piece in b.rects:
            hull = cv2.convexHull(np.concatenate([piece, piece + reach_xy * b.height]).astype(np.float32))
            _fill_poly(shadow, hull[:, 0, :].astype(np.float64), 1, size_m, res)
        if b.cues is not None:   # the roof structure's shadow where it reaches past the building's
            top = b.height + b.cues.roof_box_height
            hull = cv2.convexHull(np.concatenate([b.cues.roof_box, b.cues.roof_box + reach_xy * top]).astype(np.float32))
            _fill_poly(shadow, hull[:, 0, :].astype(np.float64), 1, size_m, res)
    for t in trees:
        ang = np.linspace(0, 2 * math.pi, 12, endpoint=False)
        crown = t.xy + t.crown_r * np.column_stack([np.cos(ang), np.sin(ang)]) + reach_xy * t.height * 0.6
        _fill_poly(shadow, crown, 1, size_m, res)
    ground_rgb[shadow > 0] *= SHADOW_FACTOR
    ground = GroundMap(ground_rgb, (0.0, size_m), res, np.asarray(style.ground_rgb, np.float32))
    mesh = Mesh.concat([building_mesh(b) for b in buildings] + [tree_mesh(t) for t in trees])
    city = City(name, style, size_m, res, angle, lines, ground, buildings, trees, light, mesh)
    city.building_index = {b.id: b for b in buildings}
    return city
