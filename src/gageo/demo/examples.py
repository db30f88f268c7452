"""The gallery of examples: pairs of the SynthCity (or CMA-Loc) test and unseen-test splits with their ground
truth, read through the project's CMA-Loc reader (``gageo.data.cmaloc.CMALocDataset``) without decoding any
image (``image_check="none"``); only the gallery thumbnails read their few small images."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gageo.demo.model import DemoError

__all__ = ["Example", "load_examples", "missing_data_message", "thumbnail", "SPLIT_LABELS"]

SPLIT_LABELS = {"test": "seen", "unseen_test": "unseen", "val": "val", "train": "train"}


@dataclass
class Example:
    """One pair of a split, in the files' own pixels (query: prompt; reference: ground truth)."""

    key: str  # "<split>/<record index>"
    split: str
    setup: str  # d2s | g2s
    city: str
    query: Path
    reference: Path
    point: tuple[float, float]
    box: tuple[float, float, float, float]  # x, y, w, h
    query_mask_rle: dict
    gt_box: tuple[float, float, float, float]  # x, y, w, h in reference pixels
    gt_mask_rle: dict
    gt_camera: tuple[float, float] | None
    gt_angles: tuple[float, float, float] | None  # yaw, pitch, roll in degrees

    @property
    def label(self) -> str:
        return f"{SPLIT_LABELS.get(self.split, self.split)} · {self.setup.upper()} · {self.city} #{self.key.split('/')[-1]}"

    def query_mask(self) -> np.ndarray:
        from gageo.data.transforms import decode_rle

        return decode_rle(self.query_mask_rle) > 0

    def gt_mask(self) -> np.ndarray:
        from gageo.data.transforms import decode_rle

        return decode_rle(self.gt_mask_rle) > 0

    def gt_heading(self) -> np.ndarray | None:
        """The true camera heading in reference pixels (x right, y down), as the Predictor gives its own."""
        if self.gt_angles is None:
            return None
        from gageo.data.transforms import rotation_from_degrees
        from gageo.inference.prediction import heading_from_rotation

        return heading_from_rotation(rotation_from_degrees(*self.gt_angles).numpy())


def missing_data_message(root: Path | None, synthcity: Mapping[str, Any] | None = None) -> str:
    """Markdown: where the examples were looked for and how to make them."""
    if root is None:
        return ("No examples: the checkpoint names no data folder (not a gageo training checkpoint). Pass "
                "`data_root=<CMA-Loc-layout folder>` to show examples, or upload your own images.")
    settings = {k: v for k, v in (synthcity or {}).items() if v is not None and not isinstance(v, (dict, list))}
    args = " ".join(f"{k}={v}" for k, v in settings.items())
    return (f"No examples: the data folder `{root}` has no `json/test_all.json` / `json/unseen_test.json`. "
            f"Make SynthCity there with `python -m gageo.synthcity generate out={root}{' ' + args if args else ''}` "
            "(the settings of the checkpoint's run; `make train` also generates it on first use), or pass "
            "`data_root=<folder>` to `python src/demo.py`. Your own uploads work meanwhile.")


def _spread(indices: Sequence[int], n: int) -> list[int]:
    if n <= 0 or not indices:
        return []
    if len(indices) <= n:
        return list(indices)
    return [indices[round(i * (len(indices) - 1) / max(n - 1, 1))] for i in range(n)]


def load_examples(root: str | Path | None, splits: Sequence[str] = ("test", "unseen_test"), per_split: int = 6,
                  synthcity: Mapping[str, Any] | None = None) -> list[Example]:
    """Up to ``per_split`` examples of each split (half drone, half ground, spread over the split). A missing
    data folder or split file raises ``DemoError`` with ``missing_data_message``."""
    from gageo.data.cmaloc import CMALocDataset, split_json_file
    from gageo.data.transforms import DataError

    if root is None:
        raise DemoError(missing_data_message(None))
    root = Path(str(root)).expanduser()
    present = [s for s in splits if split_json_file(root, s).is_file()]
    if not present:
        raise DemoError(missing_data_message(root, synthcity))
    examples: list[Example] = []
    for split in present:
        try:
            ds = CMALocDataset(root, split, style="official_test", image_check="none", image_check_cache=False,
                               on_bad_record="skip", unknown_fields="warn")
        except (DataError, ValueError) as err:
            raise DemoError(f"Cannot read the {split} split of `{root}`: {err}") from err
        setups = sorted({r.setup for r in ds.records})
        chosen: list[int] = []
        for j, setup in enumerate(setups):
            share = per_split // len(setups) + (1 if j < per_split % len(setups) else 0)
            chosen += _spread(ds.indices_of_setup(setup), share)
        for i in sorted(chosen):
            rec = ds.records[i]
            angles = None if rec.yaw_deg is None else (float(rec.yaw_deg), float(rec.pitch_deg), float(rec.roll_deg))
            camera = None if rec.camera_position is None else tuple(float(v) for v in rec.camera_position)
            examples.append(Example(
                key=f"{split}/{rec.index}", split=split, setup=rec.setup, city=rec.city,
                query=ds.data_root / rec.query_file, reference=ds.data_root / rec.reference_file,
                point=tuple(float(v) for v in rec.mono_point), box=tuple(float(v) for v in rec.mono_bbox),
                query_mask_rle=dict(rec.mono_segmentation), gt_box=tuple(float(v) for v in rec.sate_bbox),
                gt_mask_rle=dict(rec.sate_segmentation), gt_camera=camera, gt_angles=angles,
            ))
    return examples


def thumbnail(example: Example, height: int = 96) -> np.ndarray:
    """Query | reference with its ground-truth box, side by side, ``height`` pixels high."""
    from gageo.inference.requests import read_image
    from gageo.viz.overlay import GT_COLOUR, draw_annotations, draw_prompt_scaled, hstack

    query = draw_prompt_scaled(read_image(example.query, example.key, "query"), "point", example.point, height)
    x, y, w, h = example.gt_box
    tile = draw_annotations(read_image(example.reference, example.key, "reference"),
                            {"box_xyxy": (x, y, x + w, y + h)}, GT_COLOUR, GT_COLOUR, height)
    return hstack([query, tile], height=height)
