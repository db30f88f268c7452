"""Contact sheet of a CMA-Loc-layout dataset (SynthCity or real): query with its prompt next to the satellite.

Each tile pair shows the query image with the prompt building's mask outline (green), tight box (yellow)
and point (red), and the satellite image with the target mask (green outline, light green tint), box (yellow), the query
camera's position (cyan dot) and heading (cyan arrow along (cos yaw, sin yaw) in satellite pixels, the
convention of ``gageo.synthcity.camera``). Train records are shown on the window of the raw tile centred
on target and camera (``crop_size`` wide), val / test records on their ``crop_sate`` image. It reads only
the official JSON and images, so it doubles as a check of what a reader will see.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from gageo.synthcity.annotate import decode_rle

_SPLIT_JSON = {"train": "train_all.json", "val": "val_all.json", "test": "test_all.json",
               "unseen_test": "unseen_test.json"}


def _load_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return img


def _panel(img: np.ndarray, side: int) -> tuple[np.ndarray, float]:
    scale = side / img.shape[1]
    return cv2.resize(img, (side, int(round(img.shape[0] * scale))), interpolation=cv2.INTER_NEAREST), scale


def _draw_query(img: np.ndarray, rec: dict, side: int) -> np.ndarray:
    mask = decode_rle(rec["mono_segmentation"])
    out, k = _panel(img, side)
    m = cv2.resize(mask.astype(np.uint8), (out.shape[1], out.shape[0]), interpolation=cv2.INTER_NEAREST)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, (0, 255, 0), 1)
    x, y, w, h = rec["mono_bbox"]
    cv2.rectangle(out, (int(x * k), int(y * k)), (int((x + w) * k) - 1, int((y + h) * k) - 1), (0, 230, 255), 1)
    px, py = rec["mono_point"]
    cv2.circle(out, (int((px + 0.5) * k), int((py + 0.5) * k)), 4, (0, 0, 255), -1)
    return out


def _draw_sat(img: np.ndarray, rec: dict, offset: tuple[int, int], side: int) -> np.ndarray:
    mask = decode_rle(rec["sate_segmentation"])
    ox, oy = offset
    h, w = img.shape[:2]
    mask = mask[oy:oy + h, ox:ox + w]
    out, k = _panel(img, side)
    m = cv2.resize(mask.astype(np.uint8), (out.shape[1], out.shape[0]), interpolation=cv2.INTER_NEAREST)
    sel = m > 0   # light tint keeps the roof colour readable; the contour marks the mask
    out[sel] = (0.8 * out[sel] + 0.2 * np.array([0, 255, 0])).astype(np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, (0, 255, 0), 1)
    x, y, bw, bh = rec["sate_bbox"]
    x, y = x - ox, y - oy
    cv2.rectangle(out, (int(x * k), int(y * k)), (int((x + bw) * k) - 1, int((y + bh) * k) - 1), (0, 230, 255), 1)
    if "camera_position" in rec:
        cx, cy = rec["camera_position"][0] - ox, rec["camera_position"][1] - oy
        yaw = math.radians(rec.get("relative_yaw", 0.0))
        p0 = (int(cx * k), int(cy * k))
        arrow = 0.13 * w   # heading arrow length: a fixed share of the image side
        p1 = (int((cx + arrow * math.cos(yaw)) * k), int((cy + arrow * math.sin(yaw)) * k))
        cv2.arrowedLine(out, p0, p1, (255, 255, 0), 2, tipLength=0.3)
        cv2.circle(out, p0, 4, (255, 255, 0), -1)
    return out


def contact_sheet(root: str | Path, out_png: str | Path, split: str = "test", n: int = 12,
                  per_row: int = 3, side: int = 224, seed: int = 0, crop_size: int | None = None) -> Path:
    """Write a PNG of ``n`` records of ``split`` (balanced drone / ground when both exist); return its path."""
    root = Path(root)
    if split not in _SPLIT_JSON:
        raise ValueError(f"split must be one of {sorted(_SPLIT_JSON)}, got {split!r}")
    records = json.loads((root / "json" / _SPLIT_JSON[split]).read_text())
    if not records:
        raise ValueError(f"{root / 'json' / _SPLIT_JSON[split]} holds no records")
    rng = np.random.default_rng(seed)
    drone = [r for r in records if "drone" in r["mono_filename"]]
    ground = [r for r in records if "drone" not in r["mono_filename"]]
    n_drone = min(len(drone), n // 2 if ground else n)
    n_ground = min(len(ground), n - n_drone)
    pick = [drone[i] for i in rng.permutation(len(drone))[:n_drone]]
    pick += [ground[i] for i in rng.permutation(len(ground))[:n_ground]]
    if crop_size is None:
        manifest = root / "synthcity.json"
        crop_size = json.loads(manifest.read_text())["settings"]["crop_size"] if manifest.is_file() else 518
    cells = []
    for rec in pick:
        city = root / "urban" / rec["city"]
        query = _draw_query(_load_rgb(city / "mono" / rec["mono_filename"]), rec, side)
        if split == "train":
            raw = _load_rgb(city / "sate" / rec["sat_filename"])
            x, y, w, h = rec["sate_bbox"]
            cx, cy = rec.get("camera_position", [x + w / 2, y + h / 2])
            mid_x, mid_y = (min(x, cx) + max(x + w, cx)) / 2, (min(y, cy) + max(y + h, cy)) / 2
            ox = int(np.clip(round(mid_x - crop_size / 2), 0, raw.shape[1] - crop_size))
            oy = int(np.clip(round(mid_y - crop_size / 2), 0, raw.shape[0] - crop_size))
            sat = _draw_sat(raw[oy:oy + crop_size, ox:ox + crop_size], rec, (ox, oy), side)
        else:
            sat = _draw_sat(_load_rgb(city / "crop_sate" / rec["sat_filename"]), rec, (0, 0), side)
        pair = np.concatenate([query, np.full((side, 4, 3), 255, np.uint8), sat], axis=1)
        label = f"{rec['task_type']} {rec['city']} yaw {rec.get('relative_yaw', 0):.0f} " \
                f"pitch {rec.get('relative_pitch', 0):.0f} {rec['size_category']}/{rec['shape_category']}"
        band = np.full((18, pair.shape[1], 3), 255, np.uint8)
        cv2.putText(band, label, (3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cells.append(np.concatenate([band, pair], axis=0))
    blank = np.full_like(cells[0], 255)
    while len(cells) % per_row:
        cells.append(blank)
    rows = [np.concatenate(sum(([c, np.full((c.shape[0], 8, 3), 255, np.uint8)] for c in
                                cells[i:i + per_row]), [])[:-1], axis=1) for i in range(0, len(cells), per_row)]
    sheet = np.concatenate(sum(([r, np.full((8, r.shape[1], 3), 255, np.uint8)] for r in rows), [])[:-1], axis=0)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out_png), sheet)
    return out_png
