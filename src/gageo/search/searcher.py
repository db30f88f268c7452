"""Area search: run GAGeo over the windows of a georeferenced raster and answer in map coordinates.

``AreaSearcher(model)`` wraps a network the way ``gageo.inference.Predictor`` does (it takes a Predictor, a
GAGeo ``nn.Module`` or any checkpoint ``Predictor.from_checkpoint`` reads, so loading is the predictor's) and
runs it through the inference pipeline (``gageo.inference.pipeline``) with each raster window as the
reference. ``search(query, area, point=...)`` prepares the query and its prompt as the pipeline prepares a
pair's (prompts in original query pixels, scaled to the model side S; ``gageo.search.query``), lays the window grid over the raster
(``gageo.search.grid``), keeps the windows that meet the optional prior disc, reads each window resampled to
S x S (never the whole raster), optionally keeps only the ``coarse_top_k`` windows a cheap retrieval score
ranks best (the coarse stage, ``gageo.search.coarse``), and runs the network on (query, window) batches of
the rest. Per window the pipeline's answer (its best object query, the rule of the predictor and the metrics) is mapped to the map
(``gageo.search.geometry``): its score ranks the window, its box, mask, camera position and rotation become
map geometry. Overlapping windows' duplicates are merged by footprint IoU and the top-k candidates returned
in a ``SearchResult``, less those under ``min_score`` ("not found" when none is left; the best score is
kept either way), with the windows and wall seconds of each stage (``gageo.search.result``). The settings
and their checks are ``gageo.search.settings``.

Encoder work is done once: the query's features once per query, each window's once per (raster file,
window, resampling, precision), both kept in the pipeline's LRU caches across queries (the predictor's cache
rests on the same contract, contracts §2). The backbone itself mixes the two views, so it runs for every
(query, window). ``precision="bf16"`` runs encoder and network under
``gageo.utils.precision.inference_autocast``; outputs are float32 before any mapping.

``gageo.search.batch.search_batch(searcher, queries, area)`` answers many queries against one raster through
Lightning's predict loop, so ``Trainer(devices=N, strategy="ddp")`` spreads the work; one CPU process is the
default.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import torch
from torch import Tensor, nn

from gageo.data.transforms import image_to_tensor
from gageo.inference.errors import PredictInputError
from gageo.inference.pipeline import FeatureCache, InferencePipeline, stack_views
from gageo.models.io import NetOutputs
from gageo.search.coarse import CoarseEmbeddings, select_top_k, window_scores
from gageo.search.geometry import (
    Candidate,
    box_to_map,
    heading_from_rotation_deg,
    mask_footprint,
    merge_candidates,
    rank_scores,
)
from gageo.search.grid import SearchWindow, window_grid, window_side_px, windows_near
from gageo.search.query import PreparedQuery, Prior, prepare_query
from gageo.search.raster import AreaRaster, RasterError, apply, open_area, read_window
from gageo.search.result import SearchResult
from gageo.search.settings import SearchSettings
from gageo.utils.precision import check_inference_precision

QUERY_CACHE_SIZE = 64  # query images whose encoder features are kept across searches

__all__ = ["AreaSearcher"]


class AreaSearcher:
    """Find a prompted building of a query photo in a georeferenced raster (module docstring).

    Args:
        model: a ``Predictor``, a GAGeo network, or a checkpoint path (anything ``Predictor.from_checkpoint``
            reads).
        settings: a ``SearchSettings``; keyword ``overrides`` replace single fields.
        device: for a checkpoint path (default cpu); a network or predictor keeps its device.
    """

    def __init__(self, model: Any, settings: SearchSettings | None = None, device: str | None = None,
                 net_overrides: dict | None = None, allow_pickle: bool = False, **overrides: Any) -> None:
        from gageo.inference.predictor import Predictor

        if isinstance(model, Predictor):
            predictor = model
        elif isinstance(model, nn.Module):
            predictor = Predictor(model, device=device)
        else:
            predictor = Predictor.from_checkpoint(model, net_overrides, device=device or "cpu",
                                                  allow_pickle=allow_pickle)
        self.settings = replace(settings or SearchSettings(), **overrides)
        check_inference_precision(self.settings.precision, predictor.device.type)
        # the predictor's network and side, run at the search's own precision and mask threshold; the
        # pipeline's cache holds the windows' features, a second one the queries'
        self.pipeline = InferencePipeline(predictor.net.eval(), predictor.image_size, predictor.device,
                                          self.settings.precision, self.settings.mask_threshold,
                                          self.settings.cache_windows)
        self.query_cache = FeatureCache(QUERY_CACHE_SIZE)
        self.checkpoint = predictor.checkpoint
        # the coarse score's embeddings; the contrastive ones (self-paired backbone) per window and query, LRU
        self.coarse_embeddings = CoarseEmbeddings(self.pipeline, self.settings.coarse_score,
                                                  self.settings.coarse_pool, self.settings.precision,
                                                  max(self.settings.cache_windows, 1) + QUERY_CACHE_SIZE)
        if self.settings.coarse and self.settings.coarse_score == "contrastive" and \
                getattr(self.pipeline.net, "contrastive_head", None) is None:
            raise PredictInputError("search.coarse_score=contrastive: the network has no contrastive head "
                                    "(trained with model.net.settings.contrastive=false?); use coarse_score=encoder")

    @property
    def image_size(self) -> int:
        return self.pipeline.image_size

    @property
    def encoded_windows(self) -> int:
        """Windows that went through the encoder (cache misses); for tests / logs."""
        return self.pipeline.cache.encoded  # type: ignore[union-attr]

    @property
    def encoded_queries(self) -> int:
        return self.query_cache.encoded

    # ------------------------------------------------------------------ planning
    def plan(self, area: str | os.PathLike | AreaRaster, prior: Prior | None = None
             ) -> tuple[AreaRaster, list[SearchWindow], list[SearchWindow]]:
        """(raster, every window, the windows to run) for an area and an optional prior."""
        raster = area if isinstance(area, AreaRaster) else open_area(area)
        side = window_side_px(raster, self.image_size, self.settings.model_gsd_m, self.settings.window_m)
        windows = window_grid(raster, self.image_size, side, self.settings.overlap, self.step_px(raster, side))
        chosen = windows if prior is None else windows_near(windows, (prior.x, prior.y), prior.radius_m)
        if not chosen:
            left, bottom, right, top = raster.bounds
            raise RasterError(f"area raster {raster.path}: the prior disc ({prior.x:.1f}, {prior.y:.1f}) r "
                              f"{prior.radius_m:g} m meets none of its windows (bounds x {left:.1f}..{right:.1f}, "
                              f"y {bottom:.1f}..{top:.1f} in {raster.crs_string})")
        return raster, windows, chosen

    def step_px(self, raster: AreaRaster, side_px: int) -> int | None:
        """Raster pixels between neighbouring windows from ``stride_m`` (None: from ``overlap``)."""
        if self.settings.stride_m is None:
            return None
        step = int(round(self.settings.stride_m / raster.pixel_size_m))
        window_m = side_px * raster.pixel_size_m
        if step > side_px or step < 1:
            raise PredictInputError(
                f"search.stride_m={self.settings.stride_m!r}: expected at least one raster pixel "
                f"({raster.pixel_size_m:g} m) and at most the window side ({window_m:g} m), or windows would "
                f"leave gaps between them")
        return step

    def window_side_m(self, raster: AreaRaster) -> float:
        return window_side_px(raster, self.image_size, self.settings.model_gsd_m, self.settings.window_m) \
            * raster.pixel_size_m

    # ------------------------------------------------------------------ features
    def query_features(self, query: PreparedQuery) -> dict[str, Tensor]:
        """The query's encoder features, once per (image, precision) across searches."""
        key = (query.cache_key, self.settings.precision)
        return self.pipeline.encode([key], query.image[None], self.query_cache)[0]

    def _window_keys(self, raster: AreaRaster, windows: Sequence[SearchWindow]) -> list[tuple]:
        return [(str(raster.path.resolve()), raster.mtime_ns, w.key, self.settings.resampling,
                 self.settings.precision) for w in windows]

    def window_features(self, raster: AreaRaster, windows: Sequence[SearchWindow], images: Tensor
                        ) -> list[dict[str, Tensor]]:
        """Encoder features of the windows (``images`` [N,3,S,S]), from the cache where they were seen."""
        return self.pipeline.encode(self._window_keys(raster, windows), images, self.pipeline.cache)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ forward + decoding
    def forward_windows(self, query: PreparedQuery, raster: AreaRaster, windows: Sequence[SearchWindow],
                        images: Tensor) -> list[Candidate]:
        """One forward of ``query`` against ``windows`` (their S x S images [N,3,S,S] in [0,1], the pipeline's
        references); one undeduplicated candidate per window."""
        n = len(windows)
        features = stack_views(self.window_features(raster, windows, images), self.query_features(query))
        out = self.pipeline.forward(query.image[None].expand(n, -1, -1, -1), images, query.prompt_type,
                                    query.prompt[None].expand(n, *query.prompt.shape), features)
        return [self.decode(out, i, w) for i, w in enumerate(windows)]

    def decode(self, out: NetOutputs, i: int, window: SearchWindow) -> Candidate:
        """The pipeline's answer for window ``i`` (its S x S image as the reference) in map coordinates."""
        from shapely.geometry import box as shapely_box

        s = self.image_size
        t = window.model_transform
        answer = self.pipeline.decode(out, i, (s, s))
        box = box_to_map(answer.box_cxcywh, s, t)
        footprint, parts, area_m2 = mask_footprint(answer.mask, t)
        if footprint is None:  # an empty mask: the box stands for the footprint (mask_parts = 0 says so)
            footprint = shapely_box(*box)
        return Candidate(
            score=answer.score, footprint=footprint, box=box, camera_xy=apply(t, *answer.camera_position),
            heading_deg=heading_from_rotation_deg(answer.rotation_matrix), window=window.index,
            window_box=window.map_box(), mask_parts=parts, mask_area_m2=area_m2, yaw_deg=answer.yaw_deg,
            pitch_deg=answer.pitch_deg, roll_deg=answer.roll_deg, object_query=answer.object_query)

    def read_windows(self, ds: Any, raster: AreaRaster, windows: Sequence[SearchWindow]) -> Tensor:
        return torch.stack([image_to_tensor(read_window(ds, raster, w.col_off, w.row_off, w.size_px, w.size_px,
                                                        self.image_size, self.settings.resampling))
                            for w in windows])

    # ------------------------------------------------------------------ coarse stage
    def coarse_query_embedding(self, query: PreparedQuery, features: dict[str, Tensor]) -> Tensor:
        """The query's embedding [D] for the coarse score (module ``gageo.search.coarse``)."""
        return self.coarse_embeddings.query_embedding(features, query.prompt_type, query.prompt, query.cache_key)

    def coarse_window_embeddings(self, raster: AreaRaster, windows: Sequence[SearchWindow], images: Tensor
                                 ) -> list[Tensor]:
        """Per window its location embeddings [L, D] for the coarse score."""
        return self.coarse_embeddings.window_embeddings(self.window_features(raster, windows, images),
                                                        self._window_keys(raster, windows))

    def coarse_stage(self, query: PreparedQuery, raster: AreaRaster, ds: Any, chosen: list[SearchWindow],
                     progress: bool = False) -> tuple[list[SearchWindow], dict[int, float]]:
        """(the windows for the full network, grid index -> coarse score): every window of ``chosen`` when
        the coarse stage is off or K covers them all, else the K best in grid order. The scores are computed
        when the coarse stage runs or the ranking needs them (``rank_by=objectness_and_coarse``), else {}."""
        k = self.settings.coarse_top_k
        keep_all = not k or k >= len(chosen)
        if keep_all and not self.settings.needs_coarse_scores:
            return chosen, {}
        q = self.coarse_query_embedding(query, self.query_features(query))
        scores: list[float] = []
        bar = _progress(len(chosen), "coarse", progress)
        for start in range(0, len(chosen), self.settings.batch_size):
            part = chosen[start : start + self.settings.batch_size]
            scores += window_scores(q, self.coarse_window_embeddings(raster, part, self.read_windows(ds, raster, part)))
            bar.update(len(part))
        bar.close()
        by_window = {w.index: sc for w, sc in zip(chosen, scores, strict=True)}
        return (chosen if keep_all else [chosen[i] for i in select_top_k(scores, k)]), by_window

    def finish(self, query: PreparedQuery, raster: AreaRaster, windows: list[SearchWindow],
               chosen: list[SearchWindow], raw: list[Candidate], prior: Prior | None, seconds: float,
               top_k: int | None = None, full: list[SearchWindow] | None = None,
               coarse_scores: dict[int, float] | None = None, stage_seconds: dict[str, float] | None = None
               ) -> SearchResult:
        """Merge the window answers into candidates (top k, then ``min_score``) and the ``SearchResult``."""
        t = time.perf_counter()
        k = self.settings.top_k if top_k is None else top_k
        full = chosen if full is None else full
        if self.settings.rank_by == "objectness_and_coarse" and raw:
            if coarse_scores is None or any(c.window not in coarse_scores for c in raw):
                raise ValueError("search.rank_by=objectness_and_coarse: a window answer has no coarse score "
                                 "(finish() needs the coarse_stage() scores of every window that ran)")
            distances = None if prior is None else [math.dist(c.centre_xy, (prior.x, prior.y)) for c in raw]
            ranks = rank_scores([c.score for c in raw], [coarse_scores[c.window] for c in raw],
                                self.settings.coarse_weight, distances, self.settings.prior_weight)
            raw = [replace(c, rank_score=r) for c, r in zip(raw, ranks, strict=True)]
        candidates = merge_candidates(raw, self.settings.nms_iou, k)
        best = max((c.score for c in raw), default=None)
        if self.settings.min_score is not None:
            candidates = [c for c in candidates if c.score >= self.settings.min_score]
        stages = dict(stage_seconds or {})
        stages["merge"] = time.perf_counter() - t
        return SearchResult(query, raster, candidates, len(windows), len(chosen), chosen[0].size_px,
                            chosen[0].size_px * raster.pixel_size_m, prior, seconds + stages["merge"],
                            self.settings.precision, self.checkpoint, len(raw), len(full),
                            [w.index for w in full], dict(coarse_scores or {}), best, self.settings.min_score,
                            stages, self.settings)

    # ------------------------------------------------------------------ public API
    def search(self, query: Any, area: str | os.PathLike | AreaRaster, *, point: Any = None, box: Any = None,
               mask: Any = None, prior: Prior | None = None, top_k: int | None = None, id: str | None = None,
               where: str = "request", progress: bool = False) -> SearchResult:
        """Search one query (file, array or PIL image; one prompt in its own pixels) in ``area``;
        ``progress`` shows a bar over the windows of each stage."""
        import rasterio

        t0 = time.perf_counter()
        prepared = query if isinstance(query, PreparedQuery) else prepare_query(
            query, self.image_size, point=point, box=box, mask=mask, id=id, where=where)
        raster, windows, chosen = self.plan(area, prior)
        stages = {"plan": time.perf_counter() - t0}
        raw: list[Candidate] = []
        with rasterio.open(raster.path) as ds:
            t = time.perf_counter()
            full, coarse_scores = self.coarse_stage(prepared, raster, ds, chosen, progress)
            stages["coarse"] = time.perf_counter() - t
            t = time.perf_counter()
            bar = _progress(len(full), "full network", progress)
            for start in range(0, len(full), self.settings.batch_size):
                part = full[start : start + self.settings.batch_size]
                raw += self.forward_windows(prepared, raster, part, self.read_windows(ds, raster, part))
                bar.update(len(part))
            bar.close()
            stages["full"] = time.perf_counter() - t
        return self.finish(prepared, raster, windows, chosen, raw, prior, time.perf_counter() - t0, top_k, full,
                           coarse_scores, stages)


def _progress(total: int, stage: str, enabled: bool) -> Any:
    """A tqdm bar over ``total`` windows of one stage (a no-op bar when disabled)."""
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=f"search: {stage}", unit="window", disable=not enabled)
