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

* ``"eval"`` (default; the paper-test ``EvalDataset``): OpenCV read + ``INTER_LINEAR`` resize,
  camera position clipped to [0, 1], a missing camera position gives (0, 0) with ``has_pose = False``,
  box prompt = the record's pixel box clamped. Rotation (``build_gt_rotation_matrix``): from
  ``relative_yaw`` / ``relative_pitch`` (default 90° ground / 45° drone, ``'drone'`` matched case-blind)
  / ``relative_roll`` (default 0); without ``relative_yaw``, the legacy ``rotation`` alone as
  ``Rz(yaw)`` (yaw rounded to float32 radians, pitch = roll = 0); without either, the identity
  (``has_rotation = False``).
* ``"crossview"`` (the training / validation ``CrossViewDataset``): PIL read + ``BILINEAR`` resize,
  query coordinates scaled in float64 (stored float32), camera position not clipped, a missing camera
  position is the raw-satellite centre (``raw_satellite_size / 2``) transformed like a real one and
  supervised (``has_pose = True``; the official criterion has no "no pose"), box prompt = the
  clipped box converted back to pixels, training-crop arithmetic of ``_crop_satellite``. Rotation:
  ``relative_yaw`` / ``relative_pitch`` (default 90° / 45°) / ``relative_roll`` (default 0). The
  official loader requires ``relative_yaw``; here the legacy ``rotation`` stands in for it (with the
  same pitch / roll defaults), and a record with neither gets yaw 0 and ``has_rotation = False``.

``missing_camera`` (``default_centre`` | ``unsupervised``) overrides the style's missing-camera rule.
Satellite coordinates are scaled in float32 in both styles, and the target box is clipped to the
image ([0, S]) and normalised to cxcywh with the official order and precision
(``transforms.clip_xywh_to_cxcywh``). A ``null`` ``camera_position`` / ``rotation`` counts as absent.
All records are validated when the dataset is built (``gageo.data.validation``); workers never see a
bad record. Besides the per-field checks, a ``camera_position`` may lie outside its reference image (the
``crossview`` style keeps it unclipped) but not more than ``CAMERA_RANGE`` image sizes away, and the
angles (``relative_*``, ``rotation``) must lie within ``ANGLE_LIMIT_DEG``: values beyond are broken
records, not poses. With ``image_check="none"`` the checks that need an image size run when a sample is
first loaded (a ``DataError`` naming the file, the record and the field). An image that fails at load
time is reported the same way. Record keys outside ``CMALOC_FIELDS`` are counted per file and reported
(``unknown_fields``: ``warn`` | ``error``; see ``validation.unknown_field_report``).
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
    rotation_from_radians,
)
from gageo.data.validation import (
    ImageInfoCache,
    RecordChecker,
    RecordProblem,
    open_store,
    resolve_bad_records,
    unknown_field_report,
)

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
MISSING_CAMERA = ("default_centre", "unsupervised")
OFFICIAL_MISSING_CAMERA = {"crossview": "default_centre", "eval": "unsupervised"}
DEFAULT_PITCH_DEG = {"g2s": 90.0, "d2s": 45.0}
# Every record key the reader knows (research/datasets_metrics.md §1.3). Read: city, mono_filename,
# sat_filename (or sate_filename, accepted by the official eval code), mono_point, mono_bbox,
# mono_segmentation, sate_bbox, sate_segmentation, camera_position, relative_yaw / _pitch / _roll,
# rotation (legacy yaw), task_type, size_category, shape_category. Checked but unused: sate_point
# (present in the release, not read by the official loader). Other keys are "unknown fields".
CMALOC_FIELDS: frozenset[str] = frozenset({
    "city", "mono_filename", "sat_filename", "sate_filename",
    "mono_point", "mono_bbox", "mono_segmentation",
    "sate_point", "sate_bbox", "sate_segmentation",
    "camera_position", "relative_yaw", "relative_pitch", "relative_roll", "rotation",
    "task_type", "size_category", "shape_category",
})
CAMERA_RANGE = 100.0  # a camera may lie at most this many reference-image sizes outside the image
ANGLE_LIMIT_DEG = 720.0  # |angle| beyond two turns is a broken record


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


def split_json_file(root: Path, split: str, json_file: str | Path | None = None) -> Path:
    """The annotation file of ``split`` (``json_file`` overrides it: a path, or a name in ``root/json``)."""
    root = Path(root)
    if json_file is None:
        if split not in SPLIT_FILES:
            raise ValueError(f"split must be one of {sorted(SPLIT_FILES)} (or pass json_file), got {split!r}")
        json_file = root / "json" / SPLIT_FILES[split]
    json_file = Path(json_file)
    if not json_file.is_absolute() and not json_file.is_file():
        json_file = root / "json" / json_file
    return json_file


def referenced_images(records: list, reference_folder: str) -> list[str]:
    """Image paths relative to the image root that ``records`` name, in order, without repeats:
    ``<city>/mono/<mono_filename>`` and ``<city>/<reference_folder>/<sat_filename>``. Malformed
    records contribute what they can (the record checks report them)."""
    paths: dict[str, None] = {}
    for record in records:
        if not isinstance(record, dict) or not isinstance(record.get("city"), str) or not record["city"]:
            continue
        city = record["city"]
        mono = record.get("mono_filename")
        sat = record["sat_filename"] if "sat_filename" in record else record.get("sate_filename")
        if isinstance(mono, str) and mono:
            paths[f"{city}/mono/{mono}"] = None
        if isinstance(sat, str) and sat:
            paths[f"{city}/{reference_folder}/{sat}"] = None
    return list(paths)


def check_split_images(
    root: str | Path,
    split: str,
    crop: str | None = None,
    image_check: str = "header",
    image_check_cache: object = True,
    image_check_threads: int | None = None,
    json_file: str | Path | None = None,
    data_root: str | Path | None = None,
) -> ImageInfoCache | None:
    """Check (and cache) the images one split names, without validating its records.

    What ``GeoLocDataModule.prepare_data`` runs once (local rank 0) so that every rank's
    ``CMALocDataset`` then finds the results in the image-check cache. ``crop`` as in
    ``CMALocDataset`` (``random`` reads ``sate``, else ``crop_sate``). None (nothing done) when the
    split has no annotation file or ``image_check`` is ``none``; the dataset reports those itself.
    """
    crop = crop if crop is not None else ("random" if split == "train" else "none")
    if crop not in CROPS:
        raise ValueError(f"crop must be one of {CROPS}, got {crop!r}")
    root = Path(root)
    path = split_json_file(root, split, json_file)
    if image_check == "none" or not path.is_file():
        return None
    data_root = Path(data_root) if data_root is not None else root / "urban"
    cache = ImageInfoCache(image_check, store=open_store(image_check_cache, root), threads=image_check_threads)
    folder = "sate" if crop == "random" else "crop_sate"
    cache.check_all((data_root / p for p in referenced_images(load_json_records(path), folder)), desc=f"{split} images")
    cache.release()
    return cache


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
    yaw_deg: float | None  # relative_yaw, else the legacy ``rotation``; None when neither
    pitch_deg: float  # resolved per style (see ``CMALocDataset._parse``)
    roll_deg: float
    task_type: str
    size_category: str | None
    shape_category: str | None
    legacy_yaw: bool = False  # yaw_deg came from the legacy ``rotation`` field
    sizes_checked: bool = True  # False: image_check="none", the size checks run at first load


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
            ``style`` (``crossview`` -> ``default_centre``, ``eval`` -> ``unsupervised``).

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
        self.library = "pil" if style == "crossview" else "cv2"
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
        bad = resolve_bad_records(problems, len(raw), on_bad_record, str(self.json_file))
        self.skipped: list[RecordProblem] = problems  # empty unless on_bad_record="skip"
        self.num_records_in_file = len(raw)
        self.records: list[CMALocRecord] = [
            r for r in parsed if r.index not in bad and (self.view_subset == "all" or r.setup == self.view_subset)
        ]
        self.image_cache.release()  # saves late entries; no store / memo pickled into loader workers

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
        mono_point, mono_bbox, mono_rle, sate_bbox, sate_rle, camera = self._geometry(check, query_size, reference_size)
        check.vector("sate_point", 2, required=False)  # unused by the loader; only checked for sanity
        yaw = self._angle(check, "relative_yaw")
        # legacy absolute yaw, read only without relative_yaw (and null = absent), as the official eval does
        legacy = "relative_yaw" not in check.record and check.record.get("rotation") is not None
        if legacy:
            yaw = self._angle(check, "rotation")
        pitch = self._angle(check, "relative_pitch")
        roll = self._angle(check, "relative_roll")
        for name in ("task_type", "size_category", "shape_category"):
            check.optional_string(name)
        if check.problems:
            return None, check.problems
        setup = setup_of(mono_name)
        rec = check.record
        if self.style == "eval" and (legacy or yaw is None):
            # EvalDataset (build_gt_rotation_matrix): a legacy yaw alone gives Rz(yaw) (pitch = roll = 0,
            # relative_pitch / relative_roll ignored); no yaw at all gives the identity (has_rotation False)
            pitch, roll = 0.0, 0.0
        elif pitch is None:
            # default pitch 45 deg (drone) / 90 deg (ground); the official eval tests 'drone' case-blind,
            # CrossViewDataset case-sensitively (= ``setup_of``)
            drone = "drone" in mono_name.lower() if self.style == "eval" else setup == "d2s"
            pitch = DEFAULT_PITCH_DEG["d2s" if drone else "g2s"]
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
                pitch_deg=pitch,
                roll_deg=roll if roll is not None else 0.0,
                task_type=str(rec.get("task_type", "drone" if setup == "d2s" else "ground")),
                size_category=rec.get("size_category"),
                shape_category=rec.get("shape_category"),
                legacy_yaw=legacy,
                sizes_checked=query_size is not None and reference_size is not None,
            ),
            [],
        )

    def _geometry(
        self, check: RecordChecker, query_size: tuple[int, int] | None, reference_size: tuple[int, int] | None
    ) -> tuple:
        """The checks that need the image sizes (None: skipped): (mono_point, mono_bbox, mono_segmentation,
        sate_bbox, sate_segmentation, camera_position); a bad field gives None and a problem in ``check``."""
        if reference_size is not None and self.crop == "random" and min(reference_size) < self.crop_size:
            check.add(
                "sat_filename",
                "reference too small",
                f"raw satellite {reference_size[0]}x{reference_size[1]} is smaller than crop_size {self.crop_size}",
            )
        mono_point = check.point("mono_point", query_size)
        mono_bbox = check.box_xywh("mono_bbox", query_size, self.box_tolerance)
        mono_rle = check.rle("mono_segmentation", query_size)
        sate_bbox = check.box_xywh("sate_bbox", reference_size, self.box_tolerance)
        sate_rle = check.rle("sate_segmentation", reference_size)
        # "camera_position": null counts as absent (the paper-test loader's rule)
        camera = None if check.record.get("camera_position") is None else check.vector("camera_position", 2)
        if camera is not None and reference_size is not None:
            width, height = reference_size
            if not (abs(camera[0] - width / 2) <= CAMERA_RANGE * width and abs(camera[1] - height / 2) <= CAMERA_RANGE * height):
                check.add(
                    "camera_position",
                    "camera far outside image",
                    f"camera {camera.tolist()} is more than {CAMERA_RANGE:g} image sizes outside the "
                    f"{width}x{height} reference image",
                )
                camera = None
        return mono_point, mono_bbox, mono_rle, sate_bbox, sate_rle, camera

    @staticmethod
    def _angle(check: RecordChecker, name: str) -> float | None:
        """A finite angle in degrees within +-``ANGLE_LIMIT_DEG`` (None when absent or bad)."""
        value = check.number(name)
        if value is not None and abs(value) > ANGLE_LIMIT_DEG:
            check.add(name, "angle out of range", f"angle {value!r} deg is beyond +-{ANGLE_LIMIT_DEG:g} deg")
            return None
        return value

    def _late_checks(self, rec: CMALocRecord) -> None:
        """``image_check="none"``: the size-dependent checks of ``_geometry``, on the first use of a record,
        with the sizes read from the image headers; raises ``DataError`` naming file, record and field."""
        if rec.sizes_checked:
            return
        for field, read in (("mono_filename", self.query_size), ("sat_filename", self.reference_size)):
            try:
                read(rec)
            except DataError as exc:
                raise self._record_error(rec, field, exc) from exc
        values = {
            "mono_point": rec.mono_point.tolist(), "mono_bbox": rec.mono_bbox.tolist(),
            "mono_segmentation": rec.mono_segmentation, "sate_bbox": rec.sate_bbox.tolist(),
            "sate_segmentation": rec.sate_segmentation,
            "camera_position": None if rec.camera_position is None else rec.camera_position.tolist(),
        }
        check = RecordChecker(str(self.json_file), rec.index, values)
        self._geometry(check, rec.query_size, rec.reference_size)
        if check.problems:
            raise DataError(
                "; ".join(str(p) for p in check.problems) + " (found at load time: image_check='none' defers "
                "the checks that need image sizes; image_check='header' finds such records at set-up)"
            )
        rec.sizes_checked = True

    def _record_error(self, rec: CMALocRecord, field: str, exc: Exception) -> DataError:
        return DataError(f"{self.json_file}: record {rec.index}: field '{field}': {exc}")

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
        """The camera in reference pixels, float32 like the official loaders read it: the record's; else,
        with ``missing_camera="default_centre"``, the raw-satellite centre; else None (unknown)."""
        if rec.camera_position is not None:
            return np.asarray(rec.camera_position, dtype=np.float32)
        if self.missing_camera == "default_centre":
            half = self.raw_satellite_size / 2
            return np.array([half, half], dtype=np.float32)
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

        Uniform over the integer offsets whose ``crop_size`` window contains the target box and the
        camera (the record's, or the default centre with ``missing_camera="default_centre"``); when no
        window can hold both on an axis, the window centred on their union there, clamped to the image.

        * ``crossview`` (official ``CrossViewDataset._crop_satellite``): the box edges (``x + w`` a
          float32 sum) and the camera in float32, **not clipped** to the image, so a box reaching past an
          image edge always takes the fallback on that axis; the fallback offset is ``int()`` (towards
          zero) of the float32 ``(lo + hi) / 2 - crop / 2``, then clamped to ``[0, W - crop]``.
        * ``eval`` (no official training crop): the box and camera clipped to the image first, and the
          fallback rounded to the nearest offset.
        """
        width, height = self.reference_size(rec)
        size = self.crop_size
        if self.style == "crossview":
            bx, by, bw, bh = np.asarray(rec.sate_bbox).astype(np.float32)
            x1, y1, x2, y2 = bx, by, bx + bw, by + bh
            camera = self._camera_px(rec)
        else:
            box = rec.sate_bbox
            x1, y1 = max(box[0], 0.0), max(box[1], 0.0)
            x2, y2 = min(box[0] + box[2], width), min(box[1] + box[3], height)
            camera = rec.camera_position if rec.camera_position is not None else self._camera_px(rec)
            if camera is not None:
                camera = (min(max(camera[0], 0.0), width), min(max(camera[1], 0.0), height))
        if camera is not None:
            x1, y1, x2, y2 = min(x1, camera[0]), min(y1, camera[1]), max(x2, camera[0]), max(y2, camera[1])
        offsets = []
        for lo_edge, hi_edge, extent in ((x1, x2, width), (y1, y2, height)):
            lo = max(0, int(np.ceil(hi_edge)) - size)
            hi = min(extent - size, int(np.floor(lo_edge)))
            if lo <= hi:
                offsets.append(int(torch.randint(lo, hi + 1, (1,), generator=generator)))
            elif self.style == "crossview":  # float32 arithmetic (NEP 50), truncated towards zero
                offsets.append(max(0, min(extent - size, int((lo_edge + hi_edge) / 2 - size / 2))))
            else:
                centred = int(round((lo_edge + hi_edge) / 2 - size / 2))
                offsets.append(min(max(centred, 0), extent - size))
        return offsets[0], offsets[1]

    def target_box(self, index: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """The normalised cxcywh target box of a sample without reading any image (for statistics)."""
        rec = self.records[index]
        self._late_checks(rec)
        return torch.from_numpy(self._reference_geometry(rec, generator)[0])

    def _reference_geometry(
        self, rec: CMALocRecord, generator: torch.Generator | None
    ) -> tuple[np.ndarray, np.ndarray, tuple[int, int] | None]:
        """(target box cxcywh, camera position normalised, crop offset or None).

        Arithmetic of the official loaders, step by step: a training window (``CrossViewDataset.
        _crop_satellite``) shifts the float32 box by the offset in float64 and scales it in float64
        (S / crop_size, exactly 1 for the official crop = S), and shifts / scales the float32 camera in
        float32; a pre-cropped reference (``_resize_satellite_eval`` and ``EvalDataset``, alike) is scaled
        by float32 factors S / W, S / H. The box is then clipped and normalised
        (``transforms.clip_xywh_to_cxcywh``), the camera divided by S in float32 (clipped to [0, 1] in
        the ``eval`` style only).
        """
        size = self.image_size
        camera = self._camera_px(rec)
        box32 = np.asarray(rec.sate_bbox).astype(np.float32)
        if self.crop == "random":
            x0, y0 = self.crop_window(rec, generator)
            scale = size / self.crop_size
            box = clip_xywh_to_cxcywh((box32 - np.array([x0, y0, 0.0, 0.0])) * scale, size)
            if camera is not None:
                camera = (camera - np.array([x0, y0], dtype=np.float32)) * np.float32(scale)
            offset: tuple[int, int] | None = (x0, y0)
        else:
            width, height = self.reference_size(rec)
            factors = np.array([size / width, size / height], dtype=np.float32)
            box = clip_xywh_to_cxcywh(box32 * np.tile(factors, 2), size)
            if camera is not None:
                camera = camera * factors
            offset = None
        if camera is None:
            position = np.zeros(2, dtype=np.float32)
        else:
            position = (camera / np.float32(size)).astype(np.float32)
            if self.style == "eval":
                position = np.clip(position, 0.0, 1.0).astype(np.float32)
        return box, position, offset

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

    def _rotation(self, rec: CMALocRecord) -> torch.Tensor:
        """``Rz(yaw) Ry(pitch) Rx(roll)`` of the record (angles resolved per style in ``_parse``).

        ``eval`` (``build_gt_rotation_matrix``): a legacy yaw is converted to radians and rounded to
        float32 before the matrix is built; without any yaw the matrix is the identity. ``crossview``:
        the degrees as read (a missing yaw gives yaw 0 with the default pitch; ``has_rotation`` False).
        """
        if self.style == "eval":
            if rec.yaw_deg is None:
                return torch.eye(3, dtype=torch.float32)
            if rec.legacy_yaw:
                return rotation_from_radians(float(np.float32(np.deg2rad(rec.yaw_deg))), 0.0, 0.0)
        yaw = rec.yaw_deg if rec.yaw_deg is not None else 0.0
        return rotation_from_degrees(yaw, rec.pitch_deg, rec.roll_deg)

    def __getitem__(self, index: int) -> dict:
        rec = self.records[index]
        size = self.image_size
        self._late_checks(rec)

        query = self._load(rec, "mono_filename", rec.query_file, rec.query_size)
        q_height, q_width = query.shape[:2]
        qsx, qsy = size / q_width, size / q_height
        prompt_point = torch.from_numpy(self._scale(rec.mono_point, qsx, qsy))
        mono_box_px = self._scale(rec.mono_bbox, qsx, qsy)
        if self.style == "crossview":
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
