"""Set-up-time validation of dataset records, so that bad input fails before training, in the main process.

Each reader turns its annotation file into a list of records and runs them through the checks here:
missing or undecodable images, RLE sizes that disagree with their image, boxes with non-positive size
or lying outside the image by more than a tolerance, non-finite numbers, points outside the image and
missing / mistyped fields. Every problem is a ``RecordProblem`` naming the annotation file, the record
index and the field. ``on_bad_record="raise"`` (default) raises ``DataValidationError`` listing them;
``"skip"`` drops the bad records and logs how many were skipped and why.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from gageo.data.transforms import DataError, decode_rle

log = logging.getLogger(__name__)

ON_BAD_RECORD = ("raise", "skip")
IMAGE_CHECKS = ("decode", "header", "none")


@dataclass(frozen=True)
class RecordProblem:
    """One reason why one record cannot be used."""

    file: str
    index: int
    field: str
    reason: str  # short category used in the skip summary
    message: str

    def __str__(self) -> str:
        return f"{self.file}: record {self.index}: field '{self.field}': {self.message}"


class DataValidationError(DataError):
    """Raised at set-up time when records are bad and ``on_bad_record="raise"``."""

    def __init__(self, problems: list[RecordProblem], total: int) -> None:
        self.problems = problems
        shown = "\n  ".join(str(p) for p in problems[:20])
        more = f"\n  ... and {len(problems) - 20} more" if len(problems) > 20 else ""
        n_bad = len({(p.file, p.index) for p in problems})
        super().__init__(
            f"{n_bad} of {total} records are invalid (pass on_bad_record='skip' to drop them):\n  {shown}{more}"
        )


class ImageInfoCache:
    """Checks each image file once (existence, decodability) and remembers its (width, height)."""

    def __init__(self, mode: str = "decode") -> None:
        if mode not in IMAGE_CHECKS:
            raise ValueError(f"image check mode must be one of {IMAGE_CHECKS}, got {mode!r}")
        self.mode = mode
        self._sizes: dict[Path, tuple[int, int] | str] = {}

    def size(self, path: Path) -> tuple[int, int] | str:
        """(width, height), or an error message string when the file is missing / unreadable."""
        path = Path(path)
        if path not in self._sizes:
            self._sizes[path] = self._probe(path)
        return self._sizes[path]

    def _probe(self, path: Path) -> tuple[int, int] | str:
        if not path.is_file():
            return f"image file not found: {path}"
        try:
            with Image.open(path) as im:
                size = (int(im.size[0]), int(im.size[1]))
                if self.mode == "decode":
                    im.load()  # full decode: catches truncated / corrupt pixel data
                return size
        except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
            return f"cannot decode image {path}: {exc}"


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


class RecordChecker:
    """Collects problems for one record; helpers return the parsed value or None when bad."""

    def __init__(self, file: str, index: int, record: object) -> None:
        self.file = file
        self.index = index
        self.record = record if isinstance(record, dict) else {}
        self.problems: list[RecordProblem] = []
        if not isinstance(record, dict):
            self.add("<record>", "type", f"expected a JSON object, got {type(record).__name__}")

    def add(self, field: str, reason: str, message: str) -> None:
        self.problems.append(RecordProblem(self.file, self.index, field, reason, message))

    def string(self, *names: str, required: bool = True) -> str | None:
        for name in names:
            if name in self.record:
                value = self.record[name]
                if not isinstance(value, str) or not value:
                    self.add(name, "type", f"expected a non-empty string, got {value!r}")
                    return None
                return value
        if required:
            self.add(names[0], "missing field", "required field is missing")
        return None

    def number(self, name: str, required: bool = False) -> float | None:
        if name not in self.record:
            if required:
                self.add(name, "missing field", "required field is missing")
            return None
        value = self.record[name]
        if not _is_number(value):
            self.add(name, "type", f"expected a number, got {value!r}")
            return None
        if not math.isfinite(value):
            self.add(name, "non-finite", f"value {value!r} is not finite")
            return None
        return float(value)

    def vector(self, name: str, length: int, required: bool = True) -> np.ndarray | None:
        if name not in self.record:
            if required:
                self.add(name, "missing field", "required field is missing")
            return None
        value = self.record[name]
        if isinstance(value, dict) and set(value) >= {"x", "y"} and length == 2:
            value = [value["x"], value["y"]]
        if not isinstance(value, (list, tuple)) or len(value) != length or not all(_is_number(v) for v in value):
            self.add(name, "type", f"expected a list of {length} numbers, got {value!r}")
            return None
        if not all(math.isfinite(v) for v in value):
            self.add(name, "non-finite", f"non-finite number in {list(value)!r}")
            return None
        return np.asarray(value, dtype=np.float64)

    def rle(self, name: str, image_size: tuple[int, int] | None, required: bool = True) -> dict | None:
        """Checks a COCO RLE; its ``size`` ([H, W]) must equal the image's size."""
        if name not in self.record:
            if required:
                self.add(name, "missing field", "required field is missing")
            return None
        value = self.record[name]
        if (
            not isinstance(value, dict)
            or "size" not in value
            or "counts" not in value
            or not isinstance(value["counts"], (str, list))
            or not isinstance(value["size"], (list, tuple))
            or len(value["size"]) != 2
        ):
            self.add(name, "type", "expected a COCO RLE {'size': [H, W], 'counts': ...}")
            return None
        height, width = value["size"]
        if image_size is not None and (int(width), int(height)) != tuple(image_size):
            self.add(
                name,
                "rle size mismatch",
                f"RLE size [H, W] = [{height}, {width}] disagrees with its image "
                f"({image_size[1]} x {image_size[0]}, H x W)",
            )
            return None
        try:
            decode_rle(value)
        except Exception as exc:  # pycocotools raises bare exceptions on malformed counts
            self.add(name, "bad rle", f"cannot decode RLE: {exc}")
            return None
        return value

    def box_xywh(self, name: str, image_size: tuple[int, int] | None, tolerance: float) -> np.ndarray | None:
        """Checks a pixel xywh box: positive size, within the image up to ``tolerance`` x its size."""
        box = self.vector(name, 4)
        if box is None:
            return None
        if box[2] <= 0 or box[3] <= 0:
            self.add(name, "non-positive box", f"box {box.tolist()} has non-positive width or height")
            return None
        if image_size is not None:
            width, height = image_size
            tol_x, tol_y = tolerance * width, tolerance * height
            x1, y1, x2, y2 = box[0], box[1], box[0] + box[2], box[1] + box[3]
            if x1 < -tol_x or y1 < -tol_y or x2 > width + tol_x or y2 > height + tol_y:
                self.add(
                    name,
                    "box outside image",
                    f"box xywh {box.tolist()} extends outside the {width}x{height} image by more than "
                    f"the tolerance ({tolerance:g} of the image size)",
                )
                return None
            if min(x2, width) <= max(x1, 0) or min(y2, height) <= max(y1, 0):
                self.add(name, "box outside image", f"box xywh {box.tolist()} does not overlap the image")
                return None
        return box

    def point(self, name: str, image_size: tuple[int, int] | None, required: bool = True) -> np.ndarray | None:
        point = self.vector(name, 2, required=required)
        if point is None or image_size is None:
            return point
        width, height = image_size
        if not (0 <= point[0] <= width and 0 <= point[1] <= height):
            self.add(name, "point outside image", f"point {point.tolist()} is outside the {width}x{height} image")
            return None
        return point

    def image(self, field: str, path: Path, cache: ImageInfoCache) -> tuple[int, int] | None:
        if cache.mode == "none":
            return None
        size = cache.size(path)
        if isinstance(size, str):
            self.add(field, "missing image" if "not found" in size else "undecodable image", size)
            return None
        return size


def resolve_bad_records(
    problems: list[RecordProblem], total: int, on_bad_record: str, source: str
) -> set[int]:
    """Raise (``"raise"``) or log a summary and return the indices to drop (``"skip"``)."""
    if on_bad_record not in ON_BAD_RECORD:
        raise ValueError(f"on_bad_record must be one of {ON_BAD_RECORD}, got {on_bad_record!r}")
    if not problems:
        return set()
    if on_bad_record == "raise":
        raise DataValidationError(problems, total)
    bad = {p.index for p in problems}
    reasons = Counter(p.reason for p in problems)
    summary = ", ".join(f"{reason}: {count}" for reason, count in reasons.most_common())
    log.warning("%s: skipping %d of %d records (%s)", source, len(bad), total, summary)
    return bad
