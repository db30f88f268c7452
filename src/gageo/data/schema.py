"""The one place where the keys of a batch are defined: names, shapes, dtypes and conventions.

Data flows one way: files -> dataset records -> a *sample* dict (one pair) -> a collated *batch* dict ->
model -> criterion and metrics. Every module reads and writes these names and nothing else, so a key
that changes here changes everywhere. ``S`` is the model resolution (square), ``B`` the batch size.

Coordinate conventions (shared with ``gageo.models``):

* images are float32 RGB in [0, 1], channels first; ImageNet normalisation happens inside the model;
* the reference (satellite / drone-in-triplet) image is view 0 of the backbone, the query view 1;
* prompts are in **pixels of the S x S query image**: point (x, y); box (x, y, w, h) top-left + size;
* targets in the reference image are **normalised**: box (cx, cy, w, h) in [0, 1]; camera position
  (x, y) in [0, 1] (pixel = value * S); masks are {0, 1} float at S x S;
* rotation is the relative rotation of the query camera w.r.t. the reference camera,
  ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` from the record's ``relative_*`` angles in degrees.
"""

from __future__ import annotations

from typing import Literal, TypedDict

import torch

from gageo.constants import PROMPT_TYPES

Setup = Literal["d2s", "g2s", "g2d"]
PromptType = Literal["point", "box", "mask"]
SETUPS: tuple[str, ...] = ("d2s", "g2s", "g2d")

# name -> (shape for a batch, dtype, meaning). Shapes use B and S; `None` dtype = python objects.
BATCH_KEYS: dict[str, tuple[str, object, str]] = {
    "query_image": ("[B,3,S,S]", torch.float32, "query RGB in [0,1] (ground photo or drone view)"),
    "reference_image": ("[B,3,S,S]", torch.float32, "reference RGB in [0,1] (satellite crop)"),
    "prompt_point": ("[B,2]", torch.float32, "point prompt, pixel (x, y) in the S x S query"),
    "prompt_box": ("[B,4]", torch.float32, "box prompt, pixel (x, y, w, h) in the S x S query"),
    "prompt_mask": ("[B,1,S,S]", torch.float32, "query object mask {0,1}: mask prompt and MoCo key mask"),
    "target_box": ("[B,4]", torch.float32, "reference box, normalised (cx, cy, w, h)"),
    "target_mask": ("[B,1,S,S]", torch.float32, "reference object mask {0,1}"),
    "camera_position": ("[B,2]", torch.float32, "query camera in the reference, normalised (x, y)"),
    "rotation": ("[B,3,3]", torch.float32, "relative rotation Rz(yaw) Ry(pitch) Rx(roll)"),
    "has_pose": ("[B]", torch.bool, "camera_position is supervised: a real camera, or the official default centre of a record "
                             "without one (missing_camera=default_centre); False = the pose losses skip it"),
    "has_rotation": ("[B]", torch.bool, "rotation is ground truth"),
    "has_target": ("[B]", torch.bool, "the reference shows the referred object; False = a target-free training window "
                   "(gageo.data.presence): its target_box / target_mask / camera_position / rotation are NaN, "
                   "only the objectness term trains on it; a batch without the key has every target"),
    "prompt_type": ("str", None, "prompt used for this batch in training: point | box | mask"),
    "setup": ("list[str] of B", None, "d2s | g2s | g2d per sample"),
    "meta": ("dict[str, list] of B", None, "id, index, split, city, query_file, reference_file, "
             "task_type, size_category, shape_category"),
}

META_KEYS: tuple[str, ...] = (
    "id", "index", "split", "city", "query_file", "reference_file",
    "task_type", "size_category", "shape_category",
)


class Batch(TypedDict, total=False):
    """A collated batch; see ``BATCH_KEYS`` for shapes and conventions."""

    query_image: torch.Tensor
    reference_image: torch.Tensor
    prompt_point: torch.Tensor
    prompt_box: torch.Tensor
    prompt_mask: torch.Tensor
    target_box: torch.Tensor
    target_mask: torch.Tensor
    camera_position: torch.Tensor
    rotation: torch.Tensor
    has_pose: torch.Tensor
    has_rotation: torch.Tensor
    has_target: torch.Tensor
    prompt_type: str
    setup: list[str]
    meta: dict[str, list]


TENSOR_KEYS: tuple[str, ...] = tuple(k for k, (_, dt, _) in BATCH_KEYS.items() if dt is not None)


def collate(samples: list[dict], prompt_type: str | None = None) -> Batch:
    """Stack a list of sample dicts (one pair each, unbatched shapes) into a batch.

    Tensor keys are stacked; ``setup`` becomes a list; ``meta`` a dict of lists. ``prompt_type`` is
    attached as given (a training batch carries one when the data fixes it; otherwise the engine draws one per step;
    evaluation runs every type).
    """
    if not samples:
        raise ValueError("collate() got an empty list of samples")
    batch: dict = {}
    for key in TENSOR_KEYS:
        if key in samples[0]:
            batch[key] = torch.stack([s[key] for s in samples])
    batch["setup"] = [s["setup"] for s in samples]
    batch["meta"] = {k: [s["meta"].get(k) for s in samples] for k in samples[0]["meta"]}
    if prompt_type is not None:
        if prompt_type not in PROMPT_TYPES:
            raise ValueError(f"prompt_type must be one of {PROMPT_TYPES}, got {prompt_type!r}")
        batch["prompt_type"] = prompt_type
    return batch  # type: ignore[return-value]
