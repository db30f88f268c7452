"""University-1652-style ground -> drone triplets for zero-shot evaluation (setup ``g2d``).

Official triplet JSON (``research/datasets_metrics.md`` §1.9): a list of items with ``ground_image`` and
``drone_image`` (paths relative to the ``University-Release`` root), ``ground_image_point``
``{"x", "y"}``, ``drone_image_bbox`` (COCO xywh) and optional ``drone_segmentation`` (COCO RLE). Paths
fall back ``test/drone/`` -> ``test/gallery_drone/`` and ``test/street/`` -> ``test/query_street/`` as
the official evaluator does. The drone image takes the reference (satellite) slot, both images are
resized to S, and the **point prompt only** is used (``prompt_types = ("point",)``; samples carry no
box / mask prompt). Without ``drone_segmentation`` the target mask is the filled box. No pose ground
truth. Satellite fields of the qualitative variant are ignored. Item keys outside ``TRIPLET_FIELDS``
are counted and reported per file (``unknown_fields``, as in ``CMALocDataset``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from gageo.data.cmaloc_records import load_json_records
from gageo.data.transforms import (
    clip_xywh_to_cxcywh,
    decode_rle,
    filled_box_mask,
    image_to_tensor,
    is_file,
    load_rgb,
    mask_to_tensor,
    resize_mask,
    resize_rgb,
    xywh_to_xyxy,
)
from gageo.data.validation import (
    ImageInfoCache,
    RecordChecker,
    RecordProblem,
    resolve_bad_records,
    unknown_field_report,
)

# Item keys the reader knows. Read: ground_image, drone_image, ground_image_point, drone_image_bbox,
# drone_segmentation, city. Known and ignored: the satellite fields of the official qualitative variant
# (satellite_image, satellite_image_bbox, satellite_segmentation) and the extra keys SynthCity writes
# (building_id, ground_image_bbox, ground_segmentation, drone_image_point).
TRIPLET_FIELDS: frozenset[str] = frozenset({
    "ground_image", "drone_image", "ground_image_point", "drone_image_bbox", "drone_segmentation", "city",
    "satellite_image", "satellite_image_bbox", "satellite_segmentation",
    "building_id", "ground_image_bbox", "ground_segmentation", "drone_image_point",
})
PATH_FALLBACKS = (("test/drone/", "test/gallery_drone/"), ("test/street/", "test/query_street/"))


def resolve_triplet_path(root: Path, relative: str) -> Path:
    """The file for a triplet path, applying the official folder fallbacks when it is absent."""
    path = root / relative
    if is_file(path):
        return path
    for old, new in PATH_FALLBACKS:
        if relative.startswith(old):
            candidate = root / (new + relative[len(old) :])
            if is_file(candidate):
                return candidate
    return path


class TripletDataset(Dataset):
    """Ground query -> drone reference triplets as sample dicts (``setup = "g2d"``).

    Args:
        json_file: the triplet JSON.
        root: image root (default: the JSON's folder).
        image_size: model resolution S.
        resize_library: ``cv2`` (default) | ``pil``.
        on_bad_record, image_check, box_tolerance, unknown_fields: as in ``CMALocDataset``.
    """

    prompt_types: tuple[str, ...] = ("point",)

    def __init__(
        self,
        json_file: str | Path,
        root: str | Path | None = None,
        image_size: int = 112,
        split: str = "zeroshot",
        resize_library: str = "cv2",
        on_bad_record: str = "raise",
        image_check: str = "decode",
        box_tolerance: float = 0.1,
        unknown_fields: str = "warn",
    ) -> None:
        self.json_file = Path(json_file)
        self.root = Path(root) if root is not None else self.json_file.parent
        self.image_size = int(image_size)
        self.split = split
        self.library = resize_library
        raw = load_json_records(self.json_file)
        self.num_records_in_file = len(raw)
        self.unknown_fields_found: dict[str, dict] = unknown_field_report(
            raw, TRIPLET_FIELDS, str(self.json_file), unknown_fields, reader="triplet"
        )
        cache = ImageInfoCache(image_check)
        problems: list[RecordProblem] = []
        self.records: list[dict] = []
        for index, item in enumerate(raw):
            check = RecordChecker(str(self.json_file), index, item)
            parsed = None
            if not check.problems:
                parsed = self._parse(check, cache, box_tolerance)
            problems.extend(check.problems)
            if parsed is not None and not check.problems:
                self.records.append(parsed)
        bad = resolve_bad_records(problems, len(raw), on_bad_record, str(self.json_file))
        self.skipped = problems
        self.records = [r for r in self.records if r["index"] not in bad]

    def _parse(self, check: RecordChecker, cache: ImageInfoCache, tolerance: float) -> dict | None:
        ground = check.path("ground_image")  # joined below the root: no '..', not absolute
        drone = check.path("drone_image")
        ground_path = resolve_triplet_path(self.root, ground) if ground else None
        drone_path = resolve_triplet_path(self.root, drone) if drone else None
        ground_size = check.image("ground_image", ground_path, cache) if ground_path else None
        drone_size = check.image("drone_image", drone_path, cache) if drone_path else None
        point = check.point("ground_image_point", ground_size)
        box = check.box_xywh("drone_image_bbox", drone_size, tolerance)
        segmentation = check.rle("drone_segmentation", drone_size, required=False)
        if check.problems:
            return None
        return {
            "index": check.index,
            "ground": ground_path,
            "drone": drone_path,
            "ground_rel": ground,
            "drone_rel": drone,
            "point": point,
            "box": box,
            "segmentation": segmentation,
            # SynthCity triplets name their city; University-1652 paths end in <building id>/<file>
            "city": str(check.record.get("city") or Path(ground).parent.name),
        }

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict:
        rec = self.records[index]
        size = self.image_size
        ground = load_rgb(rec["ground"], self.library)
        drone = load_rgb(rec["drone"], self.library)
        gh, gw = ground.shape[:2]
        dh, dw = drone.shape[:2]
        point = np.asarray(rec["point"], dtype=np.float32) * np.array([size / gw, size / gh], dtype=np.float32)
        box_px = np.asarray(rec["box"], dtype=np.float32) * np.array([size / dw, size / dh] * 2, dtype=np.float32)
        if rec["segmentation"] is not None:
            mask = resize_mask(decode_rle(rec["segmentation"]), size)
        else:
            mask = filled_box_mask(xywh_to_xyxy(box_px), size, size)
        return {
            "query_image": image_to_tensor(resize_rgb(ground, size, self.library)),
            "reference_image": image_to_tensor(resize_rgb(drone, size, self.library)),
            "prompt_point": torch.from_numpy(point),
            "target_box": torch.from_numpy(clip_xywh_to_cxcywh(box_px, size)),
            "target_mask": mask_to_tensor(mask),
            "camera_position": torch.zeros(2),
            "rotation": torch.eye(3),
            "has_pose": torch.tensor(False),
            "has_rotation": torch.tensor(False),
            "has_target": torch.tensor(True),
            "setup": "g2d",
            "meta": {
                "id": f"g2d/{self.split}/{rec['index']}",
                "index": rec["index"],
                "split": self.split,
                "city": rec["city"],
                "query_file": rec["ground_rel"],
                "reference_file": rec["drone_rel"],
                "task_type": "ground_to_drone",
                "size_category": None,
                "shape_category": None,
            },
        }
