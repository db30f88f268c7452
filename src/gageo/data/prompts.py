"""Referring prompts (point, box, mask) built from a record, and the per-batch prompt-type draw.

Every CMA-Loc sample carries all three prompts in pixels of the S x S query image (``schema.py``):
``prompt_point`` (x, y), ``prompt_box`` (x, y, w, h) and ``prompt_mask`` [1, S, S]. The box prompt is the
one the official ``utils/prompt_utils.py`` hands to the model: pixel xywh clamped to x, y in [0, S-1] and
w, h in [1, S]. In training the official loop draws **one prompt type per batch**, uniformly from
{point, box, mask}, with Python's ``random`` seeded alike in every process, so all DDP ranks use the
same type at each step. By default (``draw="step"``) that draw is the engine's: the batch carries no
``prompt_type`` and ``GAGeoLitModule`` draws it from the seed and the optimizer step. ``draw="batch"``
draws inside the collate function instead, from a hash of the seed and of the batch's sample
identities (reproducible, independent of the number of workers; each rank draws for its own batches).
A fixed type (``fixed_prompt_type``) is always set here. Evaluation batches carry no ``prompt_type``
(the engine runs each type on the same batch).
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch

from gageo.data.schema import PROMPT_TYPES, Batch, collate


def box_prompt_from_xywh(box_xywh: np.ndarray | torch.Tensor, size: int) -> torch.Tensor:
    """Official prompt clamp on a pixel xywh box at model size ``size``: x, y in [0, S-1]; w, h in [1, S]."""
    box = torch.as_tensor(np.asarray(box_xywh, dtype=np.float32))
    xy = box[:2].clamp(0.0, float(size - 1))
    wh = box[2:].clamp(1.0, float(size))
    return torch.cat([xy, wh])


def box_prompt_from_cxcywh(box_cxcywh: np.ndarray | torch.Tensor, size: int) -> torch.Tensor:
    """Normalised cxcywh -> clamped pixel xywh, as the official training prompt preparation does."""
    box = torch.as_tensor(np.asarray(box_cxcywh, dtype=np.float32))
    scale = float(size)
    width = box[2] * scale
    height = box[3] * scale
    x = box[0] * scale - width / 2
    y = box[1] * scale - height / 2
    return box_prompt_from_xywh(torch.stack([x, y, width, height]), size)


def draw_prompt_type(seed: int, sample_keys: list[str]) -> str:
    """Uniform draw of one prompt type from a stable hash of ``seed`` and the batch's sample keys."""
    digest = hashlib.blake2b(digest_size=8)
    digest.update(str(int(seed)).encode())
    for key in sample_keys:
        digest.update(b"\x00" + key.encode())
    return PROMPT_TYPES[int.from_bytes(digest.digest(), "little") % len(PROMPT_TYPES)]


PROMPT_DRAWS: tuple[str, ...] = ("step", "batch")


class TrainingCollate:
    """Collate for training: ``schema.collate``, with the batch's ``prompt_type`` when it is decided here.

    ``fixed_prompt_type`` forces one type (ablations that train with a single prompt). Otherwise
    ``draw="step"`` (official) leaves the type to the engine's per-step draw, and ``draw="batch"`` draws
    it from ``seed`` and the identities (setup, split, record index) of the samples in the batch; the
    training sampler reshuffles every epoch, so batches and their types change between epochs while a
    resumed run redraws the same types.
    """

    def __init__(self, seed: int = 0, fixed_prompt_type: str | None = None, draw: str = "step") -> None:
        if fixed_prompt_type is not None and fixed_prompt_type not in PROMPT_TYPES:
            raise ValueError(f"fixed_prompt_type must be one of {PROMPT_TYPES}, got {fixed_prompt_type!r}")
        if draw not in PROMPT_DRAWS:
            raise ValueError(f"prompt_draw must be one of {PROMPT_DRAWS}, got {draw!r}")
        self.seed = int(seed)
        self.fixed_prompt_type = fixed_prompt_type
        self.draw = draw

    def __call__(self, samples: list[dict]) -> Batch:
        if self.fixed_prompt_type is not None:
            prompt_type = self.fixed_prompt_type
        elif self.draw == "step":
            prompt_type = None
        else:
            keys = [f"{s['setup']}/{s['meta'].get('split')}/{s['meta'].get('index')}" for s in samples]
            prompt_type = draw_prompt_type(self.seed, keys)
        return collate(samples, prompt_type=prompt_type)


def evaluation_collate(samples: list[dict]) -> Batch:
    """Collate for validation / test: no ``prompt_type`` (every type is run on the batch)."""
    return collate(samples)
