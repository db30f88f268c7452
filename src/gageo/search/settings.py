"""How an area search is configured: ``SearchSettings`` (a field per key of ``conf/search.yaml``), its checks.

Every value is checked when the settings are built, so a bad one is refused with a ``PredictInputError`` that
names its ``search.<key>``, the value and what was expected, instead of giving an empty or odd result later
(the checks that need the raster or the network, a stride over the window side or a contrastive score
without a contrastive head, are ``AreaSearcher``'s). The small predicates (``is_number``, ``is_whole``,
``is_positive``) and ``check_setting`` are shared with the other checked inputs of a search (``Prior``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from gageo.inference.errors import PredictInputError

# how the windows' answers are ordered before merging (gageo.search.geometry.rank_scores):
# objectness: the best object query's objectness alone; objectness_and_coarse: its z-score over the query's
# searched windows plus coarse_weight times the z-score of the window's coarse score, and, with a prior,
# prior_weight times the z-score of minus the distance from the prior's centre to the answer's footprint
RANK_BY = ("objectness", "objectness_and_coarse")

__all__ = ["RANK_BY", "SearchSettings", "check_setting", "default_model_gsd_m", "is_number", "is_positive", "is_whole"]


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
    stride_m: float | None = None          # default: window x (1 - overlap)
    coarse_top_k: int | None = None        # None / 0: no coarse stage (every window through the full net)
    coarse_score: str = "encoder"
    coarse_pool: int = 1
    min_score: float | None = None         # None: always return top_k candidates
    rank_by: str = "objectness_and_coarse"  # objectness | objectness_and_coarse (RANK_BY)
    coarse_weight: float = 1.0             # the coarse score's weight in objectness_and_coarse (>= 0)
    prior_weight: float = 1.0              # with a prior: the weight of -(distance to the fix) in it (>= 0)

    def __post_init__(self) -> None:
        # checked at construction, so a bad value names its key instead of giving an empty or odd result
        # (batch_size=-1 used to run no window at all and answer with no candidate)
        check_setting("model_gsd_m", self.model_gsd_m, "a number > 0 (metres per model input pixel)", is_positive)
        if self.window_m is not None:
            check_setting("window_m", self.window_m, "null or a number > 0 (metres)", is_positive)
        check_setting("overlap", self.overlap, "a number in [0, 1)", lambda v: is_number(v) and 0 <= v < 1)
        check_setting("top_k", self.top_k, "a whole number >= 1", lambda v: is_whole(v) and v >= 1)
        check_setting("nms_iou", self.nms_iou, "a number in [0, 1]", lambda v: is_number(v) and 0 <= v <= 1)
        check_setting("batch_size", self.batch_size, "a whole number >= 1", lambda v: is_whole(v) and v >= 1)
        check_setting("precision", self.precision, "fp32 or bf16", lambda v: v in ("fp32", "bf16"))
        from rasterio.enums import Resampling

        names = sorted(r.name for r in Resampling)
        check_setting("resampling", self.resampling, f"one of {', '.join(names)}", lambda v: v in names)
        check_setting("mask_threshold", self.mask_threshold, "a finite number (a mask logit)",
                      lambda v: is_number(v) and math.isfinite(v))
        check_setting("cache_windows", self.cache_windows, "a whole number >= 0", lambda v: is_whole(v) and v >= 0)
        if self.stride_m is not None:  # its upper bound (the window side) is checked against the raster
            check_setting("stride_m", self.stride_m, "null or a number > 0 (metres, at most the window side)",
                          is_positive)
        if self.coarse_top_k is not None:
            check_setting("coarse_top_k", self.coarse_top_k, "null or 0 (off) or a whole number >= 1 (windows "
                          "kept for the full network)", lambda v: is_whole(v) and v >= 0)
        from gageo.search.coarse import COARSE_SCORES

        check_setting("coarse_score", self.coarse_score, " or ".join(COARSE_SCORES), lambda v: v in COARSE_SCORES)
        check_setting("coarse_pool", self.coarse_pool, "a whole number >= 1 (patches a side)",
                      lambda v: is_whole(v) and v >= 1)
        if self.min_score is not None:
            check_setting("min_score", self.min_score, "null or a number in [0, 1] (a score)",
                          lambda v: is_number(v) and 0 <= v <= 1)
        check_setting("rank_by", self.rank_by, " or ".join(RANK_BY), lambda v: v in RANK_BY)
        check_setting("coarse_weight", self.coarse_weight, "a finite number >= 0",
                      lambda v: is_number(v) and math.isfinite(v) and v >= 0)
        check_setting("prior_weight", self.prior_weight, "a finite number >= 0",
                      lambda v: is_number(v) and math.isfinite(v) and v >= 0)

    @property
    def coarse(self) -> bool:
        """Whether the coarse stage runs (``coarse_top_k`` >= 1)."""
        return bool(self.coarse_top_k)

    @property
    def needs_coarse_scores(self) -> bool:
        """Whether every searched window gets a coarse score: for the coarse stage, or for the ranking."""
        return self.coarse or self.rank_by == "objectness_and_coarse"


def is_number(value: Any) -> bool:
    """An int or a float, not a bool (``True`` is an int to Python, never a setting's number)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def is_whole(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def is_positive(value: Any) -> bool:
    return is_number(value) and math.isfinite(value) and value > 0


def check_setting(key: str, value: Any, expected: str, ok: Any) -> None:
    """Refuse ``search.<key>=value`` unless ``ok(value)``, naming the key, the value and ``expected``."""
    if not ok(value):
        raise PredictInputError(f"search.{key}={value!r}: expected {expected} (conf/search.yaml)")
