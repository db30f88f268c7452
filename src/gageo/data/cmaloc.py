"""CMA-Loc reader: official JSON schema and folder layout -> validated records -> sample dicts.

Layout (``research/datasets_metrics.md`` §1.2): ``<root>/json/{train_all,val_all,test_all,unseen_test}.json``
and ``<root>/urban/<city>/{mono,sate,crop_sate}/``. SynthCity writes the same layout, so this one reader
serves both. A sample is drone-to-satellite (``d2s``) iff ``'drone'`` is in its ``mono_filename``, else
ground-to-satellite (``g2s``). Two reference modes:

* ``crop="none"`` (val / test): the pre-cropped ``crop_sate`` image, resized to S when needed;
* ``crop="random"`` (train): a random ``crop_size`` window of the raw ``sate`` image that contains both
  the target box and the camera position (official rule; if no window can hold both, the window is
  centred on their union), resized to S when ``crop_size != S``.

The official code has two loaders that differ in small ways; ``style`` picks one, bit-exact
(checked against ``reference/vectors/dataset_val.*``):

* ``"eval"`` (default; the paper-test ``EvalDataset``): OpenCV read + ``INTER_LINEAR`` resize,
  float32 coordinate scaling, camera position clipped to [0, 1], a missing camera position gives
  (0, 0) with ``has_pose = False``, box prompt = the record's pixel box clamped;
* ``"crossview"`` (the training / validation ``CrossViewDataset``): PIL read + ``BILINEAR`` resize,
  float64 coordinate scaling (stored float32), camera position not clipped, a missing camera
  position defaults to the raw-satellite centre (``raw_satellite_size / 2``) scaled like a real one
  (``has_pose`` still says it is a default), box prompt = the clipped box converted back to pixels.

Both clip the target box to the image ([0, S]) before normalising it to cxcywh. Rotation:
``Rz(yaw) Ry(pitch) Rx(roll)`` from ``relative_yaw`` (legacy ``rotation`` as fallback), ``relative_pitch``
(default 90° ground / 45° drone) and ``relative_roll`` (default 0). All records are validated when the
dataset is built (``gageo.data.validation``); workers never see a bad record.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from gageo.data.prompts import box_prompt_from_cxcywh, box_prompt_from_xywh
from gageo.data.transforms import (
    DataError,
    clip_xywh_to_cxcywh,
    decode_rle,
    image_to_tensor,
    load_rgb,
    mask_to_tensor,
    read_image_size,
    resize_mask,
    resize_rgb,
    rotation_from_degrees,
)
from gageo.data.validation import ImageInfoCache, RecordChecker, RecordProblem, resolve_bad_records

log = logging.getLogger(__name__)

SPLIT_FILES: dict[str, str] = {
    "train": "train_all.json",
    "val": "val_all.json",
    "test": "test_all.json",
    "unseen_test": "unseen_test.json",
}
VIEW_SUBSETS: dict[str, str] = {
    "all": "all",
    "d2s": "d2s",
    "drone_to_satellite": "d2s",
    "g2s": "g2s",
    "ground_to_satellite": "g2s",
}
STYLES = ("eval", "crossview")
CROPS = ("none", "random")
DEFAULT_PITCH_DEG = {"g2s": 90.0, "d2s": 45.0}


def setup_of(mono_filename: str) -> str:
    """``d2s`` iff ``'drone'`` occurs in the query file name (official rule), else ``g2s``."""
    return "d2s" if "drone" in mono_filename else "g2s"


def load_json_records(json_path: Path) -> list:
    """The list of records of one split file, with a clear error for a missing / malformed file."""
    import json

    json_path = Path(json_path)
    if not json_path.is_file():
        raise DataError(f"annotation file not found: {json_path}")
    try:
        with open(json_path, encoding="utf-8") as handle:
            records = json.load(handle)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"annotation file {json_path} is not valid JSON: {exc}") from exc
    if not isinstance(records, list):
        raise DataError(f"annotation file {json_path}: expected a JSON list of records, got {type(records).__name__}")
    return records


@dataclass
class CMALocRecord:
    """One validated record: parsed numbers in pixels of the files' own images, plus image sizes."""

    index: int  # position in the JSON file
    city: str
    setup: str
    query_file: str  # relative to the data root (``<city>/mono/<name>``)
    reference_file: str  # relative to the data root (``<city>/<sate|crop_sate>/<name>``)
    query_size: tuple[int, int] | None  # (W, H); None when image checks are off (read lazily)
    reference_size: tuple[int, int] | None
    mono_point: np.ndarray
    mono_bbox: np.ndarray  # xywh px
    mono_segmentation: dict
    sate_bbox: np.ndarray  # xywh px
    sate_segmentation: dict
    camera_position: np.ndarray | None  # px in the reference image; None when absent
    yaw_deg: float | None
    pitch_deg: float
    roll_deg: float
    task_type: str
    size_category: str | None
    shape_category: str | None


class CMALocDataset(Dataset):
    """One CMA-Loc-layout split as a map-style dataset of sample dicts (``gageo.data.schema``).

    Args:
        root: folder holding ``json/`` and ``urban/``.
        split: ``train`` | ``val`` | ``test`` | ``unseen_test`` (selects ``json/<split file>``).
        image_size: model resolution S (laptop 112, paper 518).
        view_subset: ``all`` | ``d2s`` | ``g2s`` (aliases ``drone_to_satellite``, ``ground_to_satellite``).
        style: ``eval`` (default) | ``crossview``; see the module docstring.
        crop: ``none`` (read ``crop_sate``) | ``random`` (window of ``sate``); default ``random`` for
            ``split="train"``, else ``none``.
        crop_size: window side in raw-satellite pixels for ``crop="random"`` (default: S, the official
            rule with crop = model size).
        raw_satellite_size: raw satellite side (official 1280); its centre is the camera default in
            the ``crossview`` style.
        json_file: override the annotation file (path, or name inside ``root/json``).
        data_root: override the image root (default ``root/urban``).
        on_bad_record: ``raise`` (default) | ``skip``.
        image_check: ``decode`` (default: every image fully decoded once at set-up) | ``header``
            (size only; faster on the full CMA-Loc) | ``none``.
        box_tolerance: a box may leave its image by at most this fraction of the image size.

    Training crops draw their offsets from torch's global RNG, which DataLoader seeds per worker (from
    its ``generator``), so they are reproducible for a fixed seed and number of workers.
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "val",
        image_size: int = 112,
        view_subset: str = "all",
        style: str = "eval",
        crop: str | None = None,
        crop_size: int | None = None,
        raw_satellite_size: int = 1280,
        json_file: str | Path | None = None,
        data_root: str | Path | None = None,
        on_bad_record: str = "raise",
        image_check: str = "decode",
        box_tolerance: float = 0.1,
    ) -> None:
        if view_subset not in VIEW_SUBSETS:
            raise ValueError(f"view_subset must be one of {sorted(VIEW_SUBSETS)}, got {view_subset!r}")
        if style not in STYLES:
            raise ValueError(f"style must be one of {STYLES}, got {style!r}")
        crop = crop if crop is not None else ("random" if split == "train" else "none")
        if crop not in CROPS:
            raise ValueError(f"crop must be one of {CROPS}, got {crop!r}")
        if int(image_size) < 2:
            raise ValueError(f"image_size must be >= 2, got {image_size}")
        self.root = Path(root)
        self.split = split
        self.image_size = int(image_size)
        self.view_subset = VIEW_SUBSETS[view_subset]
        self.style = style
        self.crop = crop
        self.crop_size = int(crop_size) if crop_size is not None else self.image_size
        self.raw_satellite_size = int(raw_satellite_size)
        self.box_tolerance = float(box_tolerance)
        self.library = "pil" if style == "crossview" else "cv2"
        self.reference_folder = "sate" if crop == "random" else "crop_sate"
        if json_file is None:
            if split not in SPLIT_FILES:
                raise ValueError(f"split must be one of {sorted(SPLIT_FILES)} (or pass json_file), got {split!r}")
            json_file = self.root / "json" / SPLIT_FILES[split]
        json_file = Path(json_file)
        if not json_file.is_absolute() and not json_file.is_file():
            json_file = self.root / "json" / json_file
        self.json_file = json_file
        self.data_root = Path(data_root) if data_root is not None else self.root / "urban"
        self.image_cache = ImageInfoCache(image_check)

        raw = load_json_records(self.json_file)
        parsed: list[CMALocRecord] = []
        problems: list[RecordProblem] = []
        for index, record in enumerate(raw):
            entry, record_problems = self._parse(index, record)
            problems.extend(record_problems)
            if entry is not None and not record_problems:
                parsed.append(entry)
        bad = resolve_bad_records(problems, len(raw), on_bad_record, str(self.json_file))
        self.skipped: list[RecordProblem] = problems  # empty unless on_bad_record="skip"
        self.num_records_in_file = len(raw)
        self.records: list[CMALocRecord] = [
            r for r in parsed if r.index not in bad and (self.view_subset == "all" or r.setup == self.view_subset)
        ]

    # ------------------------------------------------------------------ parsing and validation
    def _parse(self, index: int, record: object) -> tuple[CMALocRecord | None, list[RecordProblem]]:
        check = RecordChecker(str(self.json_file), index, record)
        if check.problems:
            return None, check.problems
        city = check.string("city")
        mono_name = check.string("mono_filename")
        sat_name = check.string("sat_filename", "sate_filename")
        query_size = reference_size = None
        query_file = reference_file = ""
        if city and mono_name:
            query_file = f"{city}/mono/{mono_name}"
            query_size = check.image("mono_filename", self.data_root / query_file, self.image_cache)
        if city and sat_name:
            reference_file = f"{city}/{self.reference_folder}/{sat_name}"
            reference_size = check.image("sat_filename", self.data_root / reference_file, self.image_cache)
            if reference_size is not None and self.crop == "random" and min(reference_size) < self.crop_size:
                check.add(
                    "sat_filename",
                    "reference too small",
                    f"raw satellite {reference_size[0]}x{reference_size[1]} is smaller than crop_size "
                    f"{self.crop_size}",
                )
        mono_point = check.point("mono_point", query_size)
        mono_bbox = check.box_xywh("mono_bbox", query_size, self.box_tolerance)
        mono_rle = check.rle("mono_segmentation", query_size)
        sate_bbox = check.box_xywh("sate_bbox", reference_size, self.box_tolerance)
        sate_rle = check.rle("sate_segmentation", reference_size)
        check.vector("sate_point", 2, required=False)  # unused by the loader; only checked for sanity
        camera = check.vector("camera_position", 2, required=False)
        yaw = check.number("relative_yaw")
        if yaw is None and "relative_yaw" not in check.record:
            yaw = check.number("rotation")  # legacy absolute yaw
        pitch = check.number("relative_pitch")
        roll = check.number("relative_roll")
        if check.problems:
            return None, check.problems
        setup = setup_of(mono_name)
        rec = check.record
        return (
            CMALocRecord(
                index=index,
                city=city,
                setup=setup,
                query_file=query_file,
                reference_file=reference_file,
                query_size=query_size,
                reference_size=reference_size,
                mono_point=mono_point,
                mono_bbox=mono_bbox,
                mono_segmentation=mono_rle,
                sate_bbox=sate_bbox,
                sate_segmentation=sate_rle,
                camera_position=camera,
                yaw_deg=yaw,
                pitch_deg=pitch if pitch is not None else DEFAULT_PITCH_DEG[setup],
                roll_deg=roll if roll is not None else 0.0,
                task_type=str(rec.get("task_type", "drone" if setup == "d2s" else "ground")),
                size_category=rec.get("size_category"),
                shape_category=rec.get("shape_category"),
            ),
            [],
        )

    # ------------------------------------------------------------------ geometry
    def __len__(self) -> int:
        return len(self.records)

    def counts_by_setup(self) -> dict[str, int]:
        """Number of records per setup (``d2s`` / ``g2s``) after filtering."""
        counts = {"d2s": 0, "g2s": 0}
        for r in self.records:
            counts[r.setup] += 1
        return counts

    def indices_of_setup(self, setup: str) -> list[int]:
        return [i for i, r in enumerate(self.records) if r.setup == setup]

    def _scale(self, values: np.ndarray, sx: float, sy: float) -> np.ndarray:
        """Scale alternating x / y pixel values; float64 (crossview) or float32 (eval), stored float32."""
        values32 = np.asarray(values, dtype=np.float32)
        n = values32.shape[0] // 2
        if self.style == "crossview":
            return (values32 * np.array([sx, sy] * n)).astype(np.float32)
        return values32 * np.array([sx, sy] * n, dtype=np.float32)

    def _camera_px(self, rec: CMALocRecord) -> np.ndarray | None:
        if rec.camera_position is not None:
            return rec.camera_position
        if self.style == "crossview":
            half = self.raw_satellite_size / 2
            return np.array([half, half])
        return None

    def reference_size(self, rec: CMALocRecord) -> tuple[int, int]:
        if rec.reference_size is None:
            rec.reference_size = read_image_size(self.data_root / rec.reference_file)
        return rec.reference_size

    def query_size(self, rec: CMALocRecord) -> tuple[int, int]:
        if rec.query_size is None:
            rec.query_size = read_image_size(self.data_root / rec.query_file)
        return rec.query_size

    def crop_window(self, rec: CMALocRecord, generator: torch.Generator | None = None) -> tuple[int, int]:
        """Top-left (x0, y0) of the training window in raw-satellite pixels.

        Uniform over the integer offsets whose ``crop_size`` window contains the target box (clipped to
        the image) and the camera position (when it is known, or defaulted in the crossview style);
        when no window can hold both, the window centred on their union (clamped to the image).
        """
        width, height = self.reference_size(rec)
        size = self.crop_size
        box = rec.sate_bbox
        x1, y1 = max(box[0], 0.0), max(box[1], 0.0)
        x2, y2 = min(box[0] + box[2], width), min(box[1] + box[3], height)
        camera = self._camera_px(rec) if (rec.camera_position is not None or self.style == "crossview") else None
        if camera is not None:
            cx, cy = min(max(camera[0], 0.0), width), min(max(camera[1], 0.0), height)
            x1, y1, x2, y2 = min(x1, cx), min(y1, cy), max(x2, cx), max(y2, cy)
        offsets = []
        for lo_edge, hi_edge, extent in ((x1, x2, width), (y1, y2, height)):
            lo = max(0, int(np.ceil(hi_edge - size)))
            hi = min(extent - size, int(np.floor(lo_edge)))
            if lo <= hi:
                offsets.append(int(torch.randint(lo, hi + 1, (1,), generator=generator)))
            else:  # union larger than the window: centre it on the union
                centred = int(round((lo_edge + hi_edge) / 2 - size / 2))
                offsets.append(min(max(centred, 0), extent - size))
        return offsets[0], offsets[1]

    def target_box(self, index: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """The normalised cxcywh target box of a sample without reading any image (for statistics)."""
        rec = self.records[index]
        return torch.from_numpy(self._reference_geometry(rec, generator)[0])

    def _reference_geometry(
        self, rec: CMALocRecord, generator: torch.Generator | None
    ) -> tuple[np.ndarray, np.ndarray, tuple[int, int] | None]:
        """(target box cxcywh, camera position normalised, crop offset or None)."""
        size = self.image_size
        if self.crop == "random":
            x0, y0 = self.crop_window(rec, generator)
            window = self.crop_size
            sx = sy = size / window
            shifted_box = np.asarray(rec.sate_bbox, dtype=np.float64) - np.array([x0, y0, 0.0, 0.0])
            box = clip_xywh_to_cxcywh(self._scale(shifted_box, sx, sy), size)
            camera = self._camera_px(rec)
            if camera is None:
                position = np.zeros(2, dtype=np.float32)
            else:
                position = self._scale(np.asarray(camera) - np.array([x0, y0]), sx, sy) / np.float32(size)
                if self.style == "eval":
                    position = np.clip(position, 0.0, 1.0).astype(np.float32)
            return box, position, (x0, y0)
        width, height = self.reference_size(rec)
        sx, sy = size / width, size / height
        box = clip_xywh_to_cxcywh(self._scale(rec.sate_bbox, sx, sy), size)
        camera = self._camera_px(rec)
        if camera is None:
            position = np.zeros(2, dtype=np.float32)
        else:
            position = self._scale(camera, sx, sy) / np.float32(size)
            if self.style == "eval":
                position = np.clip(position, 0.0, 1.0).astype(np.float32)
        return box, position, None

    # ------------------------------------------------------------------ samples
    def _load(self, relative: str, expected: tuple[int, int] | None) -> np.ndarray:
        path = self.data_root / relative
        image = load_rgb(path, self.library)
        if expected is not None and (image.shape[1], image.shape[0]) != tuple(expected):
            raise DataError(
                f"image {path} is {image.shape[1]}x{image.shape[0]} now but was {expected[0]}x{expected[1]} "
                "when the dataset was validated"
            )
        return image

    def __getitem__(self, index: int) -> dict:
        rec = self.records[index]
        size = self.image_size

        query = self._load(rec.query_file, rec.query_size)
        q_height, q_width = query.shape[:2]
        qsx, qsy = size / q_width, size / q_height
        prompt_point = torch.from_numpy(self._scale(rec.mono_point, qsx, qsy))
        mono_box_px = self._scale(rec.mono_bbox, qsx, qsy)
        if self.style == "crossview":
            prompt_box = box_prompt_from_cxcywh(clip_xywh_to_cxcywh(mono_box_px, size), size)
        else:
            prompt_box = box_prompt_from_xywh(mono_box_px, size)
        prompt_mask = mask_to_tensor(resize_mask(decode_rle(rec.mono_segmentation), size))

        reference = self._load(rec.reference_file, rec.reference_size)
        target_box, position, offset = self._reference_geometry(rec, generator=None)
        reference_mask = decode_rle(rec.sate_segmentation)
        if offset is not None:
            x0, y0 = offset
            window = self.crop_size
            reference = reference[y0 : y0 + window, x0 : x0 + window]
            reference_mask = reference_mask[y0 : y0 + window, x0 : x0 + window]
        reference = resize_rgb(reference, size, self.library)
        reference_mask = resize_mask(reference_mask, size)

        yaw = rec.yaw_deg if rec.yaw_deg is not None else 0.0
        return {
            "query_image": image_to_tensor(resize_rgb(query, size, self.library)),
            "reference_image": image_to_tensor(reference),
            "prompt_point": prompt_point,
            "prompt_box": prompt_box,
            "prompt_mask": prompt_mask,
            "target_box": torch.from_numpy(target_box),
            "target_mask": mask_to_tensor(reference_mask),
            "camera_position": torch.from_numpy(np.asarray(position, dtype=np.float32)),
            "rotation": rotation_from_degrees(yaw, rec.pitch_deg, rec.roll_deg),
            "has_pose": torch.tensor(rec.camera_position is not None),
            "has_rotation": torch.tensor(rec.yaw_deg is not None),
            "setup": rec.setup,
            "meta": {
                "id": f"{self.split}/{rec.index}",  # unique: one query view can carry several targets
                "index": rec.index,
                "split": self.split,
                "city": rec.city,
                "query_file": rec.query_file,
                "reference_file": rec.reference_file,
                "task_type": rec.task_type,
                "size_category": rec.size_category,
                "shape_category": rec.shape_category,
            },
        }
