"""Camera-position heatmap head: dot product of the position query with every reference patch, soft-argmax.

``forward(position_tokens [B,Qh,D], reference_features [B,P²,D], output_size S) ->
{"heatmap_logits" [B,P,P] (raw, supervised), "heatmap" [B,S,S] (softmax over all S² pixels of the logits
upsampled bilinearly with align_corners=True), "position" [B,2] soft-argmax (x, y) in [0,1], float32 also for bf16 weights}``.
The query is the mean of the Qh position tokens; ``query_to_weight`` gives softmax weights over the (single,
averaged) query, which are exactly 1; it is kept because the official checkpoint has it.

``logits`` says how query and patch make a logit (the ``heatmap_logits`` setting): ``dot`` (default, the
official head) their plain dot product; ``scaled_dot`` the dot product over sqrt(D), as attention scales its
scores; ``cosine`` their cosine similarity times a learnt scale (``logit_scale``, stored as its log and
started at 10, so the logit range is at most twice the scale whatever the features' norms). The two
departures exist for the from-scratch laptop network, whose unnormalised logits grow with the product of
the two feature norms (docs/camera_readout.md).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["HEATMAP_LOGITS", "HeatmapHead"]

HEATMAP_LOGITS: tuple[str, ...] = ("dot", "scaled_dot", "cosine")
# the cosine logits' initial scale: a range of at most 20 across the map, near the official head's
# initial range on the tiny preset (about 19)
COSINE_INITIAL_SCALE = 10.0


class HeatmapHead(nn.Module):
    def __init__(self, in_dim: int, logits: str = "dot") -> None:
        super().__init__()
        if logits not in HEATMAP_LOGITS:
            raise ValueError(f"HeatmapHead logits must be one of {HEATMAP_LOGITS}, got {logits!r}")
        self.logits = logits
        self.query_to_weight = nn.Linear(in_dim, 1)
        if logits == "cosine":  # only here: the official head (dot) keeps the official state_dict
            self.logit_scale = nn.Parameter(torch.tensor(math.log(COSINE_INITIAL_SCALE)))

    def forward(self, position_tokens: Tensor, reference_features: Tensor, output_size: int) -> dict[str, Tensor]:
        b, n, d = reference_features.shape
        grid = int(round(n**0.5))
        query = position_tokens.mean(dim=1, keepdim=True)  # [B,1,D]
        weights = torch.softmax(self.query_to_weight(query), dim=1)  # [B,1,1] == 1
        if self.logits == "cosine":
            query, reference_features = F.normalize(query, dim=-1), F.normalize(reference_features, dim=-1)
        logits = (weights * (query @ reference_features.transpose(1, 2))).sum(dim=1)  # [B,P²]
        if self.logits == "scaled_dot":
            logits = logits / math.sqrt(d)
        elif self.logits == "cosine":
            logits = logits * self.logit_scale.exp()
        logits = logits.reshape(b, grid, grid)
        up = F.interpolate(logits[:, None], size=(output_size, output_size), mode="bilinear", align_corners=True)
        prob = torch.softmax(up.reshape(b, -1), dim=-1).reshape(b, output_size, output_size)
        # the soft-argmax axis stays float32 (as the official head): bf16 probabilities (bf16 weights) times
        # it give a float32 position, where a bf16 axis would sit on 2^-8 steps (2 px at 518)
        axis = torch.linspace(0, 1, output_size, device=prob.device, dtype=torch.float32)
        x = (prob * axis[None, None, :]).sum(dim=(1, 2))
        y = (prob * axis[None, :, None]).sum(dim=(1, 2))
        return {"heatmap_logits": logits, "heatmap": prob, "position": torch.stack((x, y), dim=-1)}
