"""CMA-Loc records: the split files, the record schema and its set-up checks, parsed into ``CMALocRecord``.

``load_json_records`` / ``split_json_file`` find and read one split's JSON list; ``referenced_images`` and
``check_split_images`` name and pre-check the images it references (what ``GeoLocDataModule.prepare_data``
runs once). ``CMALocRecordParser`` (a mixin of ``CMALocDataset``) validates every record when the dataset
is built, so workers never see a bad one: besides the per-field checks of ``gageo.data.validation``, a
``camera_position`` may lie outside its reference image (the ``official_train`` style keeps it unclipped) but
not more than ``CAMERA_RANGE`` image sizes away, and the angles (``relative_*``, ``rotation``) must lie
within ``ANGLE_LIMIT_DEG``: values beyond are broken records, not poses. A ``null`` ``camera_position`` /
``rotation`` counts as absent. With ``image_check="none"`` the checks that need an image size run when a
sample is first loaded (``_late_checks``: a ``DataError`` naming the file, the record and the field).
Record keys outside ``CMALOC_FIELDS`` are counted per file and reported (``unknown_fields``: ``warn`` |
``error``; see ``gageo.data.validation.reports``). A sample is drone-to-satellite (``d2s``) iff
``'drone'`` is in its ``mono_filename`` (``setup_from_query_filename``), else ground-to-satellite (``g2s``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gageo.data.transforms import DataError
from gageo.data.validation import ImageInfoCache, RecordChecker, RecordProblem, open_store, path_escape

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
STYLES = ("official_test", "official_train")
CROPS = ("none", "random")
MISSING_CAMERA = ("default_centre", "unsupervised")
OFFICIAL_MISSING_CAMERA = {"official_train": "default_centre", "official_test": "unsupervised"}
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


def setup_from_query_filename(mono_filename: str) -> str:
    """``d2s`` iff ``'drone'`` occurs in the query file name (official rule), else ``g2s``."""
    return "d2s" if "drone" in mono_filename else "g2s"


def load_json_records(json_path: Path) -> list:
    """The list of records of one split file, with a clear error for a missing / malformed file."""
    import json

    json_path = Path(json_path)
    if not json_path.is_file():
        root = json_path.parent.parent if json_path.parent.name == "json" else json_path.parent
        where = (f"the data folder {root} does not exist" if not root.exists() else
                 f"{root} is not a complete CMA-Loc folder (json/<split>.json + urban/)")
        raise DataError(f"annotation file not found: {json_path} ({where}; data.root names the folder)")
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
        if path_escape(city):
            continue  # never opened: the record check refuses it, naming the record
        if isinstance(mono, str) and mono and not path_escape(mono):
            paths[f"{city}/mono/{mono}"] = None
        if isinstance(sat, str) and sat and not path_escape(sat):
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



class CMALocRecordParser:
    """Record parsing and validation of ``CMALocDataset`` (a mixin: it reads the dataset's ``json_file``,
    ``data_root``, ``reference_folder``, ``style``, ``crop``, ``crop_size``, ``box_tolerance`` and
    ``image_cache``, and its ``query_size`` / ``reference_size`` for the late checks)."""

    def _parse(self, index: int, record: object) -> tuple[CMALocRecord | None, list[RecordProblem]]:
        check = RecordChecker(str(self.json_file), index, record)
        if check.problems:
            return None, check.problems
        # path parts joined below the data root: an absolute one or a '..' would read outside it
        city = check.path("city")
        mono_name = check.path("mono_filename")
        sat_name = check.path("sat_filename", "sate_filename")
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
        setup = setup_from_query_filename(mono_name)
        rec = check.record
        if self.style == "official_test" and (legacy or yaw is None):
            # EvalDataset (build_gt_rotation_matrix): a legacy yaw alone gives Rz(yaw) (pitch = roll = 0,
            # relative_pitch / relative_roll ignored); no yaw at all gives the identity (has_rotation False)
            pitch, roll = 0.0, 0.0
        elif pitch is None:
            # default pitch 45 deg (drone) / 90 deg (ground); the official eval tests 'drone' case-blind,
            # CrossViewDataset case-sensitively (= ``setup_from_query_filename``)
            drone = "drone" in mono_name.lower() if self.style == "official_test" else setup == "d2s"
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
