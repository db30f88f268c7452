"""``search.rank_by``: ordering window answers by objectness alone or together with the coarse score (issue 35).

By hand: ``rank_scores`` standardises each score over a query's windows. Planted: a raster holds the
prompted red building and a slightly larger blue decoy (1.3 times its area) that a stub network finds just as readily (its objectness is
the fraction of "object" pixels, red or blue, so the decoy scores higher); the query shows red. Ranked by
objectness the decoy comes first; adding the coarse score, whose encoder tokens are the patches' true
colours (a red query patch matches only the red building with cosine 1), puts the red building first,
while every candidate's ``score`` stays its objectness.
"""

from __future__ import annotations

import numpy as np
import pytest

rasterio = pytest.importorskip("rasterio")
pytest.importorskip("shapely")

from shapely.geometry import Polygon  # noqa: E402

from gageo.inference.errors import PredictInputError  # noqa: E402
from gageo.search import AreaSearcher, SearchSettings, prepare_query  # noqa: E402
from gageo.search.batch import search_batch  # noqa: E402
from gageo.search.geometry import Candidate, merge_candidates, rank_scores  # noqa: E402
from test_search import GSD, ORIGIN, TARGET_PX, _target_polygon, _write_tif, one_thread  # noqa: E402, F401
from test_search_two_stage import TokenStub, red_query_image, red_target_rgb  # noqa: E402

DECOY_PX = (40, 200, 64, 226)  # raster pixels (col0, row0, col1, row1) of the blue decoy (1.3x the red area), far away


class DecoyStub(TokenStub):
    """TokenStub for which blue pixels are object pixels too (the decoy), while its patch tokens keep the
    true colours (so only the coarse score can tell red from blue)."""

    def encode(self, query_image, reference_image):
        out = super().encode(query_image, reference_image)
        # both view slots: the search encodes windows in either slot (gageo.inference.pipeline.encode_images)
        for key in ("reference_pixels", "query_pixels"):
            pixels = out[key].clone()
            blue = (pixels[:, 2] > 0.8) & (pixels[:, 0] < 0.2) & (pixels[:, 1] < 0.2)
            pixels[:, 0][blue], pixels[:, 2][blue] = 230 / 255, 20 / 255  # seen as red by RedStub.forward
            out[key] = pixels
        return out


@pytest.fixture(scope="module")
def decoy_tif(tmp_path_factory):
    rgb = red_target_rgb(1)
    c0, r0, c1, r1 = DECOY_PX
    rgb[r0:r1, c0:c1] = (20, 20, 230)
    return _write_tif(tmp_path_factory.mktemp("decoy") / "ortho.tif", rgb)


@pytest.fixture(scope="module")
def red_query() -> np.ndarray:
    return red_query_image()


def _search(area, query, **settings):
    searcher = AreaSearcher(DecoyStub(), SearchSettings(model_gsd_m=GSD, overlap=0.5, batch_size=8, **settings))
    return searcher, searcher.search(query, area, point=(60, 45))


def _decoy_polygon() -> Polygon:
    c0, r0, c1, r1 = DECOY_PX
    x0, y0 = ORIGIN[0] + c0 * GSD, ORIGIN[1] - r0 * GSD
    x1, y1 = ORIGIN[0] + c1 * GSD, ORIGIN[1] - r1 * GSD
    return Polygon([(x0, y0), (x1, y0), (x1, y1), (x0, y1)])


def _is(candidate, polygon) -> bool:
    return candidate.footprint.symmetric_difference(polygon).area < 1e-6


def test_rank_scores_by_hand():
    # objectness 0.5, 0.6, 0.7: mean 0.6, population std sqrt(0.02 / 3); coarse 0.9, 0.1, 0.5: mean 0.5,
    # std sqrt(0.32 / 3)
    so, sc = (0.02 / 3) ** 0.5, (0.32 / 3) ** 0.5
    expected = [-0.1 / so + 2 * 0.4 / sc, 0.0 + 2 * -0.4 / sc, 0.1 / so + 0.0]
    np.testing.assert_allclose(rank_scores([0.5, 0.6, 0.7], [0.9, 0.1, 0.5], 2.0), expected, rtol=1e-12)
    # one window, or scores all alike: nothing to standardise, every rank score is 0
    assert rank_scores([0.8], [0.3], 1.0) == [0.0]
    assert rank_scores([0.4, 0.4], [0.2, 0.9], 0.0) == [0.0, 0.0]
    with pytest.raises(ValueError, match="2 objectness values for 3 coarse scores"):
        rank_scores([0.1, 0.2], [0.1, 0.2, 0.3], 1.0)
    # with a prior: + prior_weight * z(-distance); distances 10, 20, 60 m: mean 30, std sqrt(1400 / 3)
    sd = (1400 / 3) ** 0.5
    with_prior = rank_scores([0.5, 0.6, 0.7], [0.9, 0.1, 0.5], 2.0, [10.0, 20.0, 60.0], 0.5)
    np.testing.assert_allclose(with_prior, [e + 0.5 * d / sd for e, d in zip(expected, [20.0, 10.0, -30.0])],
                               rtol=1e-12)
    with pytest.raises(ValueError, match="3 objectness values for 2 prior distances"):
        rank_scores([0.5, 0.6, 0.7], [0.9, 0.1, 0.5], 1.0, [1.0, 2.0], 1.0)


def test_merge_orders_by_rank_score_where_set_and_keeps_the_score():
    square = Polygon([(0, 0), (10, 0), (10, 10), (0, 10)])
    other = Polygon([(100, 0), (110, 0), (110, 10), (100, 10)])
    common = dict(box=(0, 0, 1, 1), camera_xy=(0, 0), heading_deg=None, window_box=(0, 0, 1, 1))
    strong = Candidate(score=0.9, footprint=square, window=0, rank_score=-1.0, **common)
    weak = Candidate(score=0.2, footprint=other, window=1, rank_score=2.0, **common)
    dup = Candidate(score=0.1, footprint=other, window=2, rank_score=1.0, **common)
    merged = merge_candidates([strong, weak, dup], nms_iou=0.3)
    assert [c.window for c in merged] == [1, 0] and merged[0].merged == 1 and merged[0].score == 0.2
    plain = merge_candidates([Candidate(score=c.score, footprint=c.footprint, window=c.window, **common)
                              for c in (strong, weak, dup)], nms_iou=0.3)
    assert [c.window for c in plain] == [0, 1]


def test_the_coarse_score_lifts_the_prompted_building_over_a_likelier_decoy(decoy_tif, red_query):
    _, by_objectness = _search(decoy_tif, red_query, rank_by="objectness")
    assert _is(by_objectness.candidates[0], _decoy_polygon())            # the decoy's objectness is higher
    assert by_objectness.coarse_scores == {} and by_objectness.candidates[0].rank_score is None
    searcher, fused = _search(decoy_tif, red_query, rank_by="objectness_and_coarse", coarse_weight=1.0)
    assert _is(fused.candidates[0], _target_polygon())
    # the coarse score is computed for every searched window, though no coarse stage runs
    assert fused.windows_full == fused.windows_searched == len(fused.coarse_scores) == 35
    # the score stays the objectness: the same window gives the same score under either ranking
    score_of = {c.window: c.score for c in by_objectness.candidates}
    assert all(score_of.get(c.window, c.score) == c.score for c in fused.candidates)
    assert by_objectness.candidates[0].score > fused.candidates[0].score
    ranks = [c.rank_score for c in fused.candidates]
    assert all(r is not None for r in ranks) and ranks == sorted(ranks, reverse=True)
    # weight 0: the objectness z-score alone, the objectness order
    _, zero = _search(decoy_tif, red_query, rank_by="objectness_and_coarse", coarse_weight=0.0)
    assert [c.window for c in zero.candidates] == [c.window for c in by_objectness.candidates]
    # batch mode (the evaluation's path) ranks the same way
    batch = search_batch(searcher, [prepare_query(red_query, 112, point=(60, 45), id="q")], decoy_tif,
                         progress=False)
    assert [c.window for c in batch[0].candidates] == [c.window for c in fused.candidates]
    assert [c.rank_score for c in batch[0].candidates] == ranks


def test_with_a_coarse_stage_the_ranking_standardises_over_the_windows_that_ran(decoy_tif, red_query):
    _, res = _search(decoy_tif, red_query, rank_by="objectness_and_coarse", coarse_top_k=6)
    assert res.windows_full == 6 and len(res.coarse_scores) == 35 and _is(res.candidates[0], _target_polygon())


def test_a_prior_ranks_nearer_answers_higher(decoy_tif, red_query):
    """A prior whose disc admits every window, centred on the decoy: with prior_weight 0 the ranking is the
    one without a prior (the red building first); weighted, the decoy next to the fix comes first."""
    from gageo.search import Prior

    decoy = _decoy_polygon().centroid
    prior = Prior(decoy.x, decoy.y, 400.0)
    for weight, expected in ((0.0, _target_polygon()), (5.0, _decoy_polygon())):
        searcher = AreaSearcher(DecoyStub(), SearchSettings(model_gsd_m=GSD, overlap=0.5, batch_size=8,
                                                            prior_weight=weight))
        res = searcher.search(red_query, decoy_tif, point=(60, 45), prior=prior)
        assert res.windows_searched == 35 and _is(res.candidates[0], expected), weight
    # rank_by=objectness ignores the weight: the prior only limits the windows
    searcher = AreaSearcher(DecoyStub(), SearchSettings(model_gsd_m=GSD, overlap=0.5, rank_by="objectness",
                                                        prior_weight=5.0))
    res = searcher.search(red_query, decoy_tif, point=(60, 45), prior=Prior(decoy.x, decoy.y, 400.0))
    assert res.candidates[0].rank_score is None


@pytest.mark.parametrize(("key", "value", "expected"), [
    ("rank_by", "coarse", r"search\.rank_by='coarse': expected objectness or objectness_and_coarse"),
    ("coarse_weight", -0.5, r"search\.coarse_weight=-0\.5: expected a finite number >= 0"),
    ("coarse_weight", float("inf"), r"search\.coarse_weight=inf"),
    ("coarse_weight", True, r"search\.coarse_weight=True"),
    ("prior_weight", -1.0, r"search\.prior_weight=-1\.0: expected a finite number >= 0"),
])
def test_ranking_settings_are_checked_naming_their_key(key, value, expected):
    with pytest.raises(PredictInputError, match=expected):
        SearchSettings(**{"model_gsd_m": GSD, key: value})


def test_the_default_ranking_without_patch_tokens_says_what_to_set(decoy_tif, red_query):
    from test_search import RedStub

    assert SearchSettings(model_gsd_m=GSD).rank_by == "objectness_and_coarse"   # the default (docs/search.md)
    searcher = AreaSearcher(RedStub(), SearchSettings(model_gsd_m=GSD, overlap=0.5))
    with pytest.raises(PredictInputError, match=r"no query_tokens .* search\.rank_by=objectness and no coarse stage"):
        searcher.search(red_query, decoy_tif, point=(60, 45))
