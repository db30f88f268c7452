"""Buildings and trees of a SynthCity city: their records, the symmetry-breaking cues of dataset versions 2
and 3, and their meshes.

A building is an extruded footprint (``outline``, covered by convex ``rects``) with its colours; a tree a
crown on a trunk. Dataset version 2 adds to every building, from a generator of its own (so the layout, the
cameras and the sun stay those of version 1), cues that tell its sides apart in both views
(``BuildingCues``): each of the four sides of the footprint (in the building's own frame) gets its own hue
on the façade and on a trim band along the roof edge above it; a roof structure stands off the roof's
centre, towards one corner, and casts its shadow on the roof (and the ground) from the city's sun; one side
has a door with a paved doorstep on the ground in front of it. The satellite sees the trim colours, the
roof structure, its shadow and the doorstep; the queries see the façade colours, the trim from above, the
roof structure and the door. ``gageo.synthcity.city`` lays them out.

Version 3 keeps the colour link between the views that version 2 loses. In version 1 (and in real
cities) a roof's colour goes with its façades' (``gageo.synthcity.city``), and that is what lets a network
find the queried building in the satellite tile; version 2's four hues per building put three of the four
façades in other hues than the roof, so the query's colour points to the wrong roofs (``docs/synthcity.md``
measures it). Version 3 marks **one** side instead: its façades take an accent colour (the building's
hue turned half round, saturated) and a wide band along the roof edge above it takes the same accent, wide
enough to see in the laptop's 112 px crops; the other sides keep the building's own façade colour. The
roof structure, its shadow, the door and the doorstep are drawn as in version 2.
"""

from __future__ import annotations

import colorsys
import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np

from gageo.synthcity.render import MATERIAL_FACADE, MATERIAL_FLAT, MATERIAL_TREE, Mesh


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
    cues: BuildingCues | None = None   # dataset versions 2 and 3 only

    @property
    def centroid(self) -> np.ndarray:
        areas = np.array([poly_area(r) for r in self.rects])
        cents = np.array([r.mean(0) for r in self.rects])
        return (cents * areas[:, None]).sum(0) / areas.sum()

    @property
    def area(self) -> float:
        return float(sum(poly_area(r) for r in self.rects))

    @property
    def radius(self) -> float:
        return float(np.linalg.norm(self.outline - self.centroid, axis=1).max())


@dataclass
class BuildingCues:
    """The symmetry-breaking cues of one building (dataset versions 2 and 3), in world coordinates."""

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
    # version 3: the one marked side (its façades and its roof band take the accent); None (version 2): every
    # side has its own hue and a trim band
    marked_side: int | None = None


@dataclass
class Tree:
    id: int
    xy: np.ndarray
    crown_r: float
    height: float
    rgb: np.ndarray


def poly_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def rgb_from_hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, min(max(s, 0), 1), min(max(v, 0), 1)), np.float32)


DOORSTEP_RGB = np.array([0.8, 0.74, 0.62], np.float32)   # light paving, apart from sidewalks and roads
SHADOW_FACTOR = 0.72          # albedo factor of cast shadows (ground raster and roof)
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


# version 3: the marked side's roof band is this share of the footprint's thinnest piece (about 5 px of a
# 25 px building in the laptop's crops, which are cut from the raw tile at full resolution), at least the
# version-2 trim's 1.2 m
MARKED_BAND_SHARE = 0.22


def draw_cues(b: Building, rng: np.random.Generator, reach_xy: np.ndarray, version: int = 2) -> BuildingCues:
    """The symmetry-breaking cues of ``b`` for dataset ``version`` 2 or 3 (module docstring); ``reach_xy``:
    shadow offset per metre of height. Version 2's draws are those it always made, in the same order."""
    if version not in (2, 3):
        raise ValueError(f"dataset version {version} has no cues (versions 2 and 3 have)")
    if version == 3:
        return _draw_marked_side_cues(b, rng, reach_xy)
    outline = b.outline
    edge = np.roll(outline, -1, axis=0) - outline
    length = np.linalg.norm(edge, axis=1)
    # side of each edge in the building's frame: edge 0 runs along local +x for every footprint shape
    turn = np.degrees(np.arctan2(edge[:, 1], edge[:, 0]) - math.atan2(edge[0, 1], edge[0, 0]))
    edge_side = np.round(turn / 90.0).astype(np.int64) % 4
    # four hues a quarter turn apart around the building's own, in a drawn order; saturated enough to tell apart
    h, sat, val = colorsys.rgb_to_hsv(*(float(c) for c in b.facade_rgb))
    order = rng.permutation(4)
    side_rgb = np.stack([rgb_from_hsv(h + 0.25 * int(order[k]) + rng.normal(0, 0.02), max(sat, 0.45),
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


def _draw_marked_side_cues(b: Building, rng: np.random.Generator, reach_xy: np.ndarray) -> BuildingCues:
    """Version 3: version 2's cues with one marked side in place of four hues (module docstring)."""
    marked = int(rng.integers(0, 4))
    h, sat, val = colorsys.rgb_to_hsv(*(float(c) for c in b.facade_rgb))
    accent = rgb_from_hsv(h + 0.5 + rng.normal(0, 0.02), max(sat, 0.65), min(max(val, 0.55), 0.9))
    cues = draw_cues(b, rng, reach_xy, version=2)   # roof structure, shadow and door as version 2 draws them
    side_rgb = np.tile(np.asarray(b.facade_rgb, np.float32), (4, 1))
    side_rgb[marked] = accent
    thinnest = min(float(min(np.linalg.norm(r[1] - r[0]), np.linalg.norm(r[3] - r[0]))) for r in b.rects)
    band = min(max(1.2, MARKED_BAND_SHARE * thinnest), 0.3 * thinnest)
    return dataclasses.replace(cues, side_rgb=side_rgb, trim_m=float(band), marked_side=marked)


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
    """Trim bands, roof structure, its shadow on the roof and the door of a version-2 or -3 building (version
    3: the band along the marked side's edges only)."""
    cues = b.cues
    p = b.outline
    inward = _inward_normals(p)
    prev = np.roll(inward, 1, axis=0)
    # mitred trim quads: on a rectilinear outline the inner corner of vertex i is p_i + t (n_(i-1) + n_i)
    inner = p + cues.trim_m * (prev + inward)
    edges = [i for i in range(len(p)) if cues.marked_side is None or cues.edge_side[i] == cues.marked_side]
    trims = [np.array([p[i], p[(i + 1) % len(p)], inner[(i + 1) % len(p)], inner[i]]) for i in edges]
    trim_rgb = [cues.side_rgb[cues.edge_side[i]] for i in edges]
    shadow = _flat_mesh([cues.roof_shadow], b.height + _LIFT_M, [b.roof_rgb * SHADOW_FACTOR], b.id)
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
    cues (dataset versions 2 and 3), the walls take their side's colour and the cue geometry is added."""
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
