"""The coarse stage of a two-stage area search: rank every window by a cheap retrieval score, keep the top K.

The full network mixes both views in its backbone, so it runs once per (query, window); on a large raster
that is most of the time. The coarse stage scores each window from features that do not depend on the
query, compares them with one embedding of the query's prompted object, and passes only the ``coarse_top_k``
best windows on to the full network (``AreaSearcher``). Two scores, both needing no training change:

* ``encoder``: the DINOv2 encoder's patch tokens (``reference_tokens`` / ``query_tokens`` of
  ``GAGeo.encode``, contracts §2), which the search computes and caches per window anyway. The query's
  embedding is the mean of its tokens over the prompt region (the patch under a point, the patches whose
  centres lie in a box, the patches a mask covers by at least half, as ``masked_average_pool`` counts them);
  a window's score is the best cosine between that embedding and its tokens, mean-pooled over every
  ``coarse_pool`` x ``coarse_pool`` block of patches (1: single tokens). Costs one encoder pass per window,
  shared with the full stage and cached across queries.
* ``contrastive``: the MoCo head (``models.heads.contrastive``) that training aligns across the views:
  ``encoder_k`` of the query's backbone features pooled over the prompt region against ``encoder_q`` of each
  pooled window location (training pools the satellite side over the target's mask, unknown here, so every
  location is tried). Backbone features exist only for a pair of views; here each image is paired with
  itself (the query with its prompt, a window without a prompt), once per image and cached, so the cost is
  one backbone pass per window per raster (amortised over a batch of queries) and these features are not the
  ones of a cross-view pair the head was trained on. Needs a network with a contrastive head.

Windows are ranked by score, ties by grid index; the kept ones are returned in grid order, so with K at
least the number of windows the full stage sees exactly the windows, in the order, of an exhaustive search.
``CoarseEmbeddings`` computes both scores' embeddings from the encoder features the searcher gives it and
keeps the contrastive ones (a backbone and head pass each) in an LRU cache across queries.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from gageo.inference.errors import PredictInputError
from gageo.inference.pipeline import stack_views

__all__ = ["COARSE_SCORES", "CoarseEmbeddings", "grid_embeddings", "prompt_region", "region_embedding",
           "select_top_k", "window_scores"]

COARSE_SCORES = ("encoder", "contrastive")


def prompt_region(prompt_type: str, prompt: Tensor, image_size: int, grid: int) -> Tensor:
    """Bool [grid, grid] patches of the prompt region (prompt in model pixels: point [2], box [4] x, y, w, h,
    mask [1, S, S]); never empty (a region too small for any patch falls back to the patch under its centre)."""
    region = torch.zeros(grid, grid, dtype=torch.bool)
    patch = image_size / grid

    def cell(x: float, y: float) -> tuple[int, int]:
        return (min(max(int(y // patch), 0), grid - 1), min(max(int(x // patch), 0), grid - 1))

    if prompt_type == "point":
        region[cell(float(prompt[0]), float(prompt[1]))] = True
        return region
    if prompt_type == "box":
        x, y, w, h = (float(v) for v in prompt)
        centres = (torch.arange(grid, dtype=torch.float32) + 0.5) * patch
        inside_x = (centres >= x) & (centres <= x + w)
        inside_y = (centres >= y) & (centres <= y + h)
        region = inside_y[:, None] & inside_x[None, :]
        if not region.any():
            region[cell(x + w / 2, y + h / 2)] = True
        return region
    mask = prompt.reshape(1, 1, *prompt.shape[-2:]).float()
    cover = F.adaptive_avg_pool2d(mask, (grid, grid))[0, 0]
    region = cover > 0.5
    if not region.any():  # a thin mask: the patch it covers most
        region.view(-1)[int(cover.argmax())] = True
    return region


def _grid_tokens(tokens: Tensor) -> Tensor:
    """[P², C] tokens -> [C, P, P] (row-major patches)."""
    n, c = tokens.shape
    p = int(round(n**0.5))
    if p * p != n:
        raise PredictInputError(f"coarse stage: {n} patch tokens are not a square grid")
    return tokens.float().T.reshape(c, p, p)


def region_embedding(tokens: Tensor, region: Tensor) -> Tensor:
    """Mean of [P², C] tokens over a bool [P, P] region -> [C]."""
    return tokens.float()[region.reshape(-1)].mean(0)


def grid_embeddings(tokens: Tensor, pool: int) -> Tensor:
    """Every ``pool`` x ``pool`` block mean of [P², C] tokens (stride 1) -> [L, C]."""
    grid = _grid_tokens(tokens)
    if pool > grid.shape[-1]:
        raise PredictInputError(f"search.coarse_pool={pool}: larger than the model's {grid.shape[-1]} x "
                                f"{grid.shape[-1]} patch grid")
    pooled = F.avg_pool2d(grid[None], pool, stride=1)[0] if pool > 1 else grid
    return pooled.reshape(pooled.shape[0], -1).T


def window_scores(query_embedding: Tensor, window_embeddings: Sequence[Tensor]) -> list[float]:
    """Best cosine of ``query_embedding`` [D] with each window's [L, D] location embeddings."""
    q = F.normalize(query_embedding.float(), dim=0)
    return [float((F.normalize(w.float(), dim=1) @ q).max()) for w in window_embeddings]


def select_top_k(scores: Sequence[float], k: int) -> list[int]:
    """Positions of the ``k`` best scores (ties: the earlier position first), in ascending position order."""
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    return sorted(order[:k])


class CoarseEmbeddings:
    """The coarse score's embeddings of a query and of windows (module docstring); the contrastive ones
    are cached.

    ``pipeline``: the searcher's ``InferencePipeline`` (its network, model side S and device, read at every
    call: batch search moves it to the rank's device); ``score``, ``pool``, ``precision``: the search's
    ``coarse_score``, ``coarse_pool`` and ``precision``; ``capacity``: the contrastive embeddings kept (LRU,
    windows and queries together). Features come from the pipeline's ``encode`` (the searcher's caches)."""

    def __init__(self, pipeline: Any, score: str, pool: int, precision: str, capacity: int) -> None:
        self.pipeline = pipeline
        self.score, self.pool, self.precision, self.capacity = score, pool, precision, capacity
        self.cache: OrderedDict[tuple, Tensor] = OrderedDict()

    def _tokens(self, features: dict[str, Tensor], side: str) -> Tensor:
        tokens = features.get("_tokens")
        if tokens is None or tokens.ndim != 2:
            raise PredictInputError(f"search.coarse_score={self.score}: the network's encode() "
                                    f"gives no {side}_tokens [P², C] patch tokens (contracts §2); got "
                                    f"{sorted(features)}. The coarse score is used by the coarse stage "
                                    f"(search.coarse_top_k) and by search.rank_by=objectness_and_coarse (the "
                                    f"default); without patch tokens use search.rank_by=objectness and no "
                                    f"coarse stage")
        return tokens

    def _self_paired(self, features: Sequence[dict[str, Tensor]], prompt_type: str | None = None,
                     prompt: Tensor | None = None) -> Tensor:
        """Backbone features [N,P²,2C] of each image paired with itself (``reference_features``; with a
        prompt, the prompted ``query_features``): the contrastive score's inputs (module docstring)."""
        from gageo.models.io import net_inputs
        from gageo.utils.precision import inference_autocast

        net = self.pipeline.net
        device = self.pipeline.device
        stacked = {k: v.to(device) for k, v in stack_views(features, list(features)).items()}
        n = len(features)
        s = self.pipeline.image_size
        dummy = torch.zeros(n, 3, s, s, device=device)  # the backbone reads the cached features, not images
        kind = prompt_type or "point"
        given = torch.zeros(2) if prompt is None else prompt
        inputs = net.cast_inputs(net_inputs(dummy, dummy, kind, given.to(device)[None].expand(n, *given.shape),
                                            encoder_features=stacked))
        with torch.inference_mode(), inference_autocast(self.precision, device.type):
            if prompt is None:  # a window: no prompt tokens
                sparse = dummy.new_zeros(n, 0, net.backbone.embed_dim, dtype=net.weight_dtype)
                out = net.backbone(inputs["encoder_features"], sparse,
                                   torch.zeros(n, 0, 2, dtype=torch.int64, device=device))
                return out["reference_features"].float()
            sparse, positions, dense = net.encode_prompt(inputs)
            return net.backbone(inputs["encoder_features"], sparse, positions, dense)["query_features"].float()

    def query_embedding(self, features: dict[str, Tensor], prompt_type: str, prompt: Tensor,
                        image_key: tuple) -> Tensor:
        """The query's embedding [D] from its encoder ``features``, over its prompt's region (model pixels);
        ``image_key``: the query image's cache key (the contrastive embedding is kept per image and
        prompt)."""
        tokens = self._tokens(features, "query")
        grid = int(round(tokens.shape[0] ** 0.5))
        region = prompt_region(prompt_type, prompt, self.pipeline.image_size, grid)
        if self.score == "encoder":
            return region_embedding(tokens, region)
        key = ("contrastive-query", image_key, prompt_type, prompt.numpy().tobytes(), self.precision)
        if key not in self.cache:
            backbone = self._self_paired([features], prompt_type, prompt)[0]
            head = self.pipeline.net.contrastive_head
            with torch.inference_mode():
                self.cache[key] = head.encoder_k(region_embedding(backbone, region).to(
                    next(head.parameters()).dtype)).float()
        self._trim()
        return self.cache[key]

    def window_embeddings(self, features: Sequence[dict[str, Tensor]], window_keys: Sequence[tuple]
                          ) -> list[Tensor]:
        """Per window its location embeddings [L, D] from its encoder ``features``; ``window_keys``: the
        windows' feature-cache keys (the contrastive embeddings are kept per window and ``pool``)."""
        pool = self.pool
        if self.score == "encoder":
            return [grid_embeddings(self._tokens(f, "reference"), pool) for f in features]
        keys = [("contrastive-window", pool, *k) for k in window_keys]
        missing = [i for i, k in enumerate(keys) if k not in self.cache]
        if missing:
            backbone = self._self_paired([features[i] for i in missing])
            head = self.pipeline.net.contrastive_head
            dtype = next(head.parameters()).dtype
            with torch.inference_mode():
                for row, i in enumerate(missing):
                    self.cache[keys[i]] = head.encoder_q(grid_embeddings(backbone[row], pool).to(dtype)).float()
        out = [self.cache[k] for k in keys]
        for k in keys:
            self.cache.move_to_end(k)
        self._trim()
        return out

    def _trim(self) -> None:
        while len(self.cache) > self.capacity:
            self.cache.popitem(last=False)
