"""CMA-Loc reference geometry: the training window, the target box and camera in model pixels, the rotation.

``CMALocGeometry`` (a mixin of ``CMALocDataset``) holds the arithmetic of the official loaders, step by
step and bit-exact: the random ``crop_size`` window of the raw ``sate`` image that contains both the
target box and the camera position (on an axis where no window can hold both, the window centred on
their union; ``crop_window``), the float32 / float64 scaling of each style, the target box clipped to
the image ([0, S]) and normalised to cxcywh with the official order and precision
(``transforms.clip_xywh_to_cxcywh``), the camera of a record without one (``missing_camera``) and the
rotation matrix of each style. ``target_box`` computes a sample's target without reading any pixel.
"""

from __future__ import annotations

import numpy as np
import torch

from gageo.data.cmaloc_records import CMALocRecord
from gageo.data.transforms import (
    clip_xywh_to_cxcywh,
    read_image_size,
    rotation_from_degrees,
    rotation_from_radians,
)


class CMALocGeometry:
    """Geometry of ``CMALocDataset`` samples (a mixin: it reads the dataset's ``image_size``, ``style``,
    ``crop``, ``crop_size``, ``missing_camera``, ``raw_satellite_size``, ``data_root`` and ``records``)."""

    def _scale(self, values: np.ndarray, sx: float, sy: float) -> np.ndarray:
        """Scale alternating x / y pixel values; float64 (official_train) or float32 (official_test), stored float32."""
        values32 = np.asarray(values, dtype=np.float32)
        n = values32.shape[0] // 2
        if self.style == "official_train":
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

        * ``official_train`` (official ``CrossViewDataset._crop_satellite``): the box edges (``x + w`` a
          float32 sum) and the camera in float32, **not clipped** to the image, so a box reaching past an
          image edge always takes the fallback on that axis; the fallback offset is ``int()`` (towards
          zero) of the float32 ``(lo + hi) / 2 - crop / 2``, then clamped to ``[0, W - crop]``.
        * ``eval`` (no official training crop): the box and camera clipped to the image first, and the
          fallback rounded to the nearest offset.
        """
        width, height = self.reference_size(rec)
        size = self.crop_size
        if self.style == "official_train":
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
            elif self.style == "official_train":  # float32 arithmetic (NEP 50), truncated towards zero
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
        the ``official_test`` style only).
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
            if self.style == "official_test":
                position = np.clip(position, 0.0, 1.0).astype(np.float32)
        return box, position, offset

    def _rotation(self, rec: CMALocRecord) -> torch.Tensor:
        """``Rz(yaw) Ry(pitch) Rx(roll)`` of the record (angles resolved per style in ``_parse``).

        ``eval`` (``build_gt_rotation_matrix``): a legacy yaw is converted to radians and rounded to
        float32 before the matrix is built; without any yaw the matrix is the identity. ``official_train``:
        the degrees as read (a missing yaw gives yaw 0 with the default pitch; ``has_rotation`` False).
        """
        if self.style == "official_test":
            if rec.yaw_deg is None:
                return torch.eye(3, dtype=torch.float32)
            if rec.legacy_yaw:
                return rotation_from_radians(float(np.float32(np.deg2rad(rec.yaw_deg))), 0.0, 0.0)
        yaw = rec.yaw_deg if rec.yaw_deg is not None else 0.0
        return rotation_from_degrees(yaw, rec.pitch_deg, rec.roll_deg)
