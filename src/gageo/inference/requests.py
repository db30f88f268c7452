"""What the user asks inference to do: one pair (query + reference + prompt) or a list of them.

``PairRequest`` is one validated request in the user's own pixel frames: a query image, a reference image,
and one prompt (point (x, y), box (x, y, w, h), or a mask PNG the size of the query) in **original query
pixels**. Images are files, or in memory: a NumPy ``uint8`` array ``[H, W, 3]`` RGB (``[H, W]`` grey;
``[H, W, 4]`` drops alpha; floats must lie in [0, 1]) or a PIL image; a mask prompt may be a ``[H, W]``
bool / 0-1 array. ``read_pair_list`` reads a JSON list (or ``{"pairs": [...]}``) or a CSV of them, resolving relative
paths against the list's folder; ``validate_request`` checks files and prompt bounds from the image headers
before any compute, so a bad record fails at once with its name, never halfway through a batch.

JSON record: ``{"id"?, "query", "reference", "point": [x, y] | "box": [x, y, w, h] | "mask": "m.png"}``,
optionally with ground truth in reference pixels, ``"gt_box": [x, y, w, h]`` and ``"gt_camera": [x, y]``
(the result then carries the box IoU / camera error and the overlay draws it in green).
CSV columns: ``query, reference`` and ``point_x, point_y`` or ``box_x, box_y, box_w, box_h`` or ``mask``
(optional ``id``, ``gt_box_x, gt_box_y, gt_box_w, gt_box_h``, ``gt_camera_x, gt_camera_y``); the cells of
unused columns are left empty.
"""

from __future__ import annotations

import csv
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from gageo.data.transforms import DataError, load_rgb, read_image_size
from gageo.inference.errors import PredictInputError

__all__ = ["ImageSource", "PairRequest", "as_rgb", "describe", "make_request", "read_pair_list", "refuse_duplicate_id",
           "requests_from_values", "validate_request", "read_image", "read_mask"]

PROMPT_FIELDS = ("point", "box", "mask")
EXIF_ORIENTATION = 274  # EXIF tag; values 5-8 rotate the image by 90 degrees


ImageSource = Path | np.ndarray  # a file, or uint8 RGB [H, W, 3] in memory (``as_rgb`` makes one)


@dataclass
class PairRequest:
    """One pair to predict, in original pixels. ``where`` names it in error messages."""

    id: str
    query: ImageSource
    reference: ImageSource
    prompt_type: str  # point | box | mask
    point: tuple[float, float] | None = None
    box: tuple[float, float, float, float] | None = None
    mask: Path | np.ndarray | None = None  # a PNG, or bool [H, W] of the query's size
    where: str = "request"
    gt_box: tuple[float, float, float, float] | None = None  # reference pixels x, y, w, h
    gt_camera: tuple[float, float] | None = None  # reference pixels x, y
    query_size: tuple[int, int] | None = None  # (W, H), filled by validate_request
    reference_size: tuple[int, int] | None = None

    @property
    def prompt(self) -> Any:
        return {"point": self.point, "box": self.box, "mask": self.mask}[self.prompt_type]


def _numbers(value: Any, n: int, where: str, name: str) -> tuple[float, ...]:
    if isinstance(value, str):
        value = [v for v in re.split(r"[,\s]+", value.strip().strip("[]()")) if v]
    try:
        numbers = tuple(float(v) for v in value)
    except (TypeError, ValueError) as err:
        raise PredictInputError(f"{where}: {name} must be {n} numbers, got {value!r}") from err
    if len(numbers) != n or not all(math.isfinite(v) for v in numbers):
        raise PredictInputError(f"{where}: {name} must be {n} finite numbers, got {value!r}")
    return numbers


def describe(source: Any) -> str:
    """How an image source is named in results and messages: its path, or ``<array WxH>``."""
    if isinstance(source, np.ndarray):
        return f"<array {source.shape[1]}x{source.shape[0]}>"
    return str(source)


def as_rgb(value: Any, where: str = "request", name: str = "image") -> np.ndarray:
    """An in-memory image (NumPy array or PIL image) as contiguous uint8 RGB ``[H, W, 3]``."""
    if isinstance(value, Image.Image):
        value = np.asarray(value.convert("RGB"))
    array = np.asarray(value)
    if array.ndim == 2:
        array = np.repeat(array[..., None], 3, axis=2)
    if array.ndim != 3 or array.shape[2] not in (3, 4):
        raise PredictInputError(f"{where}: {name} array must be [H, W, 3] RGB ([H, W] grey or [H, W, 4] RGBA "
                                f"accepted), got shape {list(array.shape)}")
    array = array[..., :3]
    if array.dtype == np.uint8:
        return np.ascontiguousarray(array)
    if array.dtype == bool or not np.issubdtype(array.dtype, np.number):
        raise PredictInputError(f"{where}: {name} array has dtype {array.dtype}; give uint8 (0-255) or float (0-1)")
    if np.issubdtype(array.dtype, np.integer):
        if array.min() < 0 or array.max() > 255:
            raise PredictInputError(f"{where}: {name} integer array has values outside 0-255")
        return np.ascontiguousarray(array.astype(np.uint8))
    if not np.isfinite(array).all():
        raise PredictInputError(f"{where}: {name} float array holds NaN or Inf values; it must be finite")
    if array.min() < 0 or array.max() > 1:
        raise PredictInputError(f"{where}: {name} float array must lie within [0, 1] "
                                f"(got min {array.min():g}, max {array.max():g})")
    return np.ascontiguousarray(np.round(array * 255).astype(np.uint8))


def _is_in_memory(value: Any) -> bool:
    return isinstance(value, (np.ndarray, Image.Image))


def _safe_id(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "pair"


def make_request(query: Any, reference: Any, point: Any = None, box: Any = None, mask: Any = None,
                 id: str | None = None, where: str = "request", base_dir: Path | None = None,
                 gt_box: Any = None, gt_camera: Any = None) -> PairRequest:
    """Build a request from plain values; exactly one of ``point`` / ``box`` / ``mask`` must be given.
    ``gt_box`` (x, y, w, h) and ``gt_camera`` (x, y) are optional ground truth in reference pixels."""
    given = {k: v for k, v in {"point": point, "box": box, "mask": mask}.items()
             if isinstance(v, np.ndarray) or v not in (None, "")}
    if len(given) != 1:
        raise PredictInputError(
            f"{where}: give exactly one prompt (point=[x,y], box=[x,y,w,h] or mask=PNG), got "
            f"{sorted(given) or 'none'}"
        )
    for name, value in (("query", query), ("reference", reference)):
        if not _is_in_memory(value) and value in (None, ""):
            raise PredictInputError(f"{where}: '{name}' image path is missing")

    def path(value: Any) -> Path:
        p = Path(str(value)).expanduser()
        return p if p.is_absolute() or base_dir is None else base_dir / p

    def image(value: Any, name: str) -> ImageSource:
        return as_rgb(value, where, name) if _is_in_memory(value) else path(value)

    kind = next(iter(given))
    req = PairRequest(id="", query=image(query, "query"), reference=image(reference, "reference"),
                      prompt_type=kind, where=where)
    if kind == "point":
        req.point = _numbers(point, 2, where, "point")  # type: ignore[assignment]
    elif kind == "box":
        req.box = _numbers(box, 4, where, "box")  # type: ignore[assignment]
    elif isinstance(mask, np.ndarray):
        req.mask = mask
    else:
        req.mask = path(mask)
    if gt_box not in (None, ""):
        req.gt_box = _numbers(gt_box, 4, where, "gt_box")  # type: ignore[assignment]
    if gt_camera not in (None, ""):
        req.gt_camera = _numbers(gt_camera, 2, where, "gt_camera")  # type: ignore[assignment]
    default_id = req.query.stem if isinstance(req.query, Path) else "pair"
    req.id = _safe_id(str(id)) if id not in (None, "") else _safe_id(default_id)
    return req


def read_json_records(path: Path, list_key: str, noun: str) -> list:
    """The records of a JSON list file, or of ``{list_key: [...]}``; a clear error names the file."""
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise PredictInputError(f"{path}: not valid JSON ({err})") from err
    if isinstance(data, Mapping) and isinstance(data.get(list_key), list):
        data = data[list_key]
    if not isinstance(data, list):
        raise PredictInputError(f"{path}: expected a JSON list of {noun} records (or {{'{list_key}': [...]}})")
    return data


def json_record_lines(text: str, list_key: str) -> list[int] | None:
    """The line on which each record of a JSON list file starts (the top-level list, or the list under
    ``list_key``), for messages that point into the file; None when the text is not laid out that way."""
    decoder, space = json.JSONDecoder(), re.compile(r"\s*")

    def skip(i: int) -> int:
        return space.match(text, i).end()

    try:
        i = skip(0)
        if text.startswith("{", i):  # {"pairs": [...], ...}: step over the other members to the list
            i = skip(i + 1)
            while True:
                key, i = decoder.raw_decode(text, i)
                i = skip(skip(i) + 1)  # the ':'
                if key == list_key and text.startswith("[", i):
                    break
                _, i = decoder.raw_decode(text, i)
                i = skip(i)
                if not text.startswith(",", i):
                    return None
                i = skip(i + 1)
        if not text.startswith("[", i):
            return None
        i, starts = skip(i + 1), []
        while not text.startswith("]", i):
            starts.append(i)
            _, i = decoder.raw_decode(text, i)
            i = skip(i)
            if text.startswith(",", i):
                i = skip(i + 1)
    except (ValueError, AttributeError):
        return None
    return [text.count("\n", 0, start) + 1 for start in starts]


def refuse_duplicate_id(path: Path, record_id: str, first: int, second: int, lines: Sequence[int] | None,
                        list_key: str) -> None:
    """Raise the error for two records (indices ``first`` < ``second``) whose ids name the same output files;
    ``lines`` are the records' line numbers (a CSV's, collected while reading), else found in the JSON."""
    if lines is None:
        lines = json_record_lines(path.read_text(), list_key)
    where = f"records {first} and {second}"
    if lines is not None and len(lines) > second:
        where = f"lines {lines[first]} and {lines[second]} ({where})"
    raise PredictInputError(f"{path}: {where} have the same id {record_id!r}; each id names its output files, so "
                            "one result would overwrite the other: give every record its own id")


def read_pair_list(path: str | Path) -> list[PairRequest]:
    """Requests from a JSON (list of records, or ``{"pairs": [...]}``) or CSV file; two records with the same
    id (after making it a safe file name) are refused, naming both lines."""
    path = Path(str(path)).expanduser()
    if not path.is_file():
        raise PredictInputError(f"pairs: list file not found: {path}")
    base = path.parent
    records: list[Mapping[str, Any]]
    lines: list[int] | None = None  # of each record, for messages (a CSV's now, a JSON's when needed)
    if path.suffix.lower() == ".csv":
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            if not reader.fieldnames or not {"query", "reference"} <= set(reader.fieldnames):
                raise PredictInputError(f"{path}: CSV needs a header with 'query' and 'reference' columns "
                                        f"(got {reader.fieldnames})")
            records, lines = [], []
            for row in reader:
                lines.append(reader.line_num)
                rec: dict[str, Any] = {k: (v or "").strip() for k, v in row.items() if k}
                if rec.get("point_x") or rec.get("point_y"):
                    rec["point"] = [rec.get("point_x"), rec.get("point_y")]
                if any(rec.get(f"box_{c}") for c in "xywh"):
                    rec["box"] = [rec.get(f"box_{c}") for c in "xywh"]
                if any(rec.get(f"gt_box_{c}") for c in "xywh"):
                    rec["gt_box"] = [rec.get(f"gt_box_{c}") for c in "xywh"]
                if rec.get("gt_camera_x") or rec.get("gt_camera_y"):
                    rec["gt_camera"] = [rec.get("gt_camera_x"), rec.get("gt_camera_y")]
                for key in [k for k in rec if k.startswith(("point_", "box_", "gt_box_", "gt_camera_"))]:
                    del rec[key]
                records.append(rec)
    else:
        records = read_json_records(path, "pairs", "pair")
    if not records:
        raise PredictInputError(f"{path}: no pairs listed")
    requests, seen = [], {}
    for i, rec in enumerate(records):
        where = f"{path.name} record {i}"
        if not isinstance(rec, Mapping):
            raise PredictInputError(f"{where}: expected an object with query / reference / prompt, got {rec!r}")
        unknown = set(rec) - {"id", "query", "reference", "point", "box", "mask", "gt_box", "gt_camera"}
        if unknown:
            raise PredictInputError(f"{where}: unknown field(s) {sorted(unknown)}")
        req = make_request(rec.get("query"), rec.get("reference"), rec.get("point"), rec.get("box"),
                           rec.get("mask"), id=rec.get("id") or f"{i:05d}_{Path(str(rec.get('query'))).stem}",
                           where=where, base_dir=base, gt_box=rec.get("gt_box"), gt_camera=rec.get("gt_camera"))
        if req.id in seen:  # a renamed duplicate would no longer be found under the id its user gave it
            refuse_duplicate_id(path, req.id, seen[req.id], i, lines, "pairs")
        seen[req.id] = i
        requests.append(req)
    return requests


# smallest accepted query / reference side: below this an image is a thumbnail or an icon, not a photo or a
# tile (SynthCity's smallest crops are 112 px; the encoder's patch is 14 px)
MIN_IMAGE_SIDE = 32


def _image_size(path: ImageSource, where: str, name: str) -> tuple[int, int]:
    """(W, H) as displayed: OpenCV, which decodes the pixels, applies the EXIF orientation of phone photos,
    so a rotated file's header size is swapped here to match the frame prompts are given in."""
    if isinstance(path, np.ndarray):
        width, height, orientation = path.shape[1], path.shape[0], 1
    else:
        try:
            width, height = read_image_size(path)
        except DataError as err:
            raise PredictInputError(f"{where}: {name} image: {err}") from err
        try:
            with Image.open(path) as im:
                orientation = im.getexif().get(EXIF_ORIENTATION, 1)
        except (OSError, ValueError, SyntaxError):
            orientation = 1
    if min(width, height) < MIN_IMAGE_SIDE:
        raise PredictInputError(f"{where}: {name} image {describe(path)} is {width}x{height} pixels; at least "
                                f"{MIN_IMAGE_SIDE} px per side is needed (it is resized to the model's input, "
                                "and a smaller image holds no building to find)")
    return (height, width) if orientation in (5, 6, 7, 8) else (width, height)


def read_image(path: ImageSource, where: str = "request", name: str = "image") -> np.ndarray:
    """uint8 RGB ``[H, W, 3]``; ``PredictInputError`` naming the file when missing or undecodable."""
    if isinstance(path, np.ndarray):
        return path
    try:
        return load_rgb(path, "cv2")
    except DataError as err:
        raise PredictInputError(f"{where}: {name} image: {err}") from err


def read_mask(path: Path | np.ndarray, size: tuple[int, int], where: str = "request") -> np.ndarray:
    """A mask prompt PNG (or array) as bool ``[H, W]`` (any non-zero pixel is inside); the query's size."""
    import cv2

    if isinstance(path, np.ndarray):
        mask = np.asarray(path)
        if mask.ndim != 2 or (mask.shape[1], mask.shape[0]) != tuple(size):
            raise PredictInputError(f"{where}: mask prompt array has shape {list(mask.shape)} but the query image "
                                    f"is {size[0]}x{size[1]} (W x H); give a [H, W] mask of the query")
        if not np.isfinite(mask.astype(np.float64)).all() or not mask.any():
            raise PredictInputError(f"{where}: mask prompt array is empty (no non-zero pixel) or not finite")
        return mask > 0
    if not path.is_file():
        raise PredictInputError(f"{where}: mask prompt file not found: {path}")
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise PredictInputError(f"{where}: cannot decode mask prompt {path}")
    if (mask.shape[1], mask.shape[0]) != tuple(size):
        raise PredictInputError(f"{where}: mask prompt {path} is {mask.shape[1]}x{mask.shape[0]} but the query "
                                f"image is {size[0]}x{size[1]} (W x H); draw the mask on the query itself")
    if not mask.any():
        raise PredictInputError(f"{where}: mask prompt {path} is empty (no non-zero pixel)")
    return mask > 0


def validate_request(req: PairRequest) -> PairRequest:
    """Check both images open and the prompt lies inside the query; fills the image sizes."""
    req.query_size = _image_size(req.query, req.where, "query")
    req.reference_size = _image_size(req.reference, req.where, "reference")
    w, h = req.query_size
    if req.prompt_type == "point":
        x, y = req.point  # type: ignore[misc]
        if not (0 <= x <= w and 0 <= y <= h):
            raise PredictInputError(f"{req.where}: point prompt ({x:g}, {y:g}) lies outside the query image "
                                    f"{describe(req.query)} of {w}x{h} pixels (x in [0, {w}], y in [0, {h}])")
    elif req.prompt_type == "box":
        x, y, bw, bh = req.box  # type: ignore[misc]
        if bw <= 0 or bh <= 0:
            raise PredictInputError(f"{req.where}: box prompt {list(req.box)} needs positive width and height "
                                    "(format x, y, w, h in query pixels)")
        if x < 0 or y < 0 or x + bw > w + 1e-6 or y + bh > h + 1e-6:
            raise PredictInputError(f"{req.where}: box prompt (x, y, w, h) = {[f'{v:g}' for v in req.box]} "
                                    f"extends outside the query image {describe(req.query)} of {w}x{h} pixels")
    else:
        read_mask(req.mask, req.query_size, req.where)  # type: ignore[arg-type]
    if req.gt_box is not None:
        rw, rh = req.reference_size
        x, y, bw, bh = req.gt_box
        if bw <= 0 or bh <= 0 or x < 0 or y < 0 or x + bw > rw + 1e-6 or y + bh > rh + 1e-6:
            raise PredictInputError(f"{req.where}: gt_box (x, y, w, h) = {[f'{v:g}' for v in req.gt_box]} is not a "
                                    f"box inside the reference image {describe(req.reference)} of {rw}x{rh} pixels")
    return req


def requests_from_values(values: Sequence[Mapping[str, Any]]) -> list[PairRequest]:
    """Requests from in-memory records (same fields as the JSON list), for notebooks."""
    return [make_request(r.get("query"), r.get("reference"), r.get("point"), r.get("box"), r.get("mask"),
                         id=r.get("id") or f"{i:05d}", where=f"pairs[{i}]") for i, r in enumerate(values)]
