"""Two-stage area search, "not found", what the user sees and the evaluation (issue 35 items 2-5).

The stub of ``test_search`` (the object is the red pixels of a window) gains encoder patch tokens (each
patch's mean colour), so the coarse stage's score is known by hand: a red query patch matches a red window
patch with cosine 1. A tiny untrained GAGeo checks the planted case on real encoder features (the query is
a window's own image: cosine 1 on that window) and the contrastive score against the network's own forward.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

rasterio = pytest.importorskip("rasterio")
pytest.importorskip("shapely")


from gageo.inference.errors import PredictInputError  # noqa: E402
from gageo.search import AreaSearcher, Prior, SearchSettings, axis_offsets, open_area, prepare_query  # noqa: E402
from gageo.search.batch import search_batch  # noqa: E402
from gageo.search.coarse import prompt_region, select_top_k  # noqa: E402
from gageo.search.output import draw_overview, result_geojson, result_record, scale_bar_m, search_log_lines  # noqa: E402
from test_search import GSD, ORIGIN, TARGET_PX, RedStub, _target_polygon, _write_tif, one_thread  # noqa: E402, F401


class TokenStub(RedStub):
    """RedStub whose encoder also gives patch tokens: each 14 px patch's mean RGB ([P², 3])."""

    def encode(self, query_image, reference_image):
        def tokens(images):
            pooled = torch.nn.functional.avg_pool2d(images, 14)         # [B, 3, 8, 8]
            return pooled.flatten(2).transpose(1, 2).contiguous()       # [B, 64, 3]

        return {**super().encode(query_image, reference_image), "reference_tokens": tokens(reference_image),
                "query_tokens": tokens(query_image)}


class CountingStub(TokenStub):
    """Counts the windows (batch rows) that went through the full network."""

    def __init__(self) -> None:
        super().__init__()
        self.rows = 0

    def forward(self, inputs, return_aux=None):
        self.rows += inputs["reference_image"].shape[0]
        return super().forward(inputs, return_aux)


def red_target_rgb(seed: int, red_cap: int | None = None) -> np.ndarray:
    """A 300 x 400 random grey-ish raster (red channel capped at ``red_cap`` if given) with the red building
    at ``TARGET_PX``."""
    rgb = np.random.default_rng(seed).integers(60, 160, size=(300, 400, 3), dtype=np.uint8)
    if red_cap is not None:
        rgb[..., 0] = np.minimum(rgb[..., 0], red_cap)
    c0, r0, c1, r1 = TARGET_PX
    rgb[r0:r1, c0:c1] = (230, 20, 20)
    return rgb


def red_query_image() -> np.ndarray:
    """A grey query photo with a red block under the prompt point (60, 45)."""
    q = np.full((90, 120, 3), 128, np.uint8)
    q[30:60, 40:80] = (230, 20, 20)
    return q


@pytest.fixture(scope="module")
def area_tif(tmp_path_factory) -> Path:
    return _write_tif(tmp_path_factory.mktemp("area2") / "ortho.tif", red_target_rgb(0, red_cap=150))


@pytest.fixture(scope="module")
def red_query() -> np.ndarray:
    return red_query_image()


def _searcher(net=None, **settings) -> AreaSearcher:
    return AreaSearcher(net or TokenStub(), SearchSettings(model_gsd_m=GSD, overlap=0.5, batch_size=8, **settings))


def _same(a, b) -> None:
    assert [c.score for c in a.candidates] == [c.score for c in b.candidates]
    assert all(x.footprint.wkb == y.footprint.wkb and x.camera_xy == y.camera_xy and x.window == y.window
               for x, y in zip(a.candidates, b.candidates, strict=True))


# ------------------------------------------------------------------------------------------ coarse stage
def test_coarse_off_and_k_at_least_the_windows_are_the_exhaustive_search(area_tif, red_query):
    exhaustive = _searcher(rank_by="objectness").search(red_query, area_tif, point=(60, 45))
    assert exhaustive.windows_full == exhaustive.windows_searched == 35 and exhaustive.coarse_scores == {}
    for k in (0, 35, 100):
        net = CountingStub()
        res = _searcher(net, coarse_top_k=k, rank_by="objectness").search(red_query, area_tif, point=(60, 45))
        _same(res, exhaustive)
        assert net.rows == 35 and res.full_windows == list(range(35))
    # with a prior, K >= the windows the prior leaves is again the exhaustive search of those windows
    target = _target_polygon()
    prior = Prior(target.centroid.x, target.centroid.y, 30.0)
    near = _searcher().search(red_query, area_tif, point=(60, 45), prior=prior)
    again = _searcher(coarse_top_k=near.windows_searched).search(red_query, area_tif, point=(60, 45), prior=prior)
    _same(again, near)


def test_coarse_k_runs_the_full_network_on_exactly_k_windows_and_ranks_the_red_ones_first(area_tif, red_query):
    net = CountingStub()
    searcher = _searcher(net, coarse_top_k=4)
    res = searcher.search(red_query, area_tif, point=(60, 45))
    assert net.rows == 4 and res.windows_full == 4 and len(res.full_windows) == 4
    assert res.windows_searched == 35 and len(res.coarse_scores) == 35
    # by hand: the query patch under the point is pure red (230, 20, 20)/255; a window holding a fully red
    # patch scores cosine 1, every other window lower (no other red in the raster)
    with rasterio.open(area_tif) as ds:
        windows = searcher.plan(area_tif)[1]
        images = searcher.read_windows(ds, open_area(area_tif), windows)
    red = torch.tensor([230, 20, 20]) / 255.0
    patches = torch.nn.functional.avg_pool2d(images, 14).flatten(2).transpose(1, 2)   # [35, 64, 3]
    expected = torch.nn.functional.cosine_similarity(patches, red[None, None], dim=-1).amax(1)
    got = torch.tensor([res.coarse_scores[w.index] for w in windows])
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=0)
    assert res.full_windows == sorted(torch.argsort(-expected, stable=True)[:4].tolist())
    assert res.candidates[0].footprint.symmetric_difference(_target_polygon()).area < 1e-6   # still found
    # batch mode keeps the same windows and answers
    batch = search_batch(searcher, [prepare_query(red_query, 112, point=(60, 45), id="a")], area_tif, progress=False)
    assert batch[0].full_windows == res.full_windows and set(batch[0].stage_seconds) == {"plan", "coarse", "full",
                                                                                         "merge"}
    _same(batch[0], res)


def test_planted_window_scores_cosine_one_on_real_encoder_features(area_tif):
    """The query is one window's own image: its prompt-region token is that window's token, so the encoder
    score of that window is 1 and K = 1 keeps it."""
    from gageo.models import build_gageo

    torch.manual_seed(0)
    net = build_gageo("tiny", image_size=112).eval()
    searcher = _searcher(net, coarse_top_k=1)
    area = open_area(area_tif)
    windows = searcher.plan(area)[1]
    j = 17
    with rasterio.open(area_tif) as ds:
        image = searcher.read_windows(ds, area, [windows[j]])[0]
    query = (image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    res = searcher.search(query, area, point=(50, 70))
    assert res.coarse_scores[j] == pytest.approx(1.0, abs=1e-5)
    assert max(v for i, v in res.coarse_scores.items() if i != j) < res.coarse_scores[j]
    assert res.full_windows == [j]


def test_contrastive_score_uses_the_networks_own_prompted_query_features(area_tif):
    """The contrastive query embedding is encoder_k of the self-paired query's backbone features over the
    prompt patch; the network's full forward on (query, query) gives those same features."""
    from gageo.models import build_gageo
    from gageo.models.io import net_inputs

    torch.manual_seed(1)
    net = build_gageo("tiny", image_size=112).eval()
    searcher = _searcher(net, coarse_top_k=3, coarse_score="contrastive")
    rng = np.random.default_rng(3)
    photo = rng.integers(0, 255, size=(112, 112, 3), dtype=np.uint8)
    query = prepare_query(photo, 112, point=(30, 60))
    embedding = searcher.coarse_query_embedding(query, searcher.query_features(query))
    with torch.inference_mode():
        out = net(net_inputs(query.image[None], query.image[None], "point", query.prompt[None]), return_aux=False)
    patch = (60 // 14) * 8 + 30 // 14
    with torch.inference_mode():
        expected = net.contrastive_head.encoder_k(out["query_features"][0, patch])
    torch.testing.assert_close(embedding, expected, atol=1e-5, rtol=1e-5)
    res = searcher.search(query, area_tif)
    assert res.windows_full == 3 and all(-1.0 <= v <= 1.0 for v in res.coarse_scores.values())
    scores = [res.coarse_scores[i] for i in range(35)]
    assert res.full_windows == select_top_k(scores, 3)


def test_prompt_regions_by_hand():
    grid, s = 8, 112
    assert prompt_region("point", torch.tensor([30.0, 60.0]), s, grid).nonzero().tolist() == [[4, 2]]
    box = prompt_region("box", torch.tensor([14.0, 28.0, 28.0, 14.0]), s, grid)   # centres 21, 35 / 35
    assert box.nonzero().tolist() == [[2, 1], [2, 2]]
    tiny = prompt_region("box", torch.tensor([15.0, 15.0, 3.0, 3.0]), s, grid)    # no centre inside
    assert tiny.nonzero().tolist() == [[1, 1]]
    mask = torch.zeros(1, s, s)
    mask[0, 0:14, 0:21] = 1   # patch (0,0) full, patch (0,1) half: > 0.5 is not met
    assert prompt_region("mask", mask, s, grid).nonzero().tolist() == [[0, 0]]
    assert select_top_k([0.2, 0.9, 0.9, 0.1], 2) == [1, 2] and select_top_k([0.5, 0.5, 0.5], 2) == [0, 1]


@pytest.mark.parametrize("key, value, expected", [
    ("coarse_top_k", -1, r"search\.coarse_top_k=-1: expected null or 0 \(off\) or a whole number >= 1"),
    ("coarse_top_k", 2.5, r"search\.coarse_top_k=2\.5"),
    ("coarse_score", "pixels", r"search\.coarse_score='pixels': expected encoder or contrastive"),
    ("coarse_pool", 0, r"search\.coarse_pool=0: expected a whole number >= 1"),
    ("min_score", 1.5, r"search\.min_score=1\.5: expected null or a number in \[0, 1\]"),
    ("min_score", -0.1, r"search\.min_score=-0\.1"),
    ("stride_m", 0.0, r"search\.stride_m=0\.0: expected null or a number > 0"),
])
def test_new_settings_are_checked_naming_their_key(key, value, expected):
    with pytest.raises(PredictInputError, match=expected):
        SearchSettings(**{"model_gsd_m": GSD, key: value})


def test_stride_sets_the_step_and_is_bounded_by_the_window(area_tif, red_query):
    searcher = _searcher(stride_m=30 * GSD)   # 30 px
    windows = searcher.plan(area_tif)[1]
    assert sorted({w.col_off for w in windows}) == [0, 30, 60, 90, 120, 150, 180, 210, 240, 270, 288]
    assert axis_offsets(300, 112, 0.5, 100) == [0, 100, 188]
    with pytest.raises(PredictInputError, match=r"search\.stride_m=90: .*at most the window side \(84 m\)"):
        _searcher(stride_m=90).plan(area_tif)
    with pytest.raises(PredictInputError, match=r"coarse_score=contrastive: the network has no contrastive head"):
        _searcher(coarse_top_k=2, coarse_score="contrastive")
    with pytest.raises(PredictInputError, match=r"coarse_pool=9: larger than the model's 8 x 8 patch grid"):
        _searcher(coarse_top_k=2, coarse_pool=9).search(red_query, area_tif, point=(60, 45))
    with pytest.raises(PredictInputError, match=r"coarse_score=encoder: the network's encode\(\) gives no "
                                                r"query_tokens \[P², C\] patch tokens"):
        _searcher(RedStub(), coarse_top_k=2).search(red_query, area_tif, point=(60, 45))


# ------------------------------------------------------------------------------------------ not found
def test_min_score_drops_candidates_and_not_found_shows_the_best_score(tmp_path, red_query):
    """A raster cropped to exclude the red building: the stub's best query scores 0.01 everywhere (query 0's
    constant), so min_score 0.05 leaves nothing; the result says found: false with that score."""
    rng = np.random.default_rng(0)
    rgb = rng.integers(60, 160, size=(200, 240, 3), dtype=np.uint8)
    rgb[..., 0] = np.minimum(rgb[..., 0], 150)
    empty = _write_tif(tmp_path / "no_target.tif", rgb)
    res = _searcher(min_score=0.05).search(red_query, empty, point=(60, 45))
    assert not res.found and res.candidates == [] and res.best_score == pytest.approx(0.01)
    record, geojson = result_record(res), result_geojson(res)
    for d in (record, geojson):
        assert d["found"] is False and d["best_score"] == pytest.approx(0.01) and d["min_score"] == 0.05
    assert geojson["features"] == [] and record["candidates"] == []
    from gageo.search.output import overview_title, summary_lines

    assert "NOT FOUND: best score 0.010 < min_score 0.05" in overview_title(res)
    assert "not found (best score 0.010 < min_score 0.05)" in summary_lines([res])[0]
    # on the raster holding it the target (score 20*24/112² = 0.038) passes 0.03, not 0.05
    area = _write_tif(tmp_path / "with.tif", _with_target(rgb))
    assert _searcher(min_score=0.03).search(red_query, area, point=(60, 45)).found
    kept = _searcher(min_score=0.05).search(red_query, area, point=(60, 45))
    assert not kept.found and kept.best_score == pytest.approx(20 * 24 / 112**2)
    everything = _searcher().search(red_query, area, point=(60, 45))
    assert everything.found and everything.min_score is None and min(c.score for c in everything.candidates) < 0.03


def _with_target(rgb: np.ndarray) -> np.ndarray:
    out = rgb.copy()
    out[100:124, 150:170] = (230, 20, 20)
    return out


# ------------------------------------------------------------------------------------------ what the user sees
def test_overview_has_title_legend_ranked_colours_and_a_scale_bar(tmp_path, red_query):
    from gageo.search.output import rank_colour

    grey = np.full((300, 400, 3), 100, np.uint8)
    area = _write_tif(tmp_path / "grey.tif", _with_target(grey))
    res = _searcher().search(red_query, area, point=(60, 45), prior=Prior(ORIGIN[0] + 120, ORIGIN[1] - 84, 50.0))
    img = draw_overview(res, 800, truth={"footprint": _target_polygon(), "camera_xy": (ORIGIN[0] + 10, ORIGIN[1] - 10)})
    scale = 800 / 400                      # the map is 800 px wide: 2 overview px per raster px
    t = 2                                  # line thickness: round(min side / 400)
    title_h, map_h = 20 * t, int(300 * scale)
    assert img.shape[0] == title_h + map_h and img.shape[1] > 800     # the legend panel right of the map
    bar = (img[:title_h] == 40).all(-1)
    assert bar.mean() > 0.6 and bar[:3].all() and (img[:title_h] > 200).any()   # the title bar and its text
    # the map itself is the raster, nothing drawn over its grey where no candidate / prior / truth lies
    assert (img[title_h + 400 : title_h + 420, 600:700] == 100).all()
    # scale bar: 300 m map width / 4 = 75 -> 50 m = 50 / 0.375 m per overview px = 133 px, half white half black
    assert scale_bar_m(300.0) == 50.0 and scale_bar_m(1000.0) == 200.0 and scale_bar_m(84.0) == 20.0
    length = int(round(50.0 / (GSD / scale)))
    y, x0 = title_h + map_h - 12 * t, 10 * t
    row = img[y, x0 + 2 : x0 + length - 2]
    assert (row[: length // 2 - 4] == 255).all() and (row[length // 2 + 2 :] == 0).all()
    assert (img[y, x0 + length + 1] == 245).all()       # the bar ends where 50 m ends
    # legend: a light box in the panel right of the map, a sample in each rank's colour, green and blue
    legend = img[title_h:, 800:]
    assert ((legend == 245).all(-1)).sum() > 5000
    for colour in (rank_colour(1, 5), rank_colour(2, 5), rank_colour(5, 5), (30, 200, 60), (60, 120, 255)):
        assert (legend == colour).all(-1).any(), colour
    assert rank_colour(1, 5) == (230, 30, 30) and rank_colour(2, 5) == (255, 150, 0) and rank_colour(5, 5) == (255, 235, 0)


def test_search_log_and_cli_write_the_stages(tmp_path, area_tif, red_query):
    import cv2

    from gageo.config import compose_config
    from gageo.models import build_gageo
    from gageo.pretrained import save_pretrained
    from gageo.search.cli import run_search

    torch.manual_seed(0)
    ckpt = save_pretrained(build_gageo("tiny", image_size=112), tmp_path / "net")
    cv2.imwrite(str(tmp_path / "q.png"), red_query[..., ::-1])
    cfg = compose_config("search", [f"ckpt_path={ckpt}", f"query={tmp_path / 'q.png'}", f"area={area_tif}",
                                    "prompt.point=[60,45]", "search.coarse_top_k=5", "search.min_score=0.2",
                                    f"search.model_gsd_m={GSD}", "progress=false"], output_dir=tmp_path / "run")
    result = run_search(cfg)
    log = (tmp_path / "run" / "search.log").read_text().splitlines()
    assert log[0].startswith("settings: ") and "coarse_top_k=5" in log[0] and "min_score=0.2" in log[0]
    assert "windows total 35, after prior 35, after coarse 5 (full network)" in log[1]
    assert all(f"{stage} " in log[1] for stage in ("plan", "coarse", "full", "merge"))
    record = json.loads((tmp_path / "run" / "result.json").read_text())
    assert record["windows_full"] == 5 and record["coarse_top_k"] == 5 and record["found"] == result.found
    assert record["best_score"] == pytest.approx(result.best_score, abs=1e-6)
    with pytest.raises(PredictInputError, match=r"ckpt_path: a list of 2 checkpoints is for the evaluation"):
        run_search(compose_config("search", [f"ckpt_path=[{ckpt},{ckpt}]", f"query={tmp_path / 'q.png'}",
                                             f"area={area_tif}", "prompt.point=[60,45]"], output_dir=tmp_path / "x"))
    lines = search_log_lines(SearchSettings(model_gsd_m=GSD), [result])
    assert lines[1].startswith(f"{result.query.id}: windows total 35")


def test_progress_bar_counts_the_windows_of_each_stage(area_tif, red_query, capsys):
    _searcher(coarse_top_k=3).search(red_query, area_tif, point=(60, 45), progress=True)
    err = capsys.readouterr().err
    assert "search: coarse" in err and "35/35" in err and "search: full network" in err and "3/3" in err
    _searcher(coarse_top_k=3).search(red_query, area_tif, point=(60, 45), progress=False)
    assert capsys.readouterr().err == ""


# ------------------------------------------------------------------------------------------ evaluation
@pytest.fixture(scope="module")
def synth_two(tmp_path_factory) -> Path:
    from gageo.synthcity import generate

    root = tmp_path_factory.mktemp("synth_two")
    generate(root, {"cities": 1, "unseen_cities": 2, "city_size_m": 220.0, "unseen_city_size_m": 260.0,
                    "ground_pairs_per_city": 4, "drone_pairs_per_city": 4, "unseen_pairs_per_city": 4, "workers": 1,
                    "geotiff": True}, progress=False)
    return root


def test_unseen_city_size_changes_only_the_unseen_cities(synth_two):
    from gageo.synthcity import SynthCitySettings

    geo = json.loads((synth_two / "geo" / "geo.json").read_text())["cities"]
    sizes = {name: (c["seen"], c["size_px"]) for name, c in geo.items()}
    gsd = SynthCitySettings().gsd
    assert sorted(v for v in sizes.values()) == [(False, [round(260 / gsd)] * 2)] * 2 + [(True, [round(220 / gsd)] * 2)]
    for name, (_, size) in sizes.items():
        with rasterio.open(synth_two / "geo" / f"{name}.tif") as ds:
            assert [ds.width, ds.height] == size
    assert "unseen_city_size_m" not in SynthCitySettings().recorded_dict()
    assert SynthCitySettings(unseen_city_size_m=260.0).fingerprint() != SynthCitySettings().fingerprint()
    with pytest.raises(ValueError, match=r"unseen_city_size_m \(1500.0\) must be 0"):
        SynthCitySettings(unseen_city_size_m=1500.0).validate()


def test_search_eval_reports_top10_recall_chance_false_positives_and_seed_spread(synth_two, tmp_path):
    from gageo.config import compose_config
    from gageo.models import build_gageo
    from gageo.pretrained import save_pretrained
    from gageo.search.cli import run_search

    ckpts = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        ckpts.append(save_pretrained(build_gageo("tiny", image_size=112), tmp_path / f"net{seed}"))
    cfg = compose_config("search", ["+experiment=search_eval", f"ckpt_path=[{ckpts[0]},{ckpts[1]}]",
                                    f"search_eval.data_root={synth_two}", "search_eval.max_queries_per_city=1",
                                    "search_eval.precisions=[fp32]", "search_eval.prior_radius_m=[null,60]",
                                    "search_eval.min_scores=[null,0.5,1.0]", "search_eval.overviews=1",
                                    "search.coarse_top_k=4"], output_dir=tmp_path / "eval")
    run_search(cfg)
    summary = json.loads((tmp_path / "eval" / "search_eval.json").read_text())
    runs = summary["runs"]
    assert [(r["seed_index"], r["prior_radius_m"]) for r in runs] == [(0, None), (0, 60.0), (1, None), (1, 60.0)]
    queries = summary["queries"]
    assert queries == 2 * 2   # one per city and setup, two unseen cities
    for run in runs:
        m = run["metrics"]["all"]
        assert {"top1_hit", "top5_hit", "top10_hit", "top1_chance", "top10_chance", "coarse_recall"} <= set(m)
        assert m["top1_hit"] <= m["top5_hit"] <= m["top10_hit"]
        rows = run["rows"]
        assert len(rows) == queries and all(r["windows_full"] == min(4, r["windows"]) for r in rows)
        for r in rows:   # the chance rate by hand: k over the buildings in the searched windows
            assert r["chance10"] == pytest.approx(min(1.0, 10 / r["buildings_searched"]))
            assert r["hit10"] == any(v >= 0.5 for v in r["ious"][:10])
        assert m["top10_chance"] == pytest.approx(100 * np.mean([r["chance10"] for r in rows]))
        assert m["coarse_recall"] == pytest.approx(100 * np.mean([r["coarse_recall"] for r in rows]))
        for r in rows:   # K >= the prior's windows: every window kept, none ranked
            assert r["coarse_recall"] == (r["coarse_rank"] <= 4 if r["coarse_rank"] is not None
                                          else r["windows"] <= 4)
        assert set(run["stage_seconds_per_query"]) == {"plan", "coarse", "full", "merge"}
    # no prior: the whole city is searched, so the chance rate is k over all its buildings
    for r in runs[0]["rows"]:
        features = json.loads((synth_two / "geo" / f"{r['city']}_buildings.geojson").read_text())["features"]
        assert r["buildings_searched"] == len(features)
    # not found: each query searched on the other unseen city; threshold 1.0 keeps nothing (scores < 1)
    fp = runs[0]["false_positive"]
    assert [f["min_score"] for f in fp] == [None, 0.5, 1.0] and fp[0]["negatives"] == queries
    assert fp[0]["false_positive_rate"] == 100.0 and fp[2]["false_positive_rate"] == 0.0
    assert fp[0]["top1_hit"] == runs[0]["metrics"]["all"]["top1_hit"] and fp[2]["top1_hit"] == 0.0
    assert runs[1]["false_positive"] == []   # with a prior there is no other-city search
    # two checkpoints: mean and sample standard deviation over them
    agg = {(a["prior_radius_m"], a["precision"]): a for a in summary["aggregate"]}
    a = agg[(None, "fp32")]
    assert a["checkpoints"] == 2
    for key in ("top1_hit", "top10_hit", "coarse_recall", "centre_dist_m_median"):
        values = [runs[0]["metrics"]["all"][key], runs[2]["metrics"]["all"][key]]
        assert a["metrics"]["all"][key] == pytest.approx([np.mean(values), np.std(values, ddof=1)])
    table = (tmp_path / "eval" / "search_eval.md").read_text()
    assert "| none | fp32 | all | 2 |" in table and "| 60 m | fp32 | all | 2 |" in table
    assert "false-positive rate %" in table and "top-10 hit % (chance)" in table
    assert list((tmp_path / "eval" / "overviews").glob("*_overview.png"))


def test_false_positive_table_and_aggregate_by_hand():
    from gageo.search.evaluate import aggregate, chance_rate, false_positive_table

    positive = [{"scores": [0.9, 0.6], "ious": [0.7, 0.0]},     # a top-1 hit at 0.9
                {"scores": [0.8, 0.55], "ious": [0.1, 0.6]},    # a top-5 hit at 0.55 only
                {"scores": [0.4], "ious": [0.0]}]               # a miss
    negative = [0.95, 0.5, 0.3, None]                          # None: that search returned nothing at all
    rows = false_positive_table(positive, negative, [None, 0.5, 0.7, 0.99], 0.5)
    assert [r["false_positive_rate"] for r in rows] == [75.0, 50.0, 25.0, 0.0]
    assert [r["found_rate"] for r in rows] == [100.0, pytest.approx(200 / 3), pytest.approx(200 / 3), 0.0]
    assert [r["top1_hit"] for r in rows] == [pytest.approx(100 / 3)] * 3 + [0.0]
    assert [r["top5_hit"] for r in rows] == [pytest.approx(200 / 3)] * 2 + [pytest.approx(100 / 3), 0.0]
    assert chance_rate(1, 80) == 1 / 80 and chance_rate(10, 4) == 1.0
    from gageo.search.evaluate import recall_chance

    assert recall_chance(1, 1, 81) == pytest.approx(1 / 81) and recall_chance(2, 2, 4) == pytest.approx(1 - 1 / 6)
    assert recall_chance(3, 2, 4) == 1.0 and recall_chance(5, 0, 9) == 0.0
    run = {"prior_radius_m": None, "precision": "fp32", "metrics": {"all": {"top1_hit": 10.0, "x": None}},
           "seconds_per_query": 1.0, "seconds_per_query_km2": 2.0, "stage_seconds_per_query": {"full": 1.0},
           "stage_seconds_per_km2": {"full": 2.0}, "false_positive": []}
    other = dict(run, metrics={"all": {"top1_hit": 30.0, "x": None}}, seconds_per_query=3.0)
    (agg,) = aggregate([run, other])
    assert agg["checkpoints"] == 2 and agg["metrics"]["all"]["top1_hit"] == pytest.approx([20.0, math.sqrt(200)])
    assert agg["metrics"]["all"]["x"] == [None, None] and agg["seconds_per_query"] == pytest.approx([2.0, math.sqrt(2)])
    assert agg["stage_seconds_per_query"]["coarse"] == [None, None]
