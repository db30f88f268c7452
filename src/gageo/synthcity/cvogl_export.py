"""Optional CVOGL / CVOGL-Seg-style export of a SynthCity dataset, for the zero-shot CVOGL evaluation path.

From the val / test / unseen records of a generated dataset (its cities are rebuilt from the manifest
settings, deterministically) it writes the DetGeo layout read by ``gageo.data.cvogl``::

    <dest>/CVOGL/CVOGL_DroneAerial/{CVOGL_DroneAerial_<split>.pth, query/, satellite/}   256^2 drone views
    <dest>/CVOGL/CVOGL_SVI/{CVOGL_SVI_<split>.pth, query/, satellite/}                 256x512 panoramas
    <dest>/CVOGL-Seg/<subset>/mask-satellite/<sat_stem>--bbox(x1,y1,x2,y2).jpg           satellite masks

Records are the 8-tuples ``(id, query_name, sat_name, click_xy, click_xy, bbox_xyxy, polygon8,
"building")``; satellites are 1024^2 renders of the record's ``crop_sate`` ground window (so boxes are in
1024-px coordinates). Drone queries are re-rendered from the stored camera at 256^2; street queries are
equirectangular panoramas (longitude 0 = the stored camera heading, x right / y up / z forward, the
convention of ``gageo.data.cvogl``) assembled from six 90 deg cube faces. Clicks are the interior point
of the target's mask in the exported query. Splits are named ``val``, ``test`` and ``unseen``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import torch

from gageo.synthcity.annotate import interior_point, tight_box
from gageo.synthcity.camera import OrthoSatellite, PinholeCamera
from gageo.synthcity.context import city_context, city_names
from gageo.synthcity.manifest import SPLIT_FILES, read_manifest
from gageo.synthcity.render import render_pinhole, render_satellite
from gageo.synthcity.settings import SynthCitySettings

_SPLIT_NAMES = {"val": "val", "test": "test", "unseen_test": "unseen"}


def _face_camera(center: np.ndarray, forward: np.ndarray, right: np.ndarray, size: int) -> PinholeCamera:
    down = np.cross(forward, right)
    return PinholeCamera(center, np.column_stack([right, down, forward]), size, 90.0)


def render_panorama(ctx, center: np.ndarray, heading_fwd: np.ndarray, height: int = 256, width: int = 512,
                    face: int = 192) -> tuple[np.ndarray, np.ndarray]:
    """Equirectangular RGB and instance ids around ``center``; longitude 0 looks along ``heading_fwd``."""
    city = ctx.city
    fwd = np.array([heading_fwd[0], heading_fwd[1], 0.0])
    fwd /= np.linalg.norm(fwd)
    right = np.array([fwd[1], -fwd[0], 0.0])
    up = np.array([0.0, 0.0, 1.0])
    faces = [(fwd, right), (right, -fwd), (-fwd, -right), (-right, fwd), (up, right), (-up, right)]
    lon = (np.arange(width) + 0.5) / width * 2 * math.pi - math.pi
    lat = math.pi / 2 - (np.arange(height) + 0.5) / height * math.pi
    lon, lat = np.meshgrid(lon, lat)
    local = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], -1)  # x right, y up, z fwd
    world = local[..., 0:1] * right + local[..., 1:2] * up + local[..., 2:3] * fwd
    rgb = np.zeros((height, width, 3), np.uint8)
    ids = np.zeros((height, width), np.int32)
    best = np.full((height, width), -np.inf)
    for f, r in faces:
        cam = _face_camera(center, f, r, face)
        view = render_pinhole(cam, city.mesh, city.ground, city.light, want_unoccluded=False)
        cam_dir = world @ cam.c2w                         # camera coordinates of every panorama ray
        z = cam_dir[..., 2]
        own = (z > best) & (z > 1e-6)                     # the face this ray points into most directly
        best = np.where(own, z, best)
        safe = np.where(z > 1e-6, z, 1.0)
        map_x = (cam.focal * cam_dir[..., 0] / safe + face / 2 - 0.5).astype(np.float32)
        map_y = (cam.focal * cam_dir[..., 1] / safe + face / 2 - 0.5).astype(np.float32)
        face_rgb = cv2.remap(view.rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        face_ids = cv2.remap(view.instance.astype(np.float32), map_x, map_y, cv2.INTER_NEAREST,
                             borderMode=cv2.BORDER_REPLICATE).astype(np.int32)
        rgb[own] = face_rgb[own]
        ids[own] = face_ids[own]
    return rgb, ids


def export_cvogl(root: str | Path, dest: str | Path, splits: tuple[str, ...] = ("val", "test", "unseen_test"),
                 drone_size: int = 256, pano_hw: tuple[int, int] = (256, 512), sat_size: int = 1024) -> Path:
    """Write the CVOGL / CVOGL-Seg-style export of ``root`` into ``dest``; returns ``dest``."""
    root, dest = Path(root), Path(dest)
    manifest = read_manifest(root)
    if manifest is None or not manifest.get("complete"):
        raise FileNotFoundError(f"{root} holds no complete SynthCity dataset (synthcity.json)")
    settings = SynthCitySettings.from_any(manifest["settings"])
    index_of = {name: i for i, (name, _, _) in enumerate(city_names(settings))}
    for split in splits:
        if split not in _SPLIT_NAMES:
            raise ValueError(f"CVOGL export splits must be among {sorted(_SPLIT_NAMES)}, got {split!r}")
        recs = json.loads((root / "json" / SPLIT_FILES[split]).read_text())
        extras = json.loads((root / "meta" / SPLIT_FILES[split]).read_text())
        order = sorted(range(len(recs)), key=lambda i: index_of[recs[i]["city"]])  # one city build each
        out = {"CVOGL_DroneAerial": [], "CVOGL_SVI": []}
        for i in order:
            rec, extra = recs[i], extras[i]
            ctx = city_context(settings, index_of[rec["city"]])
            subset = "CVOGL_DroneAerial" if rec["task_type"] == "drone" else "CVOGL_SVI"
            folder = dest / "CVOGL" / subset
            seg = dest / "CVOGL-Seg" / subset / "mask-satellite"
            for d in (folder / "query", folder / "satellite", seg):
                d.mkdir(parents=True, exist_ok=True)
            qc = extra["query_camera"]
            center = np.asarray(qc["center_world"])
            c2w = np.asarray(qc["c2w_opencv"])
            bid = extra["building_id"]
            if subset == "CVOGL_DroneAerial":
                view = render_pinhole(PinholeCamera(center, c2w, drone_size, qc["fov_deg"]), ctx.city.mesh,
                                      ctx.city.ground, ctx.city.light, want_unoccluded=False)
                q_rgb, q_ids = view.rgb, view.instance
            else:
                q_rgb, q_ids = render_panorama(ctx, center, c2w[:2, 2], *pano_hw)
            q_mask = q_ids == bid
            if not q_mask.any():
                continue
            click = interior_point(q_mask)
            # satellite: the record's crop_sate ground window rendered at sat_size
            sat_json = extra["satellite_camera"]
            extent = sat_json["gsd_m"] * sat_json["width"]
            cam = OrthoSatellite(tuple(sat_json["origin_world_top_left"]), extent / sat_size, sat_size)
            xs, ys = cam.pixel_centers_world()
            gx, gy = np.meshgrid(xs, ys)
            ground = ctx.city.ground.lookup(gx, gy)
            sat = render_satellite(cam, ctx.city.mesh, ground, ctx.city.light)
            s_mask = sat.instance == bid
            if not s_mask.any():
                continue
            x, y, w, h = tight_box(s_mask)
            box = [x, y, x + w, y + h]
            stem = f"{rec['city']}_{i:05d}"
            query_name, sat_name = f"{stem}_q.jpg", f"{stem}_s.jpg"
            cv2.imwrite(str(folder / "query" / query_name), q_rgb[..., ::-1])
            cv2.imwrite(str(folder / "satellite" / sat_name), sat.rgb[..., ::-1])
            box_txt = ",".join(str(int(round(v))) for v in box)
            cv2.imwrite(str(seg / f"{stem}_s--bbox({box_txt}).jpg"), s_mask.astype(np.uint8) * 255)
            polygon = [box[0], box[1], box[2], box[1], box[2], box[3], box[0], box[3]]
            click_xy = (int(click[0]), int(click[1]))
            out[subset].append((len(out[subset]), query_name, sat_name, click_xy, click_xy, box, polygon, "building"))
        for subset, items in out.items():
            if items:
                torch.save(items, dest / "CVOGL" / subset / f"{subset}_{_SPLIT_NAMES[split]}.pth")
    return dest
