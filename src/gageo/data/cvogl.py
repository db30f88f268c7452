"""CVOGL / CVOGL-Seg reader for zero-shot evaluation, with the panorama -> pinhole conversion.

Layout (DetGeo; ``research/datasets_metrics.md`` §2.1-2.4): ``<root>/<subset>/<subset>_<split>.pth``
(a ``torch.load``-able list of 8-tuples ``(id, query_name, sat_name, _, click_xy, bbox_xyxy, polygon,
class_name)``), ``<root>/<subset>/{query,satellite}/``; subsets ``CVOGL_DroneAerial`` (256² drone
queries, ``d2s``) and ``CVOGL_SVI`` (256x512 equirectangular street-view panoramas, ``g2s``); satellites
are 1024², boxes are xyxy in 1024-px coordinates. CVOGL-Seg masks live in
``<seg_root>/<subset>/mask-satellite/<sat_stem>--bbox(x1,y1,x2,y2).jpg`` (grayscale, foreground > 127);
the mask of a record is the one of its satellite whose file-name box has the highest IoU with the
record's box, or the filled record box when there is none (``meta`` marks it).

As GAGeo's CVOGL-Seg evaluator does, a panorama query becomes a 90° field-of-view pinhole view at
pitch 0: headings -135°, -45°, 45°, 135° are tried in this order and the first whose image contains
the click is kept; otherwise the heading of the click's longitude; if even that fails (click beyond
±45° latitude) the click is put at the image centre. Panorama pixel (u, v) has longitude
u/W·2π − π and latitude π/2 − v/H·π. The click is re-projected into the view. A drone query is
resized to S with its click scaled. The satellite is resized to S, the box scaled by S/1024. Only the
point prompt exists (``prompt_types = ("point",)``): samples carry ``prompt_point`` and no box / mask
prompt; there is no pose ground truth (``has_pose`` / ``has_rotation`` False). ``size_category`` and
``shape_category`` follow GAGeo's CVOGL-Seg rule (mask area / image area < 0.05 small, < 0.20 medium;
mask area / tight-box area >= 0.70 regular).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from gageo.data.transforms import (
    DataError,
    filled_box_mask,
    image_to_tensor,
    load_rgb,
    mask_to_tensor,
    resize_mask,
    resize_rgb,
    xyxy_to_cxcywh_normalised,
)
from gageo.data.validation import ImageInfoCache, RecordChecker, RecordProblem, resolve_bad_records
from gageo.weights.errors import WeightsError
from gageo.weights.reader import load_torch_file

SUBSETS = {"CVOGL_DroneAerial": "d2s", "CVOGL_SVI": "g2s"}
PANORAMA_HEADINGS_DEG = (-135.0, -45.0, 45.0, 135.0)
_MASK_NAME = re.compile(r"^(?P<stem>.+)--bbox\((?P<box>[^)]*)\)$")


# ---------------------------------------------------------------------- panorama geometry
def panorama_pixel_to_direction(u: float, v: float, width: int, height: int) -> np.ndarray:
    """Unit direction (x right, y up, z forward at longitude 0) of equirectangular pixel (u, v)."""
    lon = u / width * 2 * math.pi - math.pi
    lat = math.pi / 2 - v / height * math.pi
    return np.array([math.cos(lat) * math.sin(lon), math.sin(lat), math.cos(lat) * math.cos(lon)])


def direction_to_lonlat(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Longitude / latitude (radians) of direction vectors ``[..., 3]``."""
    x, y, z = direction[..., 0], direction[..., 1], direction[..., 2]
    return np.arctan2(x, z), np.arctan2(y, np.hypot(x, z))


def pinhole_focal(size: int, fov_deg: float) -> float:
    return (size / 2) / math.tan(math.radians(fov_deg) / 2)


def pinhole_directions(size: int, fov_deg: float, heading_deg: float) -> np.ndarray:
    """World directions ``[size, size, 3]`` of a level pinhole's pixel centres looking at ``heading``."""
    focal = pinhole_focal(size, fov_deg)
    coords = np.arange(size, dtype=np.float64) - (size - 1) / 2
    x = np.broadcast_to(coords[None, :] / focal, (size, size))
    y = np.broadcast_to(-coords[:, None] / focal, (size, size))
    z = np.ones((size, size))
    h = math.radians(heading_deg)
    world = np.stack([x * math.cos(h) + z * math.sin(h), y, -x * math.sin(h) + z * math.cos(h)], axis=-1)
    return world / np.linalg.norm(world, axis=-1, keepdims=True)


def project_direction(direction: np.ndarray, size: int, fov_deg: float, heading_deg: float) -> np.ndarray | None:
    """Pixel (x, y) of a world direction in the pinhole view, or None when it is behind the camera."""
    h = math.radians(heading_deg)
    x = direction[0] * math.cos(h) - direction[2] * math.sin(h)
    z = direction[0] * math.sin(h) + direction[2] * math.cos(h)
    if z <= 1e-9:
        return None
    focal = pinhole_focal(size, fov_deg)
    centre = (size - 1) / 2
    return np.array([focal * x / z + centre, -focal * direction[1] / z + centre])


def panorama_to_pinhole(
    panorama: np.ndarray, heading_deg: float, size: int, fov_deg: float = 90.0
) -> np.ndarray:
    """Render a level pinhole view (uint8 RGB ``[size, size, 3]``) from an equirectangular panorama."""
    height, width = panorama.shape[:2]
    lon, lat = direction_to_lonlat(pinhole_directions(size, fov_deg, heading_deg))
    map_x = ((lon + math.pi) / (2 * math.pi) * width).astype(np.float32)
    map_y = ((math.pi / 2 - lat) / math.pi * height).astype(np.float32)
    # longitude wraps around; cv2 has no per-axis wrap, latitude stays inside for a level 90° view
    return cv2.remap(panorama, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)


def choose_heading(
    click_uv: tuple[float, float], width: int, height: int, size: int, fov_deg: float = 90.0
) -> tuple[float, np.ndarray, str]:
    """Official heading choice: (heading in degrees, click in the view, how it was chosen)."""
    direction = panorama_pixel_to_direction(click_uv[0], click_uv[1], width, height)

    def inside(point: np.ndarray | None) -> bool:
        return point is not None and 0 <= point[0] <= size - 1 and 0 <= point[1] <= size - 1

    for heading in PANORAMA_HEADINGS_DEG:
        point = project_direction(direction, size, fov_deg, heading)
        if inside(point):
            return heading, point, "fixed"
    heading = math.degrees(click_uv[0] / width * 2 * math.pi - math.pi)
    point = project_direction(direction, size, fov_deg, heading)
    if inside(point):
        return heading, point, "click_longitude"
    return heading, np.array([(size - 1) / 2, (size - 1) / 2]), "centre"


# ---------------------------------------------------------------------- masks
def parse_mask_name(name: str) -> tuple[str, np.ndarray] | None:
    """``<sat_stem>--bbox(x1,y1,x2,y2).jpg`` -> (sat_stem, box xyxy) or None."""
    match = _MASK_NAME.match(Path(name).stem)
    if match is None:
        return None
    try:
        box = np.array([float(v) for v in match.group("box").split(",")], dtype=np.float64)
    except ValueError:
        return None
    return (match.group("stem"), box) if box.shape == (4,) else None


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    inter_w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    inter_h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = inter_w * inter_h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def size_and_shape_category(mask: np.ndarray) -> tuple[str, str]:
    """GAGeo's CVOGL-Seg grouping from a {0,1} mask."""
    area = float(mask.sum())
    ratio = area / mask.size
    size = "small" if ratio < 0.05 else "medium" if ratio < 0.20 else "large"
    if area == 0:
        return size, "irregular"
    rows, cols = np.nonzero(mask)
    tight = float((rows.max() - rows.min() + 1) * (cols.max() - cols.min() + 1))
    return size, "regular" if area / tight >= 0.70 else "irregular"


def _plain(value: object) -> object:
    """Tuples / numpy arrays / numpy scalars of a record field -> plain Python lists and numbers."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


@dataclass
class CVOGLRecord:
    index: int
    record_id: str
    query_name: str
    sat_name: str
    click: np.ndarray  # (x, y) query pixels
    bbox: np.ndarray  # xyxy, bbox_reference_size pixels
    class_name: str
    mask_file: Path | None


@dataclass(frozen=True)
class CVOGLSettings:
    """The zero-shot CVOGL loaders a data module adds to its test loaders (``data.cvogl``): every
    (subset, split) of ``subsets`` x ``splits``, read from ``root`` (None: the data module's root), with
    CVOGL-Seg masks from ``seg_root`` (None: the sibling ``CVOGL-Seg`` folder when it exists, else filled
    boxes), pinhole views of ``fov_deg``; ``trust_pickle`` as in ``CVOGLDataset``."""

    subsets: tuple[str, ...] = tuple(SUBSETS)
    splits: tuple[str, ...] = ("test",)
    root: Path | None = None
    seg_root: Path | None = None
    fov_deg: float = 90.0
    trust_pickle: bool = False

    @classmethod
    def from_any(cls, settings: CVOGLSettings | Mapping[str, Any] | None) -> CVOGLSettings | None:
        """Settings from a mapping (the free-form ``data.cvogl`` node; unknown keys are an error), a
        settings object (returned as is) or None (no CVOGL loaders)."""
        if settings is None or isinstance(settings, cls):
            return settings
        known = sorted(f.name for f in fields(cls))
        unknown = sorted(set(settings) - set(known))
        if unknown:
            raise ValueError(f"unknown cvogl setting(s) {unknown}; known: {known}")
        get = settings.get
        return cls(
            subsets=tuple(SUBSETS) if get("subsets") is None else tuple(get("subsets")),
            splits=("test",) if get("splits") is None else tuple(get("splits")),
            root=Path(get("root")) if get("root") else None,
            seg_root=Path(get("seg_root")) if get("seg_root") is not None else None,
            fov_deg=float(get("fov_deg", 90.0)),
            trust_pickle=bool(get("trust_pickle", False)),
        )

    def roots(self, default_root: str | Path) -> tuple[Path, Path | None]:
        """(CVOGL folder, CVOGL-Seg folder or None) with the defaults resolved against ``default_root``."""
        root = Path(self.root or default_root)
        seg_root = self.seg_root
        if seg_root is None and (root.parent / "CVOGL-Seg").is_dir():
            seg_root = root.parent / "CVOGL-Seg"
        return root, seg_root


class CVOGLDataset(Dataset):
    """One CVOGL subset / split as samples for zero-shot evaluation (point prompt only).

    Args:
        root: CVOGL folder holding ``CVOGL_DroneAerial/`` and ``CVOGL_SVI/``.
        subset: ``CVOGL_DroneAerial`` | ``CVOGL_SVI``.
        split: ``train`` | ``val`` | ``test`` (the ``.pth`` list).
        image_size: model resolution S (pinhole views are rendered at S directly).
        seg_root: CVOGL-Seg folder (masks); None = no masks (filled boxes).
        fov_deg: pinhole field of view (official 90).
        bbox_reference_size: the pixel frame of the record boxes (official 1024).
        resize_library: ``cv2`` (default) | ``pil``.
        on_bad_record, image_check: as in ``CMALocDataset``.
        trust_pickle: read the ``.pth`` with full unpickling (only for files you trust) when it holds
            more than plain Python containers; default False (``torch.load(weights_only=True)``).
    """

    prompt_types: tuple[str, ...] = ("point",)

    def __init__(
        self,
        root: str | Path,
        subset: str = "CVOGL_SVI",
        split: str = "test",
        image_size: int = 112,
        seg_root: str | Path | None = None,
        fov_deg: float = 90.0,
        bbox_reference_size: int = 1024,
        resize_library: str = "cv2",
        on_bad_record: str = "raise",
        image_check: str = "decode",
        box_tolerance: float = 0.1,
        trust_pickle: bool = False,
    ) -> None:
        if subset not in SUBSETS:
            raise ValueError(f"subset must be one of {sorted(SUBSETS)}, got {subset!r}")
        self.root = Path(root)
        self.subset = subset
        self.split = split
        self.setup = SUBSETS[subset]
        self.panorama = self.setup == "g2s"
        self.image_size = int(image_size)
        self.fov_deg = float(fov_deg)
        self.bbox_reference_size = int(bbox_reference_size)
        self.library = resize_library
        self.folder = self.root / subset
        self.records_file = self.folder / f"{subset}_{split}.pth"
        self.mask_folder = Path(seg_root) / subset / "mask-satellite" if seg_root is not None else None
        self.trust_pickle = bool(trust_pickle)
        raw = self._load_records()
        self.num_records_in_file = len(raw)
        self.unknown_fields_found: dict[str, dict] = {}  # 8-tuples: no named fields to misspell
        masks = self._index_masks()
        cache = ImageInfoCache(image_check)
        problems: list[RecordProblem] = []
        parsed: list[CVOGLRecord] = []
        for index, item in enumerate(raw):
            rec, record_problems = self._parse(index, item, cache, masks, box_tolerance)
            problems.extend(record_problems)
            if rec is not None and not record_problems:
                parsed.append(rec)
        bad = resolve_bad_records(problems, len(raw), on_bad_record, str(self.records_file))
        self.skipped = problems
        self.records = [r for r in parsed if r.index not in bad]

    def _load_records(self) -> list:
        if not self.records_file.is_file():
            raise DataError(f"CVOGL record file not found: {self.records_file}")
        try:
            # through the project's one torch reader: plain Python containers only unless the user opts in
            # (unpickling can run arbitrary code)
            records = load_torch_file(self.records_file, allow_pickle=self.trust_pickle)
        except WeightsError as exc:
            hint = "" if self.trust_pickle else " (if the file is trusted and holds other objects, pass trust_pickle=True)"
            raise DataError(f"cannot read CVOGL record file {self.records_file}: {exc}{hint}") from exc
        if not isinstance(records, (list, tuple)):
            raise DataError(f"{self.records_file}: expected a list of records, got {type(records).__name__}")
        return list(records)

    def _index_masks(self) -> dict[str, list[tuple[np.ndarray, Path]]]:
        if self.mask_folder is None:
            return {}
        if not self.mask_folder.is_dir():
            raise DataError(f"CVOGL-Seg mask folder not found: {self.mask_folder}")
        index: dict[str, list[tuple[np.ndarray, Path]]] = {}
        for path in sorted(self.mask_folder.iterdir()):
            parsed = parse_mask_name(path.name)
            if parsed is not None:
                index.setdefault(parsed[0], []).append((parsed[1], path))
        return index

    def _parse(self, index, item, cache, masks, tolerance) -> tuple[CVOGLRecord | None, list[RecordProblem]]:
        fields = ("id", "query_name", "sat_name", "field3", "click_xy", "bbox", "polygon", "class_name")
        check = RecordChecker(str(self.records_file), index, {})
        if not isinstance(item, (list, tuple)) or len(item) < 8:
            check.add("<record>", "type", f"expected an 8-tuple, got {type(item).__name__} of length "
                      f"{len(item) if hasattr(item, '__len__') else '?'}")
            return None, check.problems
        check.record = {name: _plain(v) for name, v in zip(fields, item)}
        query_name = check.path("query_name")  # joined below the subset folder: no '..', not absolute
        sat_name = check.path("sat_name")
        query_size = None
        if query_name:
            query_size = check.image("query_name", self.folder / "query" / query_name, cache)
        if sat_name:
            check.image("sat_name", self.folder / "satellite" / sat_name, cache)
        click = check.point("click_xy", query_size)
        bbox = check.vector("bbox", 4)
        if bbox is not None:
            ref = float(self.bbox_reference_size)
            if bbox[2] <= bbox[0] or bbox[3] <= bbox[1]:
                check.add("bbox", "non-positive box", f"box xyxy {bbox.tolist()} has non-positive size")
            elif bbox[0] < -tolerance * ref or bbox[1] < -tolerance * ref or max(bbox[2], bbox[3]) > ref * (1 + tolerance):
                check.add("bbox", "box outside image", f"box xyxy {bbox.tolist()} extends outside the "
                          f"{self.bbox_reference_size}-px frame by more than the tolerance")
        mask_file = None
        if sat_name and bbox is not None and masks:
            candidates = masks.get(Path(sat_name).stem, [])
            if candidates:
                ious = [box_iou(box, bbox) for box, _ in candidates]
                mask_file = candidates[int(np.argmax(ious))][1]
                if cache.mode != "none":
                    check.image("mask", mask_file, cache)
        if check.problems:
            return None, check.problems
        return (
            CVOGLRecord(index, str(item[0]), query_name, sat_name, click, bbox, str(item[7]), mask_file),
            [],
        )

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict:
        rec = self.records[index]
        size = self.image_size
        query = load_rgb(self.folder / "query" / rec.query_name, "cv2")
        q_height, q_width = query.shape[:2]
        if self.panorama:
            heading, click, _ = choose_heading((rec.click[0], rec.click[1]), q_width, q_height, size, self.fov_deg)
            query = panorama_to_pinhole(query, heading, size, self.fov_deg)
            point = click.astype(np.float32)
        else:
            query = resize_rgb(query, size, self.library)
            point = np.asarray(rec.click, dtype=np.float32) * np.array([size / q_width, size / q_height], dtype=np.float32)
        satellite = load_rgb(self.folder / "satellite" / rec.sat_name, "cv2")
        box_px = np.asarray(rec.bbox, dtype=np.float32) * np.float32(size / self.bbox_reference_size)
        if rec.mask_file is not None:
            gray = cv2.imread(str(rec.mask_file), cv2.IMREAD_GRAYSCALE)
            if gray is None:
                raise DataError(f"cannot decode mask {rec.mask_file}")
            mask = resize_mask((gray > 127).astype(np.uint8), size)
        else:  # no CVOGL-Seg mask for this record: the filled box (``records[i].mask_file is None``)
            mask = filled_box_mask(box_px, size, size)
        size_category, shape_category = size_and_shape_category(mask)
        return {
            "query_image": image_to_tensor(query),
            "reference_image": image_to_tensor(resize_rgb(satellite, size, self.library)),
            "prompt_point": torch.from_numpy(point),
            "target_box": torch.from_numpy(xyxy_to_cxcywh_normalised(box_px, size, clip=True)),
            "target_mask": mask_to_tensor(mask),
            "camera_position": torch.zeros(2),
            "rotation": torch.eye(3),
            "has_pose": torch.tensor(False),
            "has_rotation": torch.tensor(False),
            "has_target": torch.tensor(True),
            "setup": self.setup,
            "meta": {
                "id": f"{self.subset}/{self.split}/{rec.record_id}",
                "index": rec.index,
                "split": self.split,
                "city": self.subset,
                "query_file": f"{self.subset}/query/{rec.query_name}",
                "reference_file": f"{self.subset}/satellite/{rec.sat_name}",
                "task_type": "drone" if self.setup == "d2s" else "ground",
                "size_category": size_category,
                "shape_category": shape_category,
            },
        }
