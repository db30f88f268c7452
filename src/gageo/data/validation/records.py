"""The per-record field checks: a ``RecordChecker`` collects the problems of one record as its fields are read.

Its helpers return the parsed value, or None after adding a ``RecordProblem``: missing or mistyped
fields, non-finite numbers (also after the float32 conversion the loaders apply: a JSON integer too large
for a float is reported, never raised as an ``OverflowError``), COCO RLEs whose size disagrees with their
image or whose counts are malformed (``rle_problem``, without decoding), boxes with non-positive size or
lying outside the image by more than a tolerance, points outside the image, and images that fail their
check (``gageo.data.validation.images``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from gageo.data.validation.images import ImageInfoCache
from gageo.data.validation.problems import RecordProblem


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


FLOAT32_MAX = float(np.finfo(np.float32).max)


def _finite(value: int | float) -> bool:
    """True when ``value`` is finite as a float32 (what the loaders store); a huge JSON integer, which
    ``float()`` cannot hold, is not."""
    try:
        number = float(value)
    except OverflowError:
        return False
    return math.isfinite(number) and abs(number) <= FLOAT32_MAX


def path_escape(value: str) -> str | None:
    """Why ``value`` (a record's relative path or path part) would leave the folder it is joined to, or None:
    absolute (``/x``, ``C:\\x``, ``\\\\host``) or holding a ``..`` part (either slash counts: the file may
    come from Windows)."""
    parts = value.replace("\\", "/").split("/")
    if value.startswith(("/", "\\")) or (len(value) > 1 and value[1] == ":" and value[0].isalpha()):
        return "is an absolute path"
    if ".." in parts:
        return "holds a '..' part"
    return None


def duplicate_records(records: list, file: str) -> list[RecordProblem]:
    """A problem for every record that repeats an earlier one field for field (a record listed twice would
    be counted twice in the metrics); the message names both positions."""
    import json

    first: dict[str, int] = {}
    problems = []
    for index, record in enumerate(records):
        if not isinstance(record, dict):
            continue  # the field checks report it
        try:
            key = json.dumps(record, sort_keys=True)
        except (TypeError, ValueError):
            continue
        if key in first:
            problems.append(RecordProblem(file, index, "<record>", "duplicate record",
                                          f"repeats record {first[key]} field for field (listed twice, it "
                                          "would be counted twice in the metrics)"))
        else:
            first[key] = index
    return problems


def _short(value: object, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters (a record can hold arbitrarily large junk)."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 5] + " ...)"


def _string_runs(counts: str) -> np.ndarray | str:
    """Run lengths of a COCO compressed-RLE string (pycocotools ``rleFrString``, vectorised), or a reason."""
    try:
        raw = np.frombuffer(counts.encode("ascii"), dtype=np.uint8)
    except UnicodeEncodeError:
        return "the counts string is not ASCII"
    if raw.size == 0:
        return np.zeros(0, dtype=np.int64)
    if raw.min() < 48 or raw.max() > 111:
        return "the counts string has characters outside the COCO RLE alphabet ('0' to 'o')"
    code = raw.astype(np.int64) - 48
    more = (code & 0x20) != 0
    if more[-1]:
        return "the counts string ends in the middle of a number"
    ends = np.flatnonzero(~more)
    starts = np.concatenate(([0], ends[:-1] + 1))
    lengths = ends - starts + 1
    if lengths.max() > 12:
        return "a run length in the counts string is too large"
    digit = np.arange(raw.size) - np.repeat(starts, lengths)
    values = np.add.reduceat((code & 0x1F) << (5 * digit), starts)
    negative = (code[ends] & 0x10) != 0
    values = np.where(negative, values - (np.int64(1) << (5 * lengths)), values)
    # rleFrString: from the 4th number on, each is a difference to the number two places before
    runs = values.copy()
    runs[2::2] = np.cumsum(values[2::2])
    runs[1::2] = np.cumsum(values[1::2])
    return runs


def rle_problem(counts: str | list, height: int, width: int) -> str | None:
    """Why ``counts`` cannot be the COCO RLE of an ``height x width`` mask, or None.

    Valid: non-negative run lengths summing to ``height * width`` (what ``pycocotools`` encodes). Cheaper
    than decoding (no ``H x W`` buffer, about 10x on a 1280² mask) and stricter: pycocotools decodes a
    string whose runs fall short of ``H x W`` without complaint, leaving the rest of the mask undefined.
    """
    if isinstance(counts, list):
        if not all(isinstance(c, int) and not isinstance(c, bool) for c in counts):
            return "uncompressed counts must be integers"
        try:
            runs = np.asarray(counts, dtype=np.int64)
        except OverflowError:
            return "a run length is too large"
    else:
        runs = _string_runs(counts)
        if isinstance(runs, str):
            return runs
    if runs.size and int(runs.min()) < 0:
        return "negative run length"
    total = int(runs.sum())
    if total != height * width:
        return f"run lengths sum to {total}, not H x W = {height * width}"
    return None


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
                    self.add(name, "type", f"expected a non-empty string, got {_short(value)}")
                    return None
                if "\x00" in value:
                    self.add(name, "type", f"the string {value!r} holds a NUL character")
                    return None
                return value
        if required:
            self.add(names[0], "missing field", "required field is missing")
        return None

    def path(self, *names: str, required: bool = True) -> str | None:
        """A string naming a file or folder below the data root (``string`` plus the containment rule): an
        absolute path or a ``..`` part would read outside the root, so it is a problem, not a path."""
        value = self.string(*names, required=required)
        if value is None:
            return None
        name = next(n for n in names if n in self.record)
        problem = path_escape(value)
        if problem:
            self.add(name, "path outside root", f"{value!r} {problem}; record paths are relative to the data "
                     "root and stay below it")
            return None
        return value

    def number(self, name: str, required: bool = False) -> float | None:
        if name not in self.record:
            if required:
                self.add(name, "missing field", "required field is missing")
            return None
        value = self.record[name]
        if not _is_number(value):
            self.add(name, "type", f"expected a number, got {_short(value)}")
            return None
        if not _finite(value):
            self.add(name, "non-finite", f"value {_short(value)} is not finite (as a float32)")
            return None
        return float(value)

    def optional_string(self, name: str) -> str | None:
        """A string field that may be absent or null (grouping keys such as ``size_category``)."""
        value = self.record.get(name)
        if value is not None and not isinstance(value, str):
            self.add(name, "type", f"expected a string or null, got {_short(value)}")
            return None
        return value

    def vector(self, name: str, length: int, required: bool = True) -> np.ndarray | None:
        if name not in self.record:
            if required:
                self.add(name, "missing field", "required field is missing")
            return None
        value = self.record[name]
        if isinstance(value, dict) and set(value) >= {"x", "y"} and length == 2:
            value = [value["x"], value["y"]]
        if not isinstance(value, (list, tuple)) or len(value) != length or not all(_is_number(v) for v in value):
            self.add(name, "type", f"expected a list of {length} numbers, got {_short(value)}")
            return None
        if not all(_finite(v) for v in value):
            self.add(name, "non-finite", f"non-finite number (as a float32) in {_short(list(value))}")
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
        if not all(_is_number(v) and _finite(v) and float(v).is_integer() and v >= 0 for v in (height, width)):
            self.add(name, "type", f"RLE size must be two non-negative integers [H, W], got {_short(value['size'])}")
            return None
        height, width = int(height), int(width)
        if image_size is not None and (width, height) != tuple(image_size):
            self.add(
                name,
                "rle size mismatch",
                f"RLE size [H, W] = [{height}, {width}] disagrees with its image "
                f"({image_size[1]} x {image_size[0]}, H x W)",
            )
            return None
        problem = rle_problem(value["counts"], height, width)
        if problem is not None:
            self.add(name, "bad rle", f"malformed RLE counts: {problem}")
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
