"""Writers of tiny datasets in the official on-disk formats, for tests and loader benchmarks (moved here
from ``gageo.data.fixtures``: nothing in the package uses them).

``write_cmaloc_folder`` writes a CMA-Loc-layout folder (``json/*.json`` + ``urban/<city>/{mono,sate,
crop_sate}``) with one coloured rectangular "building" per image pair, so boxes, masks and points are
known exactly; ``write_cvogl_folder`` writes CVOGL / CVOGL-Seg (``.pth`` 8-tuples, panorama or drone
queries, 1024-px satellites, bbox-named masks); ``write_triplets`` writes University-1652-style
ground->drone triplets. All are deterministic by seed and fast (no rendering); they are not a
substitute for SynthCity, only well-formed input for the readers.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image
from pycocotools import mask as coco_mask

from gageo.data.cmaloc import SPLIT_FILES


def rle_of(mask: np.ndarray) -> dict:
    """COCO RLE with string counts of a {0,1} ``[H, W]`` mask (the CMA-Loc JSON form)."""
    encoded = coco_mask.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(encoded["size"][0]), int(encoded["size"][1])], "counts": encoded["counts"].decode("ascii")}


def _noise_image(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    base = rng.integers(40, 120, size=(1, 1, 3))
    return np.clip(base + rng.integers(-25, 25, size=(height, width, 3)), 0, 255).astype(np.uint8)


def _paint_box(rng: np.random.Generator, image: np.ndarray, box_xyxy: tuple[int, int, int, int]) -> np.ndarray:
    """Paint a filled rectangle and return its {0,1} mask."""
    x1, y1, x2, y2 = box_xyxy
    mask = np.zeros(image.shape[:2], dtype=np.uint8)
    mask[y1:y2, x1:x2] = 1
    image[mask.astype(bool)] = rng.integers(150, 255, size=3)
    return mask


def _random_box(rng: np.random.Generator, width: int, height: int, low: float, high: float) -> tuple[int, ...]:
    bw = int(rng.integers(max(2, int(low * width)), max(3, int(high * width))))
    bh = int(rng.integers(max(2, int(low * height)), max(3, int(high * height))))
    x1 = int(rng.integers(0, width - bw))
    y1 = int(rng.integers(0, height - bh))
    return x1, y1, x1 + bw, y1 + bh


def write_cmaloc_folder(
    root: str | Path,
    records_per_split: dict[str, int] | None = None,
    crop_size: int = 112,
    raw_size: int = 280,
    query_sizes: tuple[tuple[int, int], ...] = ((112, 112), (160, 120)),
    cities: tuple[str, ...] = ("Alpha", "Beta"),
    seed: int = 0,
    image_format: str = "png",
    camera_missing_every: int = 5,
) -> Path:
    """Write a CMA-Loc-layout folder; returns ``root``.

    Records alternate drone / ground queries (``drone_`` file-name prefix for drone). The raw satellite
    (``sate/``, ``raw_size``²) holds the target; ``crop_sate/`` holds a ``crop_size`` window of it that
    contains the target and the camera; train records refer to raw coordinates, others to the crop.
    Every ``camera_missing_every``-th record has no ``camera_position`` and no pitch (defaults apply).
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    records_per_split = records_per_split or {"train": 12, "val": 6, "test": 6, "unseen_test": 4}
    (root / "json").mkdir(parents=True, exist_ok=True)
    counter = 0
    for split, count in records_per_split.items():
        records = []
        for k in range(count):
            counter += 1
            city = cities[k % len(cities)]
            drone = k % 2 == 0
            qw, qh = query_sizes[k % len(query_sizes)]
            stem = f"{split}_{counter:05d}"
            mono_name = f"{'drone_' if drone else 'r10_'}{stem}.{image_format}"
            sat_name = f"{stem}.{image_format}"
            for folder in ("mono", "sate", "crop_sate"):
                (root / "urban" / city / folder).mkdir(parents=True, exist_ok=True)
            # query
            query = _noise_image(rng, qw, qh)
            qbox = _random_box(rng, qw, qh, 0.2, 0.5)
            qmask = _paint_box(rng, query, qbox)
            Image.fromarray(query).save(root / "urban" / city / "mono" / mono_name)
            # raw satellite with the target, camera near it, and a crop holding both
            raw = _noise_image(rng, raw_size, raw_size)
            span = crop_size // 2
            sbox = _random_box(rng, span, span, 0.2, 0.45)
            ox, oy = (int(v) for v in rng.integers(0, raw_size - crop_size + 1, size=2))
            sbox = (sbox[0] + ox + span // 2, sbox[1] + oy + span // 2, sbox[2] + ox + span // 2, sbox[3] + oy + span // 2)
            smask = _paint_box(rng, raw, sbox)
            camera = np.array([ox + rng.uniform(0, crop_size), oy + rng.uniform(0, crop_size)])
            Image.fromarray(raw).save(root / "urban" / city / "sate" / sat_name)
            crop = raw[oy : oy + crop_size, ox : ox + crop_size]
            Image.fromarray(np.ascontiguousarray(crop)).save(root / "urban" / city / "crop_sate" / sat_name)
            if split == "train":
                offset, ref_mask = np.zeros(2), smask
            else:
                offset, ref_mask = np.array([ox, oy]), smask[oy : oy + crop_size, ox : ox + crop_size]
            x1, y1, x2, y2 = sbox
            record = {
                "city": city,
                "mono_filename": mono_name,
                "sat_filename": sat_name,
                "mono_point": [round((qbox[0] + qbox[2]) / 2, 2), round((qbox[1] + qbox[3]) / 2, 2)],
                "mono_bbox": [float(qbox[0]), float(qbox[1]), float(qbox[2] - qbox[0]), float(qbox[3] - qbox[1])],
                "mono_segmentation": rle_of(qmask),
                "sate_point": [float((x1 + x2) / 2 - offset[0]), float((y1 + y2) / 2 - offset[1])],
                "sate_bbox": [float(x1 - offset[0]), float(y1 - offset[1]), float(x2 - x1), float(y2 - y1)],
                "sate_segmentation": rle_of(ref_mask),
                "relative_yaw": round(float(rng.uniform(-180, 180)), 3),
                "task_type": "drone" if drone else "ground",
                "size_category": ("small", "medium", "large")[k % 3],
                "shape_category": ("regular", "irregular")[k % 2],
            }
            if camera_missing_every <= 0 or counter % camera_missing_every != 0:
                record["camera_position"] = [round(float(v - o), 2) for v, o in zip(camera, offset)]
                record["relative_pitch"] = 40.0 if drone else 88.0
            records.append(record)
        with open(root / "json" / SPLIT_FILES.get(split, f"{split}.json"), "w", encoding="utf-8") as handle:
            json.dump(records, handle)
    return root


def write_cvogl_folder(
    root: str | Path,
    seg_root: str | Path | None = None,
    svi_clicks: tuple[tuple[float, float], ...] = ((40.0, 130.0), (300.0, 120.0), (200.0, 20.0)),
    drone_records: int = 2,
    split: str = "test",
    satellite_size: int = 1024,
    seed: int = 0,
) -> Path:
    """Write a CVOGL folder (and CVOGL-Seg masks when ``seg_root``); returns ``root``.

    ``CVOGL_SVI`` gets one 256x512 panorama per click in ``svi_clicks`` (u, v), with a bright disc
    painted around the click so a test can find it again after the pinhole conversion;
    ``CVOGL_DroneAerial`` gets ``drone_records`` 256² queries. Each satellite has the target box and a
    distractor box, each with its own ``--bbox(...)`` mask, so the max-IoU mask choice is exercised.
    """
    import cv2
    import torch

    root = Path(root)
    rng = np.random.default_rng(seed)
    for subset, count in (("CVOGL_SVI", len(svi_clicks)), ("CVOGL_DroneAerial", drone_records)):
        folder = root / subset
        (folder / "query").mkdir(parents=True, exist_ok=True)
        (folder / "satellite").mkdir(parents=True, exist_ok=True)
        if seg_root is not None:
            (Path(seg_root) / subset / "mask-satellite").mkdir(parents=True, exist_ok=True)
        records = []
        for k in range(count):
            record_id = 1000 + k
            if subset == "CVOGL_SVI":
                query = _noise_image(rng, 512, 256)
                click = svi_clicks[k]
                cv2.circle(query, (int(round(click[0])), int(round(click[1]))), 6, (255, 0, 255), -1)
            else:
                query = _noise_image(rng, 256, 256)
                qbox = _random_box(rng, 256, 256, 0.2, 0.4)
                _paint_box(rng, query, qbox)
                click = ((qbox[0] + qbox[2]) / 2, (qbox[1] + qbox[3]) / 2)
            query_name = f"{record_id}_539733_4880095.jpg"
            sat_name = f"{539827 + k}_4880079_300_32615.png"
            Image.fromarray(query).save(folder / "query" / query_name, quality=95)
            gradient = np.linspace(30, 120, satellite_size, dtype=np.float32)
            satellite = np.stack([np.add.outer(gradient, gradient) / 2] * 3, axis=-1).astype(np.uint8)
            box = _random_box(rng, satellite_size, satellite_size, 0.05, 0.2)
            distractor = _random_box(rng, satellite_size, satellite_size, 0.05, 0.2)
            mask = _paint_box(rng, satellite, box)
            other = _paint_box(rng, satellite, distractor)
            Image.fromarray(satellite).save(folder / "satellite" / sat_name)
            if seg_root is not None:
                for b, m in ((box, mask), (distractor, other)):
                    name = f"{Path(sat_name).stem}--bbox({b[0]},{b[1]},{b[2]},{b[3]}).jpg"
                    Image.fromarray((m * 255).astype(np.uint8)).save(Path(seg_root) / subset / "mask-satellite" / name)
            bbox = [float(v) for v in box]
            polygon = [bbox[0], bbox[1], bbox[2], bbox[1], bbox[2], bbox[3], bbox[0], bbox[3]]
            records.append(
                (record_id, query_name, sat_name, (2 * click[0], 2 * click[1]), tuple(click), bbox, polygon, "building")
            )
        torch.save(records, folder / f"{subset}_{split}.pth")
    return root


def write_triplets(
    root: str | Path,
    count: int = 4,
    drone_size: int = 160,
    ground_size: tuple[int, int] = (192, 144),
    seed: int = 0,
    with_masks: bool = True,
) -> Path:
    """Write University-1652-style triplets (``verified_triplets.json`` + images); returns the JSON path."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    items = []
    for k in range(count):
        building = f"{k + 1:04d}"
        ground_rel = f"test/query_street/{building}/1.jpg"
        drone_rel = f"test/gallery_drone/{building}/image-01.jpeg"
        for rel in (ground_rel, drone_rel):
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
        ground = _noise_image(rng, *ground_size)
        gbox = _random_box(rng, ground_size[0], ground_size[1], 0.2, 0.5)
        _paint_box(rng, ground, gbox)
        Image.fromarray(ground).save(root / ground_rel, quality=95)
        drone = _noise_image(rng, drone_size, drone_size)
        dbox = _random_box(rng, drone_size, drone_size, 0.2, 0.5)
        dmask = _paint_box(rng, drone, dbox)
        Image.fromarray(drone).save(root / drone_rel, quality=95)
        item = {
            # the official path fallback maps test/street -> test/query_street, test/drone -> test/gallery_drone
            "ground_image": ground_rel.replace("query_street", "street") if k % 2 else ground_rel,
            "drone_image": drone_rel.replace("gallery_drone", "drone") if k % 2 else drone_rel,
            "ground_image_point": {"x": (gbox[0] + gbox[2]) / 2, "y": (gbox[1] + gbox[3]) / 2},
            "drone_image_bbox": [float(dbox[0]), float(dbox[1]), float(dbox[2] - dbox[0]), float(dbox[3] - dbox[1])],
        }
        if with_masks:
            item["drone_segmentation"] = rle_of(dmask)
        items.append(item)
    path = root / "verified_triplets.json"
    path.write_text(json.dumps(items))
    return path
