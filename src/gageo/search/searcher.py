"""Area search: run GAGeo over the windows of a georeferenced raster and answer in map coordinates.

``AreaSearcher(model)`` wraps a network the way ``gageo.inference.Predictor`` does (it takes a Predictor, a
GAGeo ``nn.Module`` or any checkpoint ``Predictor.from_checkpoint`` reads, so loading is the predictor's).
``search(query, area, point=...)`` validates the query and prompt (``gageo.inference.requests``; prompts in
original query pixels, scaled to the model side S as the predictor does), lays the window grid over the
raster (``gageo.search.grid``), keeps the windows that meet the optional prior disc, reads each window
resampled to S x S (never the whole raster), and runs the network on (query, window) batches. Per window
the best object query is ``gageo.postprocess.select_best``'s (the rule of the predictor and the
metrics); its score ranks the window, and its box, mask, camera position and rotation are mapped to the
map (``gageo.search.geometry``). Overlapping windows' duplicates are merged by footprint IoU and the top-k
candidates returned in a ``SearchResult``.

Encoder work is done once: the query's features once per query, each window's once per (raster file,
window, precision) and kept in an LRU cache across queries, because the DINOv2 encoder treats each image
of its batch on its own and ``GAGeo.encode`` returns per-view ``reference*`` / ``query*`` tensors
(contracts §2; the predictor's cache relies on the same). The backbone itself mixes the two views, so it
runs for every (query, window). ``precision="bf16"`` runs encoder and network under
``gageo.utils.precision.inference_autocast``; outputs are cast to float32 before any mapping.

``gageo.search.batch.search_batch(searcher, queries, area)`` answers many queries against one raster through
Lightning's predict loop, so ``Trainer(devices=N, strategy="ddp")`` spreads the work; one CPU process is the
default.
"""

from __future__ import annotations

import hashlib
import math
import os
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gageo.data.transforms import image_to_tensor, resize_rgb
from gageo.inference.errors import PredictInputError
from gageo.inference.requests import describe, make_request, read_image, read_mask, validate_request
from gageo.models.io import net_inputs
from gageo.postprocess import select_best
from gageo.search.geometry import (
    Candidate,
    box_to_map,
    heading_from_rotation_deg,
    mask_footprint,
    merge_candidates,
)
from gageo.search.grid import SearchWindow, window_grid, window_side_px, windows_near
from gageo.search.raster import AreaRaster, RasterError, apply, open_area, read_window
from gageo.utils.precision import check_inference_precision, inference_autocast

__all__ = ["AreaSearcher", "PreparedQuery", "Prior", "SearchResult", "SearchSettings", "default_model_gsd_m",
           "prepare_query"]


def default_model_gsd_m() -> float:
    """The ground resolution GAGeo's laptop checkpoints were trained at: SynthCity's satellite GSD."""
    from gageo.synthcity.settings import SynthCitySettings

    return SynthCitySettings().gsd


@dataclass(frozen=True)
class SearchSettings:
    """How an area is searched; see ``conf/search.yaml`` for each field."""

    model_gsd_m: float = field(default_factory=default_model_gsd_m)
    window_m: float | None = None          # default: model side S x model_gsd_m
    overlap: float = 0.5
    top_k: int = 5
    nms_iou: float = 0.3
    batch_size: int = 16
    precision: str = "fp32"
    resampling: str = "bilinear"
    mask_threshold: float = 0.0
    cache_windows: int = 4096

    def __post_init__(self) -> None:
        # checked at construction, so a bad value names its key instead of giving an empty or odd result
        # (batch_size=-1 used to run no window at all and answer with no candidate)
        _check_setting("model_gsd_m", self.model_gsd_m, "a number > 0 (metres per model input pixel)", _positive)
        if self.window_m is not None:
            _check_setting("window_m", self.window_m, "null or a number > 0 (metres)", _positive)
        _check_setting("overlap", self.overlap, "a number in [0, 1)", lambda v: _number(v) and 0 <= v < 1)
        _check_setting("top_k", self.top_k, "a whole number >= 1", lambda v: _whole(v) and v >= 1)
        _check_setting("nms_iou", self.nms_iou, "a number in [0, 1]", lambda v: _number(v) and 0 <= v <= 1)
        _check_setting("batch_size", self.batch_size, "a whole number >= 1", lambda v: _whole(v) and v >= 1)
        _check_setting("precision", self.precision, "fp32 or bf16", lambda v: v in ("fp32", "bf16"))
        from rasterio.enums import Resampling

        names = sorted(r.name for r in Resampling)
        _check_setting("resampling", self.resampling, f"one of {', '.join(names)}", lambda v: v in names)
        _check_setting("mask_threshold", self.mask_threshold, "a finite number (a mask logit)",
                       lambda v: _number(v) and math.isfinite(v))
        _check_setting("cache_windows", self.cache_windows, "a whole number >= 0", lambda v: _whole(v) and v >= 0)


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _whole(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _positive(value: Any) -> bool:
    return _number(value) and math.isfinite(value) and value > 0


def _check_setting(key: str, value: Any, expected: str, ok: Any) -> None:
    if not ok(value):
        raise PredictInputError(f"search.{key}={value!r}: expected {expected} (conf/search.yaml)")


@dataclass(frozen=True)
class Prior:
    """An approximate position (map coordinates of the raster's CRS) and a search radius in metres."""

    x: float
    y: float
    radius_m: float

    def __post_init__(self) -> None:
        if not _positive(self.radius_m):
            raise PredictInputError(f"prior.radius_m={self.radius_m!r}: expected a number > 0 (metres)")
        if not all(_number(v) and math.isfinite(v) for v in (self.x, self.y)):
            raise PredictInputError(f"prior: the centre ({self.x!r}, {self.y!r}) must be finite map coordinates")

    @classmethod
    def from_lonlat(cls, lon: float, lat: float, radius_m: float, crs: Any) -> Prior:
        from rasterio.warp import transform

        xs, ys = transform("EPSG:4326", crs, [float(lon)], [float(lat)])
        return cls(float(xs[0]), float(ys[0]), float(radius_m))


@dataclass
class PreparedQuery:
    """A validated query with its prompt, at the model side S."""

    id: str
    source: str                 # file path or "<array ...>"
    prompt_type: str
    prompt_original: Any        # point / box tuple, or "mask: <file>" description
    prompt: Tensor              # [2] / [4] / [1,S,S] in S-pixels
    image: Tensor               # [3,S,S] in [0,1]
    cache_key: tuple
    query_size: tuple[int, int]


def _image_key(source: Any) -> tuple:
    if isinstance(source, np.ndarray):
        return ("array", source.shape, hashlib.blake2b(source.tobytes(), digest_size=16).hexdigest())
    p = Path(source).resolve()
    st = p.stat()
    return (str(p), st.st_size, st.st_mtime_ns)


def prepare_query(query: Any, image_size: int, *, point: Any = None, box: Any = None, mask: Any = None,
                  id: str | None = None, where: str = "request", base_dir: Path | None = None) -> PreparedQuery:
    """Validate one query and its prompt (original query pixels) and scale both to the model side S.

    The pair checks of ``gageo.inference.requests`` are reused with the query standing in for the
    reference: an area search has no reference image, only the raster."""
    req = validate_request(make_request(query, query, point=point, box=box, mask=mask, id=id, where=where,
                                        base_dir=base_dir))
    rgb = read_image(req.query, where, "query")
    h, w = rgb.shape[:2]
    s = image_size
    sx, sy = s / w, s / h
    if req.prompt_type == "point":
        x, y = req.point  # type: ignore[misc]
        prompt = torch.tensor([x * sx, y * sy], dtype=torch.float32)
        original: Any = list(req.point)  # type: ignore[arg-type]
    elif req.prompt_type == "box":
        x, y, bw, bh = req.box  # type: ignore[misc]
        prompt = torch.tensor([x * sx, y * sy, bw * sx, bh * sy], dtype=torch.float32)
        original = list(req.box)  # type: ignore[arg-type]
    else:
        full = read_mask(req.mask, (w, h), where)  # type: ignore[arg-type]
        small = cv2.resize(full.astype(np.uint8), (s, s), interpolation=cv2.INTER_NEAREST)
        prompt = torch.from_numpy(small.astype(np.float32))[None]
        original = describe(req.mask)
    return PreparedQuery(req.id, describe(req.query), req.prompt_type, original, prompt,
                         image_to_tensor(resize_rgb(rgb, s, "cv2")), _image_key(req.query), (w, h))


@dataclass
class SearchResult:
    """The answer of one query against one area; candidates best first."""

    query: PreparedQuery
    area: AreaRaster
    candidates: list[Candidate]
    windows_total: int
    windows_searched: int
    window_side_px: int
    window_m: float
    prior: Prior | None
    seconds: float
    precision: str
    checkpoint: str | None = None
    raw_candidates: int = 0          # window answers before merging

    def to_json(self) -> dict[str, Any]:
        from gageo.search.output import result_record

        return result_record(self)

    def to_geojson(self) -> dict[str, Any]:
        from gageo.search.output import result_geojson

        return result_geojson(self)


def encode_images(net: nn.Module, images: Tensor) -> list[dict[str, Tensor]]:
    """Per-image encoder features (suffix -> tensor) of ``images`` [N,3,S,S], through ``net.encode`` with
    the images split over its two view slots (the encoder treats each image on its own)."""
    n = images.shape[0]
    half = (n + 1) // 2
    ref, qry = images[:half], images[half:]
    if qry.shape[0] < half:  # odd count: the query slot gets one image twice
        qry = torch.cat([qry, images[:1]])
    feats = net.encode(qry, ref)
    ref_keys = sorted(k.removeprefix("reference") for k in feats if k.startswith("reference"))
    qry_keys = sorted(k.removeprefix("query") for k in feats if k.startswith("query"))
    if not ref_keys or ref_keys != qry_keys or 2 * len(ref_keys) != len(feats):
        raise TypeError(f"{type(net).__name__}.encode() must return per-view 'reference*' / 'query*' tensors "
                        f"(contracts §2) for area search to cache window features; got {sorted(feats)}")
    out = [{s: feats["reference" + s][i].clone() for s in ref_keys} for i in range(half)]
    out += [{s: feats["query" + s][j].clone() for s in ref_keys} for j in range(n - half)]
    return out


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
        from dataclasses import replace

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
        self.net = predictor.net.eval()
        self.image_size = predictor.image_size
        self.device = predictor.device
        self.checkpoint = predictor.checkpoint
        self._window_cache: OrderedDict[tuple, dict[str, Tensor]] = OrderedDict()
        self._query_cache: OrderedDict[tuple, dict[str, Tensor]] = OrderedDict()
        self.encoded_windows = 0   # windows that went through the encoder (cache misses); for tests / logs
        self.encoded_queries = 0

    # ------------------------------------------------------------------ planning
    def plan(self, area: str | os.PathLike | AreaRaster, prior: Prior | None = None
             ) -> tuple[AreaRaster, list[SearchWindow], list[SearchWindow]]:
        """(raster, every window, the windows to run) for an area and an optional prior."""
        raster = area if isinstance(area, AreaRaster) else open_area(area)
        side = window_side_px(raster, self.image_size, self.settings.model_gsd_m, self.settings.window_m)
        windows = window_grid(raster, self.image_size, side, self.settings.overlap)
        chosen = windows if prior is None else windows_near(windows, (prior.x, prior.y), prior.radius_m)
        if not chosen:
            left, bottom, right, top = raster.bounds
            raise RasterError(f"area raster {raster.path}: the prior disc ({prior.x:.1f}, {prior.y:.1f}) r "
                              f"{prior.radius_m:g} m meets none of its windows (bounds x {left:.1f}..{right:.1f}, "
                              f"y {bottom:.1f}..{top:.1f} in {raster.crs_string})")
        return raster, windows, chosen

    def window_side_m(self, raster: AreaRaster) -> float:
        return window_side_px(raster, self.image_size, self.settings.model_gsd_m, self.settings.window_m) \
            * raster.pixel_size_m

    # ------------------------------------------------------------------ features
    def _autocast(self):
        return inference_autocast(self.settings.precision, self.device.type)

    def query_features(self, query: PreparedQuery) -> dict[str, Tensor]:
        key = (query.cache_key, self.settings.precision)
        if key not in self._query_cache:
            with torch.inference_mode(), self._autocast():
                self._query_cache[key] = encode_images(self.net, query.image[None].to(self.device))[0]
            self.encoded_queries += 1
            while len(self._query_cache) > 64:
                self._query_cache.popitem(last=False)
        self._query_cache.move_to_end(key)
        return self._query_cache[key]

    def window_features(self, raster: AreaRaster, windows: Sequence[SearchWindow], images: Tensor
                        ) -> list[dict[str, Tensor]]:
        """Encoder features of the windows (``images`` [N,3,S,S]), from the cache where they were seen."""
        keys = [(str(raster.path.resolve()), raster.mtime_ns, w.key, self.settings.resampling,
                 self.settings.precision) for w in windows]
        missing = [i for i, k in enumerate(keys) if k not in self._window_cache]
        if missing:
            with torch.inference_mode(), self._autocast():
                feats = encode_images(self.net, images[missing].to(self.device))
            for i, f in zip(missing, feats, strict=True):
                self._window_cache[keys[i]] = f
            self.encoded_windows += len(missing)
        for k in keys:
            self._window_cache.move_to_end(k)
        out = [self._window_cache[k] for k in keys]
        while len(self._window_cache) > max(self.settings.cache_windows, len(keys)):
            self._window_cache.popitem(last=False)
        return out

    # ------------------------------------------------------------------ forward + decoding
    def forward_windows(self, query: PreparedQuery, raster: AreaRaster, windows: Sequence[SearchWindow],
                        images: Tensor) -> list[Candidate]:
        """One forward of ``query`` against ``windows`` (their S x S images [N,3,S,S] in [0,1]); one
        undeduplicated candidate per window."""
        n = len(windows)
        qf = self.query_features(query)
        wf = self.window_features(raster, windows, images)
        suffixes = list(qf)
        features = {**{"reference" + s: torch.stack([f[s] for f in wf]) for s in suffixes},
                    **{"query" + s: qf[s][None].expand(n, *qf[s].shape) for s in suffixes}}
        inputs = net_inputs(query.image[None].expand(n, -1, -1, -1).to(self.device), images.to(self.device),
                            query.prompt_type, query.prompt[None].expand(n, *query.prompt.shape).to(self.device),
                            encoder_features=features)
        with torch.inference_mode(), self._autocast():
            out = self.net(inputs, return_aux=False)
        return [self.decode(out, i, w) for i, w in enumerate(windows)]

    def decode(self, out: dict[str, Tensor], i: int, window: SearchWindow) -> Candidate:
        from shapely.geometry import box as shapely_box

        s = self.image_size
        t = window.model_transform
        best = select_best({key: out[key][i : i + 1] for key in ("pred_boxes", "bbox_scores", "mask_logits")})
        k = int(best.index[0])
        box = box_to_map(best.box_cxcywh[0].float().tolist(), s, t)
        logits = best.mask_logits[0].float()
        if logits.shape[-1] != s:
            logits = F.interpolate(logits[None, None], size=(s, s), mode="bilinear", align_corners=False)[0, 0]
        footprint, parts, area_m2 = mask_footprint((logits > self.settings.mask_threshold).cpu().numpy(), t)
        if footprint is None:  # an empty mask: the box stands for the footprint (mask_parts = 0 says so)
            footprint = shapely_box(*box)
        px, py = (float(v) * s for v in out["position"][i].float())
        rotation = out["rotation_matrix"][i].float().cpu().numpy()
        return Candidate(
            score=float(best.score[0].float()), footprint=footprint, box=box, camera_xy=apply(t, px, py),
            heading_deg=heading_from_rotation_deg(rotation), window=window.index, window_box=window.map_box(),
            mask_parts=parts, mask_area_m2=area_m2, yaw_deg=math.degrees(float(out["yaw"][i])),
            pitch_deg=math.degrees(float(out["pitch"][i])), roll_deg=math.degrees(float(out["roll"][i])),
            object_query=k)

    def read_windows(self, ds: Any, raster: AreaRaster, windows: Sequence[SearchWindow]) -> Tensor:
        return torch.stack([image_to_tensor(read_window(ds, raster, w.col_off, w.row_off, w.size_px, w.size_px,
                                                        self.image_size, self.settings.resampling))
                            for w in windows])

    def finish(self, query: PreparedQuery, raster: AreaRaster, windows: list[SearchWindow],
               chosen: list[SearchWindow], raw: list[Candidate], prior: Prior | None, seconds: float,
               top_k: int | None = None) -> SearchResult:
        k = self.settings.top_k if top_k is None else top_k
        return SearchResult(query, raster, merge_candidates(raw, self.settings.nms_iou, k), len(windows),
                            len(chosen), chosen[0].size_px, chosen[0].size_px * raster.pixel_size_m, prior, seconds,
                            self.settings.precision, self.checkpoint, len(raw))

    # ------------------------------------------------------------------ public API
    def search(self, query: Any, area: str | os.PathLike | AreaRaster, *, point: Any = None, box: Any = None,
               mask: Any = None, prior: Prior | None = None, top_k: int | None = None, id: str | None = None,
               where: str = "request") -> SearchResult:
        """Search one query (file, array or PIL image; one prompt in its own pixels) in ``area``."""
        import rasterio

        t0 = time.perf_counter()
        prepared = query if isinstance(query, PreparedQuery) else prepare_query(
            query, self.image_size, point=point, box=box, mask=mask, id=id, where=where)
        raster, windows, chosen = self.plan(area, prior)
        raw: list[Candidate] = []
        with rasterio.open(raster.path) as ds:
            for start in range(0, len(chosen), self.settings.batch_size):
                part = chosen[start : start + self.settings.batch_size]
                raw += self.forward_windows(prepared, raster, part, self.read_windows(ds, raster, part))
        return self.finish(prepared, raster, windows, chosen, raw, prior, time.perf_counter() - t0, top_k)
