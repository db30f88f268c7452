"""What one area search is asked: the query photo and its prompt (``PreparedQuery``), an optional ``Prior``.

``prepare_query`` checks a query and its one prompt (point, box or mask, in the photo's own pixels) with the
pair checks of ``gageo.inference.requests``, the query standing in for the reference (an area search has no
reference image, only the raster), and prepares image and prompt at the model side S as the inference
pipeline prepares a predicted pair's; the image's cache key lets the searcher encode it once across
searches. A ``Prior`` is an approximate position in the raster's map CRS with a search radius, checked when
it is built; ``AreaSearcher.plan`` keeps the windows that meet its disc.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import Tensor

from gageo.inference.errors import PredictInputError
from gageo.inference.pipeline import prepare_image, prepare_prompt
from gageo.inference.requests import describe, make_request, validate_request
from gageo.search.settings import is_number, is_positive

__all__ = ["PreparedQuery", "Prior", "prepare_query"]


@dataclass(frozen=True)
class Prior:
    """An approximate position (map coordinates of the raster's CRS) and a search radius in metres."""

    x: float
    y: float
    radius_m: float

    def __post_init__(self) -> None:
        if not is_positive(self.radius_m):
            raise PredictInputError(f"prior.radius_m={self.radius_m!r}: expected a number > 0 (metres)")
        if not all(is_number(v) and math.isfinite(v) for v in (self.x, self.y)):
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


def prepare_query(query: Any, image_size: int, *, point: Any = None, box: Any = None, mask: Any = None,
                  id: str | None = None, where: str = "request", base_dir: Path | None = None) -> PreparedQuery:
    """Validate one query and its prompt (original query pixels) and scale both to the model side S.

    The pair checks of ``gageo.inference.requests`` are reused with the query standing in for the
    reference: an area search has no reference image, only the raster. Image and prompt are prepared by the
    inference pipeline, as a predicted pair's."""
    req = validate_request(make_request(query, query, point=point, box=box, mask=mask, id=id, where=where,
                                        base_dir=base_dir))
    image = prepare_image(req.query, image_size, where, "query")
    prompt = prepare_prompt(req, image.size, image_size)
    original = describe(req.mask) if req.prompt_type == "mask" else list(prompt.original)
    return PreparedQuery(req.id, describe(req.query), req.prompt_type, original, prompt.tensor, image.tensor,
                         image.key, image.size)
