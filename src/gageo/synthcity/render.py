"""Vectorised z-buffer rasterizer for SynthCity: triangle meshes seen by pinhole or orthographic cameras.

A view is rendered in three steps, all numpy array operations (no Python loop over pixels or
triangles): (1) the ground plane is ray-cast per pixel against the city's ground raster (roads,
sidewalks, open ground), with sky above the horizon; (2) the buildings and trees, a triangle soup, are
clipped against the near plane, projected, and their covered pixel centres enumerated per triangle
bounding box (in chunks, to bound memory) and depth-tested against a shared buffer of an attribute that
is affine in screen space (1/z for pinhole cameras, -depth for the orthographic satellite); (3) the
winning triangle of each pixel gives its colour (albedo x directional shading, facade windows from
perspective-correct facade coordinates) and its instance id. Each view also returns, per instance, the
number of pixels it would cover without occlusion, which the annotator uses for visible fractions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gageo.synthcity.camera import OrthoSatellite, PinholeCamera

NEAR_PLANE_M = 0.05
# upper bound of (triangle, pixel) candidates per chunk: bounds memory at paper-like sizes
_MAX_FRAGMENTS_PER_CHUNK = 3_000_000
_MAX_COVERAGE_BITMAP = 32_000_000

MATERIAL_FLAT = 0      # roofs, trunks: albedo only
MATERIAL_FACADE = 1    # walls: windows from the facade coordinates
MATERIAL_TREE = 2      # tree crowns: albedo with a little per-pixel variation


@dataclass
class Mesh:
    """Triangle soup with per-triangle attributes. ``uv`` are facade coordinates in metres (along, up)."""

    tris: np.ndarray          # [T,3,3] float64 world vertices
    uv: np.ndarray            # [T,3,2] float64 facade coordinates per vertex
    normal: np.ndarray        # [T,3] float64 unit world normals
    albedo: np.ndarray        # [T,3] float32 RGB in [0,1]
    window: np.ndarray        # [T,4] float32 window RGB + window style (0 = none, 1.. = layouts)
    instance: np.ndarray      # [T] int32 instance id (buildings 1..N, trees >= TREE_ID_BASE)
    material: np.ndarray      # [T] uint8 MATERIAL_*

    def __len__(self) -> int:
        return int(self.tris.shape[0])

    def select(self, keep: np.ndarray) -> Mesh:
        return Mesh(self.tris[keep], self.uv[keep], self.normal[keep], self.albedo[keep], self.window[keep],
                    self.instance[keep], self.material[keep])

    @staticmethod
    def concat(meshes: list[Mesh]) -> Mesh:
        meshes = [m for m in meshes if len(m)]
        if not meshes:
            return Mesh.empty()
        return Mesh(*(np.concatenate([getattr(m, k) for m in meshes]) for k in
                      ("tris", "uv", "normal", "albedo", "window", "instance", "material")))

    @staticmethod
    def empty() -> Mesh:
        return Mesh(np.zeros((0, 3, 3)), np.zeros((0, 3, 2)), np.zeros((0, 3)), np.zeros((0, 3), np.float32),
                    np.zeros((0, 4), np.float32), np.zeros(0, np.int32), np.zeros(0, np.uint8))


@dataclass
class GroundMap:
    """The city's ground as a north-up raster (roads, sidewalks, open ground), aligned with the satellite."""

    rgb: np.ndarray            # [H,W,3] float32
    origin: tuple[float, float]  # world (x_left, y_top)
    res: float                 # metres per pixel
    outside_rgb: np.ndarray    # [3] colour beyond the raster

    def lookup(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        col = np.floor((x - self.origin[0]) / self.res).astype(np.int64)
        row = np.floor((self.origin[1] - y) / self.res).astype(np.int64)
        h, w = self.rgb.shape[:2]
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        out = np.empty(x.shape + (3,), np.float32)
        out[...] = self.outside_rgb
        out[inside] = self.rgb[row[inside], col[inside]]
        return out


@dataclass
class Lighting:
    sun_dir: np.ndarray        # [3] unit vector towards the sun
    ambient: float = 0.45
    diffuse: float = 0.6
    sky_horizon: tuple[float, float, float] = (0.78, 0.85, 0.93)
    sky_zenith: tuple[float, float, float] = (0.35, 0.55, 0.85)
    haze_m: float = 450.0


@dataclass
class ViewResult:
    rgb: np.ndarray            # [S,S,3] uint8
    instance: np.ndarray       # [S,S] int32 (0 = ground / sky)
    unoccluded: dict[int, int]  # instance -> pixel count it would cover alone (pinhole views only)


# ----------------------------------------------------------------------------------------- clipping
def clip_near(cam_pts: np.ndarray, attrs: np.ndarray, near: float = NEAR_PLANE_M):
    """Clip triangles (camera coordinates [T,3,3], per-vertex attributes [T,3,A]) against z = near.

    Returns the new vertex arrays and, for every output triangle, the index of its source triangle.
    """
    data = np.concatenate([cam_pts, attrs], axis=-1)  # [T,3,3+A]
    behind = data[..., 2] < near
    n_behind = behind.sum(1)
    src = np.arange(len(data))
    out_data, out_src = [data[n_behind == 0]], [src[n_behind == 0]]
    for count in (1, 2):
        sel = n_behind == count
        if not sel.any():
            continue
        d, b = data[sel], behind[sel]
        # rotate so the odd vertex (the behind one when count=1, the front one when count=2) is first
        odd = np.argmax(b if count == 1 else ~b, axis=1)
        order = (odd[:, None] + np.arange(3)[None, :]) % 3
        d = np.take_along_axis(d, order[:, :, None], axis=1)
        a, p, q = d[:, 0], d[:, 1], d[:, 2]

        def cut(u: np.ndarray, v: np.ndarray) -> np.ndarray:
            t = (near - u[:, 2]) / (v[:, 2] - u[:, 2])
            return u + t[:, None] * (v - u)

        ap, aq = cut(a, p), cut(a, q)
        if count == 1:   # quad p, q, aq, ap -> two triangles, winding kept
            out_data += [np.stack([ap, p, q], 1), np.stack([ap, q, aq], 1)]
            out_src += [src[sel], src[sel]]
        else:
            out_data.append(np.stack([a, ap, aq], 1))
            out_src.append(src[sel])
    data = np.concatenate(out_data)
    return data[..., :3], data[..., 3:], np.concatenate(out_src)


# ------------------------------------------------------------------------------------- rasterizing
def rasterize(xy: np.ndarray, q: np.ndarray, size: int, qbuf: np.ndarray, owner: np.ndarray,
              instance: np.ndarray | None = None) -> dict[int, int] | None:
    """Depth-test triangles (screen xy [T,3,2], affine depth key q [T,3]: larger = nearer) into buffers.

    ``qbuf`` [S*S] (float64) and ``owner`` [S*S] (int64, -1 = background) are updated in place: a pixel is
    won by the triangle with the largest interpolated q at its centre, if larger than the buffer.
    With ``instance`` [T] given, returns {instance id: pixels its triangles cover ignoring occlusion}.
    """
    if instance is not None:
        inst_ids, inst_idx = np.unique(instance, return_inverse=True)
        # one bitmap per instance dedupes overlapping triangles; too large a bitmap -> sorted unique keys
        use_bitmap = len(inst_ids) * size * size <= _MAX_COVERAGE_BITMAP
        covered = np.zeros(len(inst_ids) * size * size if use_bitmap else 0, bool)
        keys = []
    if len(xy) == 0:
        return {} if instance is not None else None
    x0 = np.clip(np.ceil(xy[..., 0].min(1) - 0.5), 0, size).astype(np.int64)
    x1 = np.clip(np.floor(xy[..., 0].max(1) - 0.5), -1, size - 1).astype(np.int64)
    y0 = np.clip(np.ceil(xy[..., 1].min(1) - 0.5), 0, size).astype(np.int64)
    y1 = np.clip(np.floor(xy[..., 1].max(1) - 0.5), -1, size - 1).astype(np.int64)
    w = np.maximum(x1 - x0 + 1, 0)
    h = np.maximum(y1 - y0 + 1, 0)
    # signed doubled area; degenerate triangles are dropped
    e1 = xy[:, 1] - xy[:, 0]
    e2 = xy[:, 2] - xy[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    counts = np.where(np.abs(area) > 1e-12, w * h, 0)
    tri_ids = np.nonzero(counts)[0]
    if len(tri_ids) == 0:
        return {} if instance is not None else None
    cum = np.cumsum(counts[tri_ids])
    start = 0
    while start < len(tri_ids):
        base = cum[start - 1] if start else 0
        stop = int(np.searchsorted(cum, base + _MAX_FRAGMENTS_PER_CHUNK, side="right"))
        stop = max(stop, start + 1)
        ids = tri_ids[start:stop]
        n = counts[ids]
        tri = np.repeat(ids, n)
        local = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        col = x0[tri] + local % w[tri]
        row = y0[tri] + local // w[tri]
        px, py = col + 0.5, row + 0.5
        v = xy[tri]
        # barycentric weights of the pixel centre
        inv = 1.0 / area[tri]
        l1 = ((px - v[:, 0, 0]) * e2[tri, 1] - (py - v[:, 0, 1]) * e2[tri, 0]) * inv
        l2 = ((py - v[:, 0, 1]) * e1[tri, 0] - (px - v[:, 0, 0]) * e1[tri, 1]) * inv
        l0 = 1.0 - l1 - l2
        eps = -1e-9
        inside = (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
        tri, l0, l1, l2 = tri[inside], l0[inside], l1[inside], l2[inside]
        pix = row[inside] * size + col[inside]
        qt = q[tri]
        qf = l0 * qt[:, 0] + l1 * qt[:, 1] + l2 * qt[:, 2]
        if instance is not None:
            flat = inst_idx[tri].astype(np.int64) * (size * size) + pix
            if use_bitmap:
                covered[flat] = True
            else:
                keys.append(np.unique(flat))
        np.maximum.at(qbuf, pix, qf)
        win = qf >= qbuf[pix]
        owner[pix[win]] = tri[win]
        start = stop
    if instance is not None:
        if use_bitmap:
            counts = covered.reshape(len(inst_ids), -1).sum(1)
        else:
            flat = np.unique(np.concatenate(keys)) if keys else np.zeros(0, np.int64)
            counts = np.bincount(flat // (size * size), minlength=len(inst_ids))
        return {int(i): int(k) for i, k in zip(inst_ids, counts) if k}
    return None


def _barycentric_at(xy: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    e1 = xy[:, 1] - xy[:, 0]
    e2 = xy[:, 2] - xy[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    inv = 1.0 / np.where(np.abs(area) < 1e-12, 1e-12, area)
    l1 = ((px - xy[:, 0, 0]) * e2[:, 1] - (py - xy[:, 0, 1]) * e2[:, 0]) * inv
    l2 = ((py - xy[:, 0, 1]) * e1[:, 0] - (px - xy[:, 0, 0]) * e1[:, 1]) * inv
    return np.stack([1.0 - l1 - l2, l1, l2], -1)


def _window_mask(uv: np.ndarray, style: np.ndarray) -> np.ndarray:
    """Facade windows from facade coordinates (metres along the wall, metres up); style 0 = none."""
    s, t = uv[:, 0], uv[:, 1]
    spacing = np.where(style == 2, 2.2, np.where(style == 3, 4.0, 3.0))   # horizontal period
    floor_h = np.where(style == 3, 4.2, 3.3)
    fs = np.mod(s, spacing) / spacing
    ft = np.mod(t, floor_h) / floor_h
    strip = style == 4   # ribbon windows: continuous horizontal bands
    win = np.where(strip, (ft > 0.35) & (ft < 0.8), (fs > 0.25) & (fs < 0.75) & (ft > 0.3) & (ft < 0.78))
    return win & (t > 2.5) & (style > 0)


def _shade(mesh: Mesh, owners: np.ndarray, light: Lighting) -> np.ndarray:
    lam = np.clip(mesh.normal[owners] @ light.sun_dir, 0.0, 1.0)
    return (light.ambient + light.diffuse * lam).astype(np.float32)


def _hash_noise(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Deterministic per-position noise in [-1, 1] (no RNG state: the same point always gets the same value)."""
    h = np.sin(a * 12.9898 + b * 78.233) * 43758.5453
    return (h - np.floor(h)) * 2.0 - 1.0


def render_pinhole(cam: PinholeCamera, mesh: Mesh, ground: GroundMap, light: Lighting,
                   want_unoccluded: bool = True) -> ViewResult:
    """Render a perspective view: ground ray-cast, sky, buildings and trees z-buffered on top."""
    s = cam.size
    rays = cam.pixel_rays().reshape(-1, 3)            # camera z = 1: ray parameter = depth
    dz = rays[:, 2]
    hits = dz < -1e-9
    depth = np.full(s * s, np.inf)
    depth[hits] = -cam.center[2] / dz[hits]
    rgb = np.empty((s * s, 3), np.float32)
    # sky: gradient with the ray's elevation
    elev = np.clip(dz / np.linalg.norm(rays, axis=1), 0.0, 1.0)[:, None]
    sky = np.asarray(light.sky_horizon, np.float32) * (1 - elev) + np.asarray(light.sky_zenith, np.float32) * elev
    rgb[:] = sky
    gx = cam.center[0] + depth[hits] * rays[hits, 0]
    gy = cam.center[1] + depth[hits] * rays[hits, 1]
    dist = depth[hits] * np.linalg.norm(rays[hits], axis=1)
    ground_rgb = ground.lookup(gx, gy) * (light.ambient + light.diffuse * max(light.sun_dir[2], 0.0))
    fog = (1.0 - np.exp(-dist / light.haze_m))[:, None].astype(np.float32)
    rgb[hits] = ground_rgb * (1 - fog) + np.asarray(light.sky_horizon, np.float32) * fog
    qbuf = np.where(np.isfinite(depth), 1.0 / np.maximum(depth, 1e-9), 0.0)
    owner = np.full(s * s, -1, np.int64)
    instance_img = np.zeros(s * s, np.int32)
    unoccluded: dict[int, int] = {}

    if len(mesh):
        cam_pts = cam.to_camera(mesh.tris)
        cam_pts, uv, src = clip_near(cam_pts, mesh.uv)
        z = cam_pts[..., 2]
        f, c = cam.focal, s / 2.0
        xy = np.stack([f * cam_pts[..., 0] / z + c, f * cam_pts[..., 1] / z + c], -1)
        q = 1.0 / z
        cover = rasterize(xy, q, s, qbuf, owner, mesh.instance[src] if want_unoccluded else None)
        unoccluded = cover or {}
        won = np.nonzero(owner >= 0)[0]
        if len(won):
            t_clip = owner[won]
            t_src = src[t_clip]
            lam = _barycentric_at(xy[t_clip], won % s + 0.5, won // s + 0.5)
            qv = q[t_clip]
            wq = lam * qv
            uvp = (wq[:, :, None] * uv[t_clip]).sum(1) / wq.sum(1, keepdims=True)   # perspective-correct
            depth_px = 1.0 / wq.sum(1)
            color = mesh.albedo[t_src] * _shade(mesh, t_src, light)[:, None]
            is_facade = mesh.material[t_src] == MATERIAL_FACADE
            if is_facade.any():
                wins = _window_mask(uvp[is_facade], mesh.window[t_src[is_facade], 3].astype(np.int64))
                fac = np.nonzero(is_facade)[0][wins]
                color[fac] = mesh.window[t_src[fac], :3] * _shade(mesh, t_src[fac], light)[:, None]
            is_tree = mesh.material[t_src] == MATERIAL_TREE
            if is_tree.any():
                color[is_tree] *= (1.0 + 0.12 * _hash_noise(uvp[is_tree, 0] * 3.1, uvp[is_tree, 1] * 2.7))[:, None]
            dist = depth_px * np.linalg.norm(rays[won], axis=1)
            fog = (1.0 - np.exp(-dist / light.haze_m))[:, None].astype(np.float32)
            rgb[won] = color * (1 - fog) + np.asarray(light.sky_horizon, np.float32) * fog
            instance_img[won] = mesh.instance[t_src]
    out = np.clip(rgb.reshape(s, s, 3) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return ViewResult(out, instance_img.reshape(s, s), unoccluded)


def render_satellite(cam: OrthoSatellite, mesh: Mesh, ground_rgb: np.ndarray, light: Lighting) -> ViewResult:
    """Render the orthographic nadir view over ``ground_rgb`` (the ground raster cut to this camera)."""
    s = cam.size
    if ground_rgb.shape[:2] != (s, s):
        raise ValueError(f"ground raster {ground_rgb.shape[:2]} does not match the satellite size {s}")
    ground_shade = light.ambient + light.diffuse * max(light.sun_dir[2], 0.0)
    rgb = (ground_rgb.reshape(-1, 3) * ground_shade).astype(np.float32)
    qbuf = np.full(s * s, -cam.height)      # q = -depth; the ground is at z = 0
    owner = np.full(s * s, -1, np.int64)
    instance_img = np.zeros(s * s, np.int32)
    if len(mesh):
        xy, depth = cam.project(mesh.tris)
        rasterize(xy, -depth, s, qbuf, owner)
        won = np.nonzero(owner >= 0)[0]
        if len(won):
            t = owner[won]
            color = mesh.albedo[t] * _shade(mesh, t, light)[:, None]
            is_tree = mesh.material[t] == MATERIAL_TREE
            if is_tree.any():
                wx = cam.origin[0] + (won[is_tree] % s + 0.5) * cam.gsd
                wy = cam.origin[1] - (won[is_tree] // s + 0.5) * cam.gsd
                color[is_tree] *= (1.0 + 0.15 * _hash_noise(wx * 1.7, wy * 1.3))[:, None]
            rgb[won] = color
            instance_img[won] = mesh.instance[t]
    out = np.clip(rgb.reshape(s, s, 3) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return ViewResult(out, instance_img.reshape(s, s), {})
