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

Dataset version 2 adds to every building, from a generator of its own (so the layout, the cameras and the
sun stay those of version 1), cues that tell its sides apart in both views (``BuildingCues``): each of the
four sides of the footprint (in the building's own frame) gets its own hue on the façade and on a trim band
along the roof edge above it; a roof structure stands off the roof's centre, towards one corner, and casts
its shadow on the roof (and the ground) from the city's sun; one side has a door with a paved doorstep on
the ground in front of it. The satellite sees the trim colours, the roof structure, its shadow and the
doorstep; the queries see the façade colours, the trim from above, the roof structure and the door.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from gageo.synthcity.render import MATERIAL_FACADE, MATERIAL_FLAT, MATERIAL_TREE, GroundMap, Lighting, Mesh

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
class Building:
    id: int
    outline: np.ndarray          # [P,2] world xy, counter-clockwise
    rects: list[np.ndarray]      # non-overlapping convex pieces (each [4,2], ccw) covering the outline
    height: float
    facade_rgb: np.ndarray
    roof_rgb: np.ndarray
    window_rgb: np.ndarray
    window_style: int
    shape: str
    cues: BuildingCues | None = None   # dataset version 2 only

    @property
    def centroid(self) -> np.ndarray:
        areas = np.array([_poly_area(r) for r in self.rects])
        cents = np.array([r.mean(0) for r in self.rects])
        return (cents * areas[:, None]).sum(0) / areas.sum()

    @property
    def area(self) -> float:
        return float(sum(_poly_area(r) for r in self.rects))

    @property
    def radius(self) -> float:
        return float(np.linalg.norm(self.outline - self.centroid, axis=1).max())


@dataclass
class BuildingCues:
    """The symmetry-breaking cues of one building (dataset version 2), in world coordinates."""

    side_rgb: np.ndarray        # [4,3] façade / trim colour of side k (side k faces local +x turned by k*90 deg)
    edge_side: np.ndarray       # [P] side of each outline edge (edge i runs from outline[i] to outline[i+1])
    trim_m: float               # width of the roof trim band
    roof_box: np.ndarray        # [4,2] ccw footprint of the roof structure
    roof_box_height: float      # its height above the roof
    roof_box_rgb: np.ndarray
    roof_shadow: np.ndarray     # [K,2] convex polygon of its shadow on the roof (K = 0: none)
    door_edge: int              # outline edge that holds the door
    door_span: tuple[float, float]   # metres along that edge
    door_rgb: np.ndarray
    doorstep: np.ndarray        # [4,2] paved area in front of the door (painted into the ground raster)


@dataclass
class Tree:
    id: int
    xy: np.ndarray
    crown_r: float
    height: float
    rgb: np.ndarray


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


def _poly_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _contrast_roof(roof: np.ndarray, grounds: tuple[np.ndarray, ...], min_diff: float = 0.15) -> np.ndarray:
    """Darken (or lighten) a roof whose colour would vanish into the open ground around it."""
    if min(float(np.abs(roof - g).max()) for g in grounds) >= min_diff:
        return roof
    return np.clip(roof * 0.55 if roof.mean() > 0.35 else roof + 0.3, 0.0, 1.0).astype(np.float32)


def _line_coord(xs: np.ndarray, ys: np.ndarray, normal: np.ndarray, offset: float, signed: bool = False):
    """|p . normal - offset| on the raster grid (rows = ys, cols = xs), by broadcasting (float32)."""
    d = (np.float32(normal[1]) * ys - np.float32(offset))[:, None] + np.float32(normal[0]) * xs[None, :]
    return d if signed else np.abs(d)


def _rgb_from_hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, min(max(s, 0), 1), min(max(v, 0), 1)), np.float32)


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
               cue_seed: np.random.SeedSequence | None = None) -> City:
    """Generate one city (layout, ground raster, buildings, trees, mesh) deterministically.

    ``cue_seed`` given (dataset version 2): every building also gets its ``BuildingCues``, drawn from a
    generator of that seed alone, so that everything drawn without cues stays the same."""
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
        facade = _rgb_from_hsv(hue, sat, val)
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
        green = _rgb_from_hsv(rng.uniform(0.22, 0.33), rng.uniform(0.45, 0.7), rng.uniform(0.3, 0.55))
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
            b.cues = draw_cues(b, cue_rng, reach_xy)
            _fill_poly(doorsteps, b.cues.doorstep, 1, size_m, res)
        # on the ground: painted before the shadows, which darken the doorsteps like the rest of the ground
        ground_rgb[doorsteps > 0] = _DOORSTEP_RGB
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
    ground_rgb[shadow > 0] *= _SHADOW_FACTOR
    ground = GroundMap(ground_rgb, (0.0, size_m), res, np.asarray(style.ground_rgb, np.float32))
    mesh = Mesh.concat([building_mesh(b) for b in buildings] + [tree_mesh(t) for t in trees])
    city = City(name, style, size_m, res, angle, lines, ground, buildings, trees, light, mesh)
    city.building_index = {b.id: b for b in buildings}
    return city


_DOORSTEP_RGB = np.array([0.8, 0.74, 0.62], np.float32)   # light paving, apart from sidewalks and roads
_SHADOW_FACTOR = 0.72          # albedo factor of cast shadows (ground raster and roof)
_LIFT_M = 0.02                 # trim, roof shadow and door stand this far off their surface (depth order)


def _inward_normals(outline: np.ndarray) -> np.ndarray:
    """Unit normals [P,2] of the edges of a ccw outline, pointing into the polygon."""
    edge = np.roll(outline, -1, axis=0) - outline
    return np.column_stack([-edge[:, 1], edge[:, 0]]) / np.linalg.norm(edge, axis=1, keepdims=True)


def _clip_convex(poly: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: the convex polygon ``poly`` [N,2] cut to the ccw convex polygon ``clip`` [M,2]."""
    out = poly
    for a, b in zip(clip, np.roll(clip, -1, axis=0)):
        if len(out) == 0:
            break
        edge = b - a
        side = edge[0] * (out[:, 1] - a[1]) - edge[1] * (out[:, 0] - a[0])   # >= 0: inside (left of a->b)
        kept = []
        for i in range(len(out)):
            j = (i + 1) % len(out)
            if side[i] >= 0:
                kept.append(out[i])
            if (side[i] >= 0) != (side[j] >= 0):
                t = side[i] / (side[i] - side[j])
                kept.append(out[i] + t * (out[j] - out[i]))
        out = np.array(kept).reshape(-1, 2)
    return out


def draw_cues(b: Building, rng: np.random.Generator, reach_xy: np.ndarray) -> BuildingCues:
    """The symmetry-breaking cues of ``b`` (module docstring); ``reach_xy``: shadow offset per metre of height."""
    outline = b.outline
    edge = np.roll(outline, -1, axis=0) - outline
    length = np.linalg.norm(edge, axis=1)
    # side of each edge in the building's frame: edge 0 runs along local +x for every footprint shape
    turn = np.degrees(np.arctan2(edge[:, 1], edge[:, 0]) - math.atan2(edge[0, 1], edge[0, 0]))
    edge_side = np.round(turn / 90.0).astype(np.int64) % 4
    # four hues a quarter turn apart around the building's own, in a drawn order; saturated enough to tell apart
    h, sat, val = colorsys.rgb_to_hsv(*(float(c) for c in b.facade_rgb))
    order = rng.permutation(4)
    side_rgb = np.stack([_rgb_from_hsv(h + 0.25 * int(order[k]) + rng.normal(0, 0.02), max(sat, 0.45),
                                       min(max(val, 0.5), 0.9)) for k in range(4)])
    thinnest = min(float(min(np.linalg.norm(r[1] - r[0]), np.linalg.norm(r[3] - r[0]))) for r in b.rects)
    trim = min(max(1.2, 0.1 * thinnest), 0.3 * thinnest)
    # roof structure: a square box towards a drawn corner of the main piece, inside its trim
    main = b.rects[0]
    u, v = main[1] - main[0], main[3] - main[0]
    half = 0.12 * min(np.linalg.norm(u), np.linalg.norm(v))
    su, sv = rng.choice([-1.0, 1.0], size=2)
    centre = main.mean(0) + 0.22 * su * u + 0.22 * sv * v
    du, dv = u / np.linalg.norm(u) * half, v / np.linalg.norm(v) * half
    box = np.array([centre - du - dv, centre + du - dv, centre + du + dv, centre - du + dv])
    box_h = float(rng.uniform(1.6, 2.8))
    box_rgb = (np.array([0.24, 0.24, 0.27], np.float32) if float(b.roof_rgb.mean()) > 0.45
               else np.array([0.86, 0.85, 0.8], np.float32))
    shade = cv2.convexHull(np.concatenate([box, box + reach_xy * box_h]).astype(np.float32))[:, 0, :]
    shade = _clip_convex(shade.astype(np.float64), main)
    # door: on a drawn side, on its longest edge, at a drawn place along it
    door_side = int(rng.integers(0, 4))
    candidates = np.nonzero(edge_side == door_side)[0]
    door_edge = int(candidates[np.argmax(length[candidates])])
    width = min(1.4, 0.5 * float(length[door_edge]))
    s0 = float(rng.uniform(0.25 * length[door_edge], 0.75 * length[door_edge] - width))
    d_hat = edge[door_edge] / length[door_edge]
    out_n = -_inward_normals(outline)[door_edge]
    a, c = outline[door_edge] + d_hat * s0, outline[door_edge] + d_hat * (s0 + width)
    doorstep = np.array([a - 0.3 * d_hat, c + 0.3 * d_hat, c + 0.3 * d_hat + 2.0 * out_n, a - 0.3 * d_hat + 2.0 * out_n])
    return BuildingCues(side_rgb.astype(np.float32), edge_side, float(trim), box, box_h, box_rgb, shade,
                        door_edge, (s0, s0 + width), np.array([0.3, 0.18, 0.1], np.float32), doorstep)


def _flat_mesh(polys: list[np.ndarray], z: float, rgb: list[np.ndarray], bid: int) -> Mesh:
    """Horizontal convex polygons at height ``z`` (fans, normal up), one colour each."""
    tris, cols = [], []
    for poly, colour in zip(polys, rgb):
        if len(poly) < 3:
            continue
        pz = np.column_stack([poly, np.full(len(poly), z)])
        for i in range(1, len(poly) - 1):
            tris.append(pz[[0, i, i + 1]])
            cols.append(colour)
    if not tris:
        return Mesh.empty()
    n = len(tris)
    return Mesh(np.array(tris), np.zeros((n, 3, 2)), np.tile([0.0, 0.0, 1.0], (n, 1)),
                np.array(cols, np.float32), np.zeros((n, 4), np.float32), np.full(n, bid, np.int32),
                np.full(n, MATERIAL_FLAT, np.uint8))


def _cue_mesh(b: Building) -> Mesh:
    """Trim bands, roof structure, its shadow on the roof and the door of a version-2 building."""
    cues = b.cues
    p = b.outline
    inward = _inward_normals(p)
    prev = np.roll(inward, 1, axis=0)
    # mitred trim quads: on a rectilinear outline the inner corner of vertex i is p_i + t (n_(i-1) + n_i)
    inner = p + cues.trim_m * (prev + inward)
    trims = [np.array([p[i], p[(i + 1) % len(p)], inner[(i + 1) % len(p)], inner[i]]) for i in range(len(p))]
    trim_rgb = [cues.side_rgb[k] for k in cues.edge_side]
    shadow = _flat_mesh([cues.roof_shadow], b.height + _LIFT_M, [b.roof_rgb * _SHADOW_FACTOR], b.id)
    trim = _flat_mesh(trims, b.height + 2 * _LIFT_M, trim_rgb, b.id)
    box = building_mesh(Building(b.id, cues.roof_box, [cues.roof_box], cues.roof_box_height, cues.roof_box_rgb,
                                 cues.roof_box_rgb, cues.roof_box_rgb, 0, "rect"))
    box.tris[..., 2] += b.height
    box.material[:] = MATERIAL_FLAT
    # door: a wall-parallel quad just outside its edge, from the ground to 2.3 m
    i = cues.door_edge
    d_hat = (p[(i + 1) % len(p)] - p[i]) / np.linalg.norm(p[(i + 1) % len(p)] - p[i])
    out_n = -inward[i]
    a = p[i] + d_hat * cues.door_span[0] + out_n * _LIFT_M
    c = p[i] + d_hat * cues.door_span[1] + out_n * _LIFT_M
    v0, v1, v2, v3 = (np.append(a, 0.0), np.append(c, 0.0), np.append(c, 2.3), np.append(a, 2.3))
    door = Mesh(np.array([[v0, v1, v2], [v0, v2, v3]]), np.zeros((2, 3, 2)), np.tile(np.append(out_n, 0.0), (2, 1)),
                np.tile(cues.door_rgb, (2, 1)), np.zeros((2, 4), np.float32), np.full(2, b.id, np.int32),
                np.full(2, MATERIAL_FLAT, np.uint8))
    return Mesh.concat([shadow, trim, box, door])


def building_mesh(b: Building) -> Mesh:
    """Walls (two triangles per outline edge, outward normals, facade coordinates) and a flat roof; with
    cues (dataset version 2), the walls take their side's colour and the cue geometry is added."""
    p = b.outline
    q = np.roll(p, -1, axis=0)
    n = len(p)
    edge = q - p
    length = np.linalg.norm(edge, axis=1)
    s0 = np.concatenate([[0.0], np.cumsum(length)[:-1]])
    h = b.height
    z0, z1 = np.zeros(n), np.full(n, h)
    v00 = np.column_stack([p, z0])
    v10 = np.column_stack([q, z0])
    v11 = np.column_stack([q, z1])
    v01 = np.column_stack([p, z1])
    walls = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    uv00 = np.column_stack([s0, z0])
    uv10 = np.column_stack([s0 + length, z0])
    uv11 = np.column_stack([s0 + length, z1])
    uv01 = np.column_stack([s0, z1])
    wall_uv = np.concatenate([np.stack([uv00, uv10, uv11], 1), np.stack([uv00, uv11, uv01], 1)])
    normal = np.column_stack([edge[:, 1], -edge[:, 0], np.zeros(n)]) / length[:, None]
    wall_n = np.concatenate([normal, normal])
    roof = []
    for r in b.rects:
        rz = np.column_stack([r, np.full(4, h)])
        roof += [rz[[0, 1, 2]], rz[[0, 2, 3]]]
    roof = np.array(roof)
    nw, nr = len(walls), len(roof)
    tris = np.concatenate([walls, roof])
    uv = np.concatenate([wall_uv, np.zeros((nr, 3, 2))])
    normals = np.concatenate([wall_n, np.tile([0.0, 0.0, 1.0], (nr, 1))])
    wall_rgb = np.tile(b.facade_rgb, (nw, 1)) if b.cues is None else np.tile(b.cues.side_rgb[b.cues.edge_side], (2, 1))
    albedo = np.concatenate([wall_rgb, np.tile(b.roof_rgb, (nr, 1))]).astype(np.float32)
    window = np.tile(np.append(b.window_rgb, b.window_style).astype(np.float32), (nw + nr, 1))
    material = np.concatenate([np.full(nw, MATERIAL_FACADE), np.full(nr, MATERIAL_FLAT)]).astype(np.uint8)
    mesh = Mesh(tris, uv, normals, albedo, window, np.full(nw + nr, b.id, np.int32), material)
    return mesh if b.cues is None else Mesh.concat([mesh, _cue_mesh(b)])


def tree_mesh(t: Tree, sides: int = 8) -> Mesh:
    """A trunk (square prism) and a crown (bipyramid over an octagon)."""
    ang = np.arange(sides) * 2 * math.pi / sides
    ring_h = t.height * 0.62
    ring = np.column_stack([t.xy[0] + t.crown_r * np.cos(ang), t.xy[1] + t.crown_r * np.sin(ang),
                            np.full(sides, ring_h)])
    nxt = np.roll(ring, -1, axis=0)
    top = np.array([t.xy[0], t.xy[1], t.height])
    bottom = np.array([t.xy[0], t.xy[1], t.height * 0.3])
    upper = np.stack([ring, nxt, np.tile(top, (sides, 1))], 1)
    lower = np.stack([nxt, ring, np.tile(bottom, (sides, 1))], 1)
    crown = np.concatenate([upper, lower])
    nrm = np.cross(crown[:, 1] - crown[:, 0], crown[:, 2] - crown[:, 0])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    tr = 0.22
    sq = np.array([[-tr, -tr], [tr, -tr], [tr, tr], [-tr, tr]]) + t.xy
    sq2 = np.roll(sq, -1, axis=0)
    zb, zt = np.zeros(4), np.full(4, t.height * 0.35)
    a, b_, c, d = (np.column_stack([sq, zb]), np.column_stack([sq2, zb]),
                   np.column_stack([sq2, zt]), np.column_stack([sq, zt]))
    trunk = np.concatenate([np.stack([a, b_, c], 1), np.stack([a, c, d], 1)])
    e = sq2 - sq
    tn = np.column_stack([e[:, 1], -e[:, 0], np.zeros(4)]) / np.linalg.norm(e, axis=1, keepdims=True)
    tris = np.concatenate([crown, trunk])
    nc, nt = len(crown), len(trunk)
    uv = np.concatenate([crown[..., [0, 2]] + crown[..., 1:2], np.zeros((nt, 3, 2))])
    normals = np.concatenate([nrm, tn, tn])
    albedo = np.concatenate([np.tile(t.rgb, (nc, 1)), np.tile([0.35, 0.25, 0.15], (nt, 1))]).astype(np.float32)
    material = np.concatenate([np.full(nc, MATERIAL_TREE), np.full(nt, MATERIAL_FLAT)]).astype(np.uint8)
    return Mesh(tris, uv, normals, albedo, np.zeros((nc + nt, 4), np.float32),
                np.full(nc + nt, t.id, np.int32), material)
