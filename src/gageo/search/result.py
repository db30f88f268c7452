"""What one area search answers, with the record of its stages: ``SearchResult``.

Beside the candidates (best first, those under ``min_score`` dropped, "not found" when none is left) a
result keeps what each stage did, so a reader can tell a miss of the coarse stage from one of the network:
the windows of the raster's grid (``windows_total``), those the prior left (``windows_searched``, which the
coarse stage scores), those the full network ran on (``windows_full``, their grid indices ``full_windows``),
the coarse score of each scored window (``coarse_scores``), the best window answer's score before
``min_score`` (``best_score``) and the wall seconds of planning, the coarse stage, the full network and
merging (``stage_seconds``). ``AreaSearcher.finish`` fills it in; ``gageo.search.output`` writes it (GeoJSON,
JSON, the overview, the lines of ``search.log``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from gageo.search.geometry import Candidate
from gageo.search.query import PreparedQuery, Prior
from gageo.search.raster import AreaRaster
from gageo.search.settings import SearchSettings

__all__ = ["SearchResult"]


@dataclass
class SearchResult:
    """The answer of one query against one area; candidates best first.

    ``windows_total``: the raster's grid; ``windows_searched``: those the prior left (all without one), which
    the coarse stage scores; ``windows_full``: those the full network ran on (``full_windows``, grid indices);
    ``coarse_scores``: grid index -> coarse score (empty when the coarse stage is off or kept every window).
    ``best_score``: the best window answer's score before ``min_score`` dropped any; ``found``: a candidate
    is left. ``stage_seconds``: wall time of planning, the coarse stage, the full network and merging."""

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
    windows_full: int = 0
    full_windows: list[int] = field(default_factory=list)
    coarse_scores: dict[int, float] = field(default_factory=dict)
    best_score: float | None = None
    min_score: float | None = None
    stage_seconds: dict[str, float] = field(default_factory=dict)
    settings: SearchSettings | None = None

    @property
    def found(self) -> bool:
        return bool(self.candidates)

    def to_json(self) -> dict[str, Any]:
        from gageo.search.output import result_record

        return result_record(self)

    def to_geojson(self) -> dict[str, Any]:
        from gageo.search.output import result_geojson

        return result_geojson(self)
