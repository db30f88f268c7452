"""CMA-Loc reader: official JSON schema and folder layout -> validated records -> sample dicts.

Layout (``research/datasets_metrics.md`` §1.2): ``<root>/json/{train_all,val_all,test_all,unseen_test}.json``
and ``<root>/urban/<city>/{mono,sate,crop_sate}/``. SynthCity writes the same layout, so this one reader
serves both. A sample is drone-to-satellite (``d2s``) iff ``'drone'`` is in its ``mono_filename``, else
ground-to-satellite (``g2s``). Two reference modes:

* ``crop="none"`` (val / test): the pre-cropped ``crop_sate`` image, resized to S when needed;
* ``crop="random"`` (train): a random ``crop_size`` window of the raw ``sate`` image that contains both
  the target box and the camera position (official rule; on an axis where no window can hold both,
  the window is centred on their union; see ``CMALocDataset.crop_window``), resized to S when
  ``crop_size != S``.

The official code has two loaders that differ in small ways; ``style`` picks one, bit-exact
(checked against ``reference/vectors/dataset_val.*``):

* ``"official_test"`` (default; the paper-test ``EvalDataset``): OpenCV read + ``INTER_LINEAR`` resize,
  camera position clipped to [0, 1], a missing camera position gives (0, 0) with ``has_pose = False``,
  box prompt = the record's pixel box clamped. Rotation (``build_gt_rotation_matrix``): from
  ``relative_yaw`` / ``relative_pitch`` (default 90° ground / 45° drone, ``'drone'`` matched case-blind)
  / ``relative_roll`` (default 0); without ``relative_yaw``, the legacy ``rotation`` alone as
  ``Rz(yaw)`` (yaw rounded to float32 radians, pitch = roll = 0); without either, the identity
  (``has_rotation = False``).
* ``"official_train"`` (the training / validation ``CrossViewDataset``): PIL read + ``BILINEAR`` resize,
  query coordinates scaled in float64 (stored float32), camera position not clipped, a missing camera
  position is the raw-satellite centre (``raw_satellite_size / 2``) transformed like a real one and
  supervised (``has_pose = True``; the official criterion has no "no pose"), box prompt = the
  clipped box converted back to pixels, training-crop arithmetic of ``_crop_satellite``. Rotation:
  ``relative_yaw`` / ``relative_pitch`` (default 90° / 45°) / ``relative_roll`` (default 0). The
  official loader requires ``relative_yaw``; here the legacy ``rotation`` stands in for it (with the
  same pitch / roll defaults), and a record with neither gets yaw 0 and ``has_rotation = False``.

``missing_camera`` (``default_centre`` | ``unsupervised``) overrides the style's missing-camera rule.
Records are parsed and validated when the dataset is built (``gageo.data.cmaloc_records``); the reference
arithmetic is in ``gageo.data.cmaloc_geometry``. An image that fails at load time is a ``DataError``
naming the file, the record and the field.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from gageo.data.cmaloc_geometry import CMALocGeometry
from gageo.data.cmaloc_records import (
    CMALOC_FIELDS,
    CROPS,
    MISSING_CAMERA,
    OFFICIAL_MISSING_CAMERA,
    SPLIT_FILES,
    STYLES,
    VIEW_SUBSETS,
    CMALocRecord,
    CMALocRecordParser,
    check_split_images,
    load_json_records,
    referenced_images,
    split_json_file,
)
from gageo.data.prompts import box_prompt_from_cxcywh, box_prompt_from_xywh
from gageo.data.transforms import (
    DataError,
    clip_xywh_to_cxcywh,
    decode_rle,
    image_to_tensor,
    load_rgb,
    mask_to_tensor,
    resize_mask,
    resize_rgb,
)
from gageo.data.validation import (
    ImageInfoCache,
    RecordProblem,
    duplicate_records,
    open_store,
    resolve_bad_records,
    unknown_field_report,
)

# the reader's public names (the record-level ones are defined in gageo.data.cmaloc_records)
__all__ = ["CMALOC_FIELDS", "SPLIT_FILES", "CMALocDataset", "CMALocRecord", "check_split_images",
           "load_json_records", "referenced_images", "split_json_file"]


class CMALocDataset(CMALocRecordParser, CMALocGeometry, Dataset):
    """One CMA-Loc-layout split as a map-style dataset of sample dicts (``gageo.data.schema``).

    Args:
        root: folder holding ``json/`` and ``urban/``.
        split: ``train`` | ``val`` | ``test`` | ``unseen_test`` (selects ``json/<split file>``).
        image_size: model resolution S (laptop 112, paper 518).
        view_subset: ``all`` | ``d2s`` | ``g2s`` (aliases ``drone_to_satellite``, ``ground_to_satellite``).
        style: ``official_test`` (default) | ``official_train``; see the module docstring.
        crop: ``none`` (read ``crop_sate``) | ``random`` (window of ``sate``); default ``random`` for
            ``split="train"``, else ``none``.
        crop_size: window side in raw-satellite pixels for ``crop="random"`` (default: S, the official
            rule with crop = model size).
        raw_satellite_size: raw satellite side (official 1280); its centre is the camera of a record
            without one under ``missing_camera="default_centre"``.
        json_file: override the annotation file (path, or name inside ``root/json``).
        data_root: override the image root (default ``root/urban``).
        on_bad_record: ``raise`` (default) | ``skip`` (drop bad records; ``skipped`` lists why).
        unknown_fields: ``warn`` (default: one WARNING per file naming each unknown record key, its count
            and the nearest known key) | ``error`` (``DataValidationError`` naming file, record, field).
            The counts are in ``unknown_fields_found``.
        image_check: ``decode`` (default: every image fully decoded once at set-up) | ``header``
            (header + end marker, no pixel decoding; the ``cmaloc`` data config's default) | ``none``
            (see ``gageo.data.validation``).
        image_check_cache: ``True`` (default): keep check results in ``<root>/.gageo_cache/`` (or the
            user cache when the root is read-only) and reuse them for unchanged files (same size and
            mtime); a folder path: keep them there; ``False``: check every time.
        image_check_threads: threads of the image check (default: the usable CPUs, at most 8).
        box_tolerance: a box may leave its image by at most this fraction of the image size.
        missing_camera: what a record without ``camera_position`` gets. ``default_centre``: the
            raw-satellite centre (``raw_satellite_size / 2`` px each way), transformed like a real
            camera (scaled / shifted with the reference, inside the training window) and supervised
            (``has_pose`` True), as the official ``CrossViewDataset`` and its criterion do;
            ``unsupervised``: position (0, 0) with ``has_pose`` False, so the loss and metrics skip it
            (the official paper-test ``EvalDataset``). Default (None): the official behaviour of
            ``style`` (``official_train`` -> ``default_centre``, ``official_test`` -> ``unsupervised``).

    Training crops draw their offsets from torch's global RNG, which DataLoader seeds per worker (from
    its ``generator``), so they are reproducible for a fixed seed and number of workers.
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "val",
        image_size: int = 112,
        view_subset: str = "all",
        style: str = "official_test",
        crop: str | None = None,
        crop_size: int | None = None,
        raw_satellite_size: int = 1280,
        json_file: str | Path | None = None,
        data_root: str | Path | None = None,
        on_bad_record: str = "raise",
        image_check: str = "decode",
        image_check_cache: bool | str | Path | None = True,
        image_check_threads: int | None = None,
        box_tolerance: float = 0.1,
        missing_camera: str | None = None,
        unknown_fields: str = "warn",
    ) -> None:
        if view_subset not in VIEW_SUBSETS:
            raise ValueError(f"view_subset must be one of {sorted(VIEW_SUBSETS)}, got {view_subset!r}")
        if style not in STYLES:
            raise ValueError(f"style must be one of {STYLES}, got {style!r}")
        missing_camera = missing_camera if missing_camera is not None else OFFICIAL_MISSING_CAMERA[style]
        if missing_camera not in MISSING_CAMERA:
            raise ValueError(f"missing_camera must be one of {MISSING_CAMERA}, got {missing_camera!r}")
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
        self.missing_camera = missing_camera
        self.box_tolerance = float(box_tolerance)
        self.library = "pil" if style == "official_train" else "cv2"
        self.reference_folder = "sate" if crop == "random" else "crop_sate"
        self.json_file = split_json_file(self.root, split, json_file)
        self.data_root = Path(data_root) if data_root is not None else self.root / "urban"
        self.image_cache = ImageInfoCache(
            image_check,
            store=open_store(image_check_cache, self.root) if image_check != "none" else None,
            threads=image_check_threads,
        )

        raw = load_json_records(self.json_file)
        self.unknown_fields_found: dict[str, dict] = unknown_field_report(
            raw, CMALOC_FIELDS, str(self.json_file), unknown_fields, reader="CMA-Loc record"
        )
        # every image once, up front (thread pool, progress, persistent cache); _parse then reads the memo
        self.image_cache.check_all(
            (self.data_root / p for p in referenced_images(raw, self.reference_folder)), desc=f"{split} images"
        )
        parsed: list[CMALocRecord] = []
        problems: list[RecordProblem] = []
        for index, record in enumerate(raw):
            entry, record_problems = self._parse(index, record)
            problems.extend(record_problems)
            if entry is not None and not record_problems:
                parsed.append(entry)
        problems.extend(duplicate_records(raw, str(self.json_file)))  # a record listed twice counts twice
        bad = resolve_bad_records(problems, len(raw), on_bad_record, str(self.json_file))
        self.skipped: list[RecordProblem] = problems  # empty unless on_bad_record="skip"
        self.num_records_in_file = len(raw)
        self.records: list[CMALocRecord] = [
            r for r in parsed if r.index not in bad and (self.view_subset == "all" or r.setup == self.view_subset)
        ]
        self.image_cache.release()  # saves late entries; no store / memo pickled into loader workers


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


    # ------------------------------------------------------------------ samples
    def _load(self, rec: CMALocRecord, field: str, relative: str, expected: tuple[int, int] | None) -> np.ndarray:
        """The decoded image of ``rec``'s ``field``; a failure is a ``DataError`` naming file, record, field."""
        path = self.data_root / relative
        try:
            image = load_rgb(path, self.library)
        except DataError as exc:
            raise self._record_error(rec, field, exc) from exc
        if expected is not None and (image.shape[1], image.shape[0]) != tuple(expected):
            raise self._record_error(rec, field, DataError(
                f"image {path} is {image.shape[1]}x{image.shape[0]} now but was {expected[0]}x{expected[1]} "
                "when the dataset was validated"
            ))
        return image

    def __getitem__(self, index: int) -> dict:
        rec = self.records[index]
        size = self.image_size
        self._late_checks(rec)

        query = self._load(rec, "mono_filename", rec.query_file, rec.query_size)
        q_height, q_width = query.shape[:2]
        qsx, qsy = size / q_width, size / q_height
        prompt_point = torch.from_numpy(self._scale(rec.mono_point, qsx, qsy))
        mono_box_px = self._scale(rec.mono_bbox, qsx, qsy)
        if self.style == "official_train":
            prompt_box = box_prompt_from_cxcywh(clip_xywh_to_cxcywh(mono_box_px, size), size)
        else:
            prompt_box = box_prompt_from_xywh(mono_box_px, size)
        prompt_mask = mask_to_tensor(resize_mask(decode_rle(rec.mono_segmentation), size))

        reference = self._load(rec, "sat_filename", rec.reference_file, rec.reference_size)
        target_box, position, offset = self._reference_geometry(rec, generator=None)
        reference_mask = decode_rle(rec.sate_segmentation)
        if offset is not None:
            x0, y0 = offset
            window = self.crop_size
            reference = reference[y0 : y0 + window, x0 : x0 + window]
            reference_mask = reference_mask[y0 : y0 + window, x0 : x0 + window]
        reference = resize_rgb(reference, size, self.library)
        reference_mask = resize_mask(reference_mask, size)

        return {
            "query_image": image_to_tensor(resize_rgb(query, size, self.library)),
            "reference_image": image_to_tensor(reference),
            "prompt_point": prompt_point,
            "prompt_box": prompt_box,
            "prompt_mask": prompt_mask,
            "target_box": torch.from_numpy(target_box),
            "target_mask": mask_to_tensor(reference_mask),
            "camera_position": torch.from_numpy(np.asarray(position, dtype=np.float32)),
            "rotation": self._rotation(rec),
            "has_pose": torch.tensor(rec.camera_position is not None or self.missing_camera == "default_centre"),
            "has_rotation": torch.tensor(rec.yaw_deg is not None),
            # a CMA-Loc record's reference shows its target (a target-free window: gageo.data.presence)
            "has_target": torch.tensor(True),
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
