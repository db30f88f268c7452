"""One visitor's state of the page (pair, prompt, last answer) and the steps behind every control: check an
upload, turn inputs into files for the Predictor, set a prompt from clicks, predict one or all three prompts,
and draw the answer. Nothing here imports Gradio; every user mistake raises ``DemoError`` with the message the
page shows.
"""

from __future__ import annotations

import hashlib
import re
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gageo.constants import PROMPT_TYPES
from gageo.data.transforms import DataError, load_rgb, read_image_size
from gageo.demo.examples import Example
from gageo.demo.files import page_file
from gageo.demo.model import DemoError, DemoModel
from gageo.inference.errors import PredictError
from gageo.inference.requests import MIN_IMAGE_SIDE, read_mask
from gageo.viz.overlay import (
    CAMERA_COLOUR,
    GT_COLOUR,
    PRED_COLOUR,
    PROMPT_COLOUR,
    draw_annotations,
    draw_camera,
    draw_prompt_scaled,
    heatmap_image,
)

__all__ = ["Answer", "DemoSession", "PROMPTS", "check_image_upload", "to_predictor_file", "parse_box",
           "predict", "predict_all_prompts"]

PROMPTS = PROMPT_TYPES


# ---------------------------------------------------------------------------------------------- input files
def to_predictor_file(image: np.ndarray | str | Path, folder: Path, stem: str) -> Path:
    """The one place where the page's inputs become what the Predictor reads: image FILES. An uploaded file is
    copied, an array (e.g. an example's mask) written as PNG, into the session's ``folder``, named by content
    so that the same image keeps the same path (and the Predictor's per-file encoder cache hits)."""
    folder.mkdir(parents=True, exist_ok=True)
    if isinstance(image, np.ndarray):
        array = np.ascontiguousarray(image)
        if array.dtype == bool:
            array = array.astype(np.uint8) * 255
        digest = hashlib.sha1(array.tobytes() + str(array.shape).encode()).hexdigest()[:16]
        path = folder / f"{stem}-{digest}.png"
        if not path.exists():
            bgr = cv2.cvtColor(array, cv2.COLOR_RGB2BGR) if array.ndim == 3 else array
            if not cv2.imwrite(str(path), bgr):
                raise DemoError(f"could not write {path}")
        return path
    src = Path(image)
    digest = hashlib.sha1(src.read_bytes()).hexdigest()[:16]
    suffix = re.sub(r"[^A-Za-z0-9.]", "", src.suffix.lower())[:8] or ".img"
    path = folder / f"{stem}-{digest}{suffix}"
    if not path.exists():
        shutil.copyfile(src, path)
    return path


def check_image_upload(path: str | Path | None, what: str) -> np.ndarray:
    """The decoded RGB pixels of an uploaded ``what`` ("query" / "satellite tile") image, or a ``DemoError``
    saying why it cannot be used (no file, not an image, smaller than ``MIN_IMAGE_SIDE`` per side)."""
    if path is None or not Path(str(path)).is_file():
        raise DemoError(f"No {what} file was received; choose an image file (PNG, JPEG, WebP, BMP or TIFF).")
    path = Path(str(path))
    name = path.name
    try:
        width, height = read_image_size(path)
        rgb = load_rgb(path, "cv2")
    except DataError as err:
        raise DemoError(f"The {what} upload '{name}' is not an image (PNG, JPEG, WebP, BMP or TIFF expected)"
                        ": it cannot be decoded.") from err
    height, width = rgb.shape[:2]
    if min(width, height) < MIN_IMAGE_SIDE:
        raise DemoError(f"The {what} image '{name}' is too small: {width}×{height} pixels, but at least "
                        f"{MIN_IMAGE_SIDE} px per side is needed (it is resized to the model's input, and a smaller "
                        "image holds no building to find).")
    return rgb


def parse_box(text: str) -> tuple[float, float, float, float]:
    """``"x, y, w, h"`` (query pixels) -> four numbers, or a ``DemoError``."""
    parts = [p for p in re.split(r"[,;\s]+", str(text or "").strip().strip("[]()")) if p]
    try:
        numbers = tuple(float(p) for p in parts)
    except ValueError:
        numbers = ()
    if len(numbers) != 4 or not all(np.isfinite(numbers)):
        raise DemoError(f"A box is four numbers x, y, w, h in query pixels (e.g. 20, 10, 40, 60); got '{text}'.")
    if numbers[2] <= 0 or numbers[3] <= 0:
        raise DemoError(f"The box needs a positive width and height (x, y, w, h); got '{text}'.")
    return numbers  # type: ignore[return-value]


# ---------------------------------------------------------------------------------------------- state
@dataclass
class Answer:
    """One prediction as the page shows it."""

    prompt_type: str
    result: dict[str, Any]
    drawing: dict[str, Any]
    seconds: float
    encoded_images: int  # images that went through the encoder for it (0: features reused)

    @property
    def score(self) -> float:
        return float(self.result["score"])

    @property
    def box_iou(self) -> float | None:
        return self.result.get("box_iou")


@dataclass
class DemoSession:
    """What one visitor has on the page. ``folder`` is created on first use, inside ``base``."""

    base: Path | None = None
    folder_path: Path | None = None
    query: Path | None = None
    reference: Path | None = None
    query_rgb: np.ndarray | None = None
    reference_rgb: np.ndarray | None = None
    example: Example | None = None
    point: tuple[float, float] | None = None
    box: tuple[float, float, float, float] | None = None
    corner: tuple[float, float] | None = None  # first click of a box
    mask: Path | None = None  # mask prompt file (the example's, or uploaded)
    answers: dict[str, Answer] = field(default_factory=dict)
    # the folders uploads may come from (the page's: gageo.demo.files); None reads any path (Python callers)
    allowed_folders: Callable[[], list[Path]] | None = None

    def _from_page(self, path: str | Path | None) -> str | Path | None:
        """An upload's path, or None (then "no file was received", as for a missing one) when it lies outside
        the folders the page may read."""
        return path if self.allowed_folders is None else page_file(path, self.allowed_folders())

    @property
    def folder(self) -> Path:
        if self.folder_path is None:
            if self.base is not None:
                self.base.mkdir(parents=True, exist_ok=True)
            self.folder_path = Path(tempfile.mkdtemp(prefix="session-", dir=self.base))
        return self.folder_path

    def close(self) -> None:
        if self.folder_path is not None:
            shutil.rmtree(self.folder_path, ignore_errors=True)
            self.folder_path = None

    def _reset_prompt(self) -> None:
        self.point = self.box = self.corner = None
        self.answers = {}

    # ------------------------------------------------------------------ choosing the pair
    def use_example(self, example: Example) -> None:
        from gageo.inference.requests import read_image

        try:
            self.query_rgb = read_image(example.query, example.label, "query")
            self.reference_rgb = read_image(example.reference, example.label, "reference")
        except PredictError as err:
            raise DemoError(f"Example {example.label} cannot be read: {err}") from err
        self.query, self.reference, self.example = example.query, example.reference, example
        self.mask = to_predictor_file(example.query_mask(), self.folder, "example-mask")
        self._reset_prompt()

    def upload_query(self, path: str | Path | None) -> None:
        path = self._from_page(path)
        rgb = check_image_upload(path, "query")
        self.query = to_predictor_file(Path(str(path)), self.folder, "query")
        self.query_rgb, self.example, self.mask = rgb, None, None
        self._reset_prompt()

    def upload_reference(self, path: str | Path | None) -> None:
        path = self._from_page(path)
        rgb = check_image_upload(path, "satellite tile")
        self.reference = to_predictor_file(Path(str(path)), self.folder, "tile")
        self.reference_rgb = rgb
        if self.example is not None:  # a new tile: the example's ground truth no longer applies
            self.example = None
            self.mask = None
        self.answers = {}

    def upload_mask(self, path: str | Path | None) -> None:
        if self.query is None or self.query_rgb is None:
            raise DemoError("Load a query image first (upload one or pick an example), then its mask.")
        path = self._from_page(path)
        if path is None or not Path(str(path)).is_file():
            raise DemoError("No mask file was received; choose a PNG the size of the query (building = non-zero).")
        h, w = self.query_rgb.shape[:2]
        path = Path(str(path))
        try:
            read_mask(path, (w, h), "mask upload")
        except PredictError as err:  # named by the user's file, not the server's copy (Gradio's temp folder)
            said = str(err).removeprefix("mask upload: ").replace(str(path), f"'{path.name}'")
            raise DemoError(f"This mask cannot be used: {said}") from err
        self.mask = to_predictor_file(Path(str(path)), self.folder, "mask")

    # ------------------------------------------------------------------ prompts
    def click(self, x: float, y: float, mode: str) -> str | None:
        """A click on the displayed query at (x, y) in query pixels. Returns the prompt type to run now
        (None while a box waits for its second corner)."""
        self._need_pair()
        h, w = self.query_rgb.shape[:2]  # type: ignore[union-attr]
        x, y = float(min(max(x, 0.0), w)), float(min(max(y, 0.0), h))
        if mode == "point":
            self.point, self.corner = (x, y), None
            return "point"
        if mode == "box":
            if self.corner is None:
                self.corner = (x, y)
                return None
            (x0, y0), self.corner = self.corner, None
            bw, bh = abs(x - x0), abs(y - y0)
            if bw < 1 or bh < 1:
                raise DemoError("The two corners of the box are (nearly) the same point; click the opposite corner "
                                "of the building.")
            self.box = (min(x, x0), min(y, y0), bw, bh)
            return "box"
        return "mask"

    def set_box(self, text: str) -> None:
        self._need_pair()
        box = parse_box(text)
        h, w = self.query_rgb.shape[:2]  # type: ignore[union-attr]
        if box[0] < 0 or box[1] < 0 or box[0] + box[2] > w + 1e-6 or box[1] + box[3] > h + 1e-6:
            raise DemoError(f"The box {text} extends outside the query image of {w}×{h} pixels.")
        self.box, self.corner = box, None

    def prompt_of(self, kind: str, fallback: bool = False) -> Any:
        """The prompt value of ``kind``: the visitor's own, else (``fallback``) the example's."""
        if kind == "point":
            return self.point or (self.example.point if fallback and self.example else None)
        if kind == "box":
            return self.box or (self.example.box if fallback and self.example else None)
        return self.mask

    def _need_pair(self) -> None:
        if self.query is None and self.reference is None:
            raise DemoError("Pick an example from the gallery, or upload a query image and a satellite tile.")
        if self.query is None:
            raise DemoError("Upload a query image (street-level or drone photo) too, or pick an example.")
        if self.reference is None:
            raise DemoError("Upload a satellite tile too, or pick an example.")

    def missing_prompt_message(self, kind: str) -> str:
        if kind == "point":
            return "No point prompt yet: click the building on the query image."
        if kind == "box":
            return "No box prompt yet: click two opposite corners of the building on the query, or type x, y, w, h."
        return ("No mask prompt: pick an example (its mask is used) or upload a mask PNG the size of the query "
                "(building = white).")

    # ------------------------------------------------------------------ ground truth
    def ground_truth(self) -> dict[str, Any] | None:
        ex = self.example
        if ex is None:
            return None
        x, y, w, h = ex.gt_box
        return {"box_xyxy": (x, y, x + w, y + h), "mask": ex.gt_mask(), "camera_xy": ex.gt_camera,
                "heading_xy": ex.gt_heading()}


# ---------------------------------------------------------------------------------------------- predicting
def _run(model: DemoModel, session: DemoSession, prompts: dict[str, Any]) -> tuple[list[Answer], float, int]:
    predictor = model.predictor
    ex = session.example
    truth = {"gt_box": ex.gt_box, "gt_camera": ex.gt_camera} if ex is not None else {}
    before = predictor.encoded_images
    answers: list[Answer] = []
    start = time.perf_counter()
    try:
        for kind, prompt in prompts.items():  # one by one, to time each prompt and count its encoder work
            t0, e0 = time.perf_counter(), predictor.encoded_images
            answer = predictor.predict_pair(session.query, session.reference, id=f"demo_{kind}",
                                            where=f"{kind} prompt", **truth, **{kind: prompt})
            seconds, encoded = time.perf_counter() - t0, predictor.encoded_images - e0
            result = answer.record
            if ex is not None:
                gt_mask = ex.gt_mask()
                if answer.mask.shape == gt_mask.shape:
                    union = int((answer.mask | gt_mask).sum())
                    result["mask_iou"] = float((answer.mask & gt_mask).sum() / union) if union else 0.0
            drawing = {"mask": answer.mask, "heading_xy": answer.heading_xy, "heatmap": answer.heatmap}
            answers.append(Answer(kind, result, drawing, seconds, encoded))
    except PredictError as err:
        raise DemoError(str(err)) from err
    total = time.perf_counter() - start
    for a in answers:
        session.answers[a.prompt_type] = a
    return answers, total, predictor.encoded_images - before


def predict(model: DemoModel, session: DemoSession, kind: str) -> Answer:
    """Predict with the session's ``kind`` prompt (point / box / mask)."""
    session._need_pair()
    prompt = session.prompt_of(kind)
    if prompt is None:
        raise DemoError(session.missing_prompt_message(kind))
    return _run(model, session, {kind: prompt})[0][0]


def predict_all_prompts(model: DemoModel, session: DemoSession) -> tuple[list[Answer], float, int, list[str]]:
    """Point, box and mask on the same pair, one after the other through the Predictor, whose per-image
    encoder cache makes the first prompt encode the two images and the others reuse those features.
    Prompts not given by the visitor come from the example; returns (answers, seconds, images encoded,
    prompt types that had no prompt)."""
    session._need_pair()
    prompts = {k: session.prompt_of(k, fallback=True) for k in PROMPTS}
    missing = [k for k, v in prompts.items() if v is None]
    prompts = {k: v for k, v in prompts.items() if v is not None}
    if not prompts:
        raise DemoError("No prompt to run: click the building on the query (and/or give a box or a mask).")
    answers, seconds, encoded = _run(model, session, prompts)
    return answers, seconds, encoded, missing


# ---------------------------------------------------------------------------------------------- drawing
def _scale(image: np.ndarray, height: int) -> float:
    return height / image.shape[0]


def render_query(session: DemoSession, height: int, mode: str) -> tuple[np.ndarray | None, float]:
    """The query scaled to ``height`` with the current prompt of ``mode`` drawn; and the scale factor."""
    if session.query_rgb is None:
        return None, 1.0
    rgb = session.query_rgb
    f = _scale(rgb, height)
    if mode == "mask" and session.mask is not None:
        img = draw_prompt_scaled(rgb, "mask", read_mask(session.mask, (rgb.shape[1], rgb.shape[0])), height)
    elif mode == "box" and session.box is not None:
        img = draw_prompt_scaled(rgb, "box", session.box, height)
    elif mode == "point" and session.point is not None:
        img = draw_prompt_scaled(rgb, "point", session.point, height)
    else:
        img = _plain(rgb, height)
    if session.corner is not None:
        x, y = (int(round(v * f)) for v in session.corner)
        cv2.drawMarker(img, (x, y), PROMPT_COLOUR, cv2.MARKER_CROSS, 18, 2)
    return img, f


def _plain(rgb: np.ndarray, height: int) -> np.ndarray:
    """``rgb`` scaled to ``height`` pixels (aspect kept), as the overlay functions scale before drawing."""
    f = _scale(rgb, height)
    interp = cv2.INTER_LINEAR if f > 1 else cv2.INTER_AREA
    return np.ascontiguousarray(cv2.resize(rgb, (max(1, round(rgb.shape[1] * f)), height), interpolation=interp))


def render_tile(session: DemoSession, answer: Answer | None, height: int) -> np.ndarray | None:
    """The satellite tile with the answer: mask, box with its objectness score, camera position and heading."""
    if session.reference_rgb is None:
        return None
    if answer is None:
        return _plain(session.reference_rgb, height)
    r, d = answer.result, answer.drawing
    ann = {"mask": d["mask"], "box_xyxy": r["box_xyxy"], "score": r["score"], "camera_xy": r["camera_position"],
           "heading_xy": d["heading_xy"]}
    return draw_annotations(session.reference_rgb, ann, PRED_COLOUR, CAMERA_COLOUR, height, alpha=0.35)


def render_truth(session: DemoSession, height: int) -> np.ndarray | None:
    truth = session.ground_truth()
    if truth is None or session.reference_rgb is None:
        return None
    return draw_annotations(session.reference_rgb, truth, GT_COLOUR, GT_COLOUR, height, alpha=0.3)


def render_heatmap(session: DemoSession, answer: Answer | None, height: int) -> np.ndarray | None:
    """The position heatmap over the tile (70 / 30 blend), with the predicted camera and heading in white."""
    if answer is None or session.reference_rgb is None:
        return None
    f = _scale(session.reference_rgb, height)
    size = (height, max(1, round(session.reference_rgb.shape[1] * f)))
    heat = heatmap_image(answer.drawing["heatmap"], size)
    tile = _plain(session.reference_rgb, height)
    heat = cv2.addWeighted(heat, 0.7, tile[:, : heat.shape[1]], 0.3, 0.0)  # the tile shows through
    camera = [float(v) * f for v in answer.result["camera_position"]]
    return draw_camera(heat, camera, answer.drawing["heading_xy"], (255, 255, 255))
