"""Area search (issue 22): pixel <-> map transforms, the window grid, a stub network that fires on one
building of a synthetic GeoTIFF (the search, mapping, merging and caching code under test are the real
ones), the prior, clear errors for bad rasters, the GeoJSON / overview output, batch mode through
``Trainer.predict``, and the command line end to end on a SynthCity orthophoto with a tiny untrained
checkpoint."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

rasterio = pytest.importorskip("rasterio")
pytest.importorskip("shapely")

from affine import Affine  # noqa: E402
from shapely.geometry import Polygon, shape  # noqa: E402

from gageo.pretrained import save_pretrained  # noqa: E402
from gageo.search import (  # noqa: E402
    AreaSearcher,
    Prior,
    RasterError,
    SearchSettings,
    axis_offsets,
    heading_from_rotation_deg,
    map_to_pixel,
    open_area,
    pixel_to_map,
    prepare_query,
    window_grid,
)
from gageo.search.batch import search_batch  # noqa: E402
from gageo.search.output import write_result  # noqa: E402
from gageo.search.raster import apply  # noqa: E402
from gageo.synthcity.camera import relative_rotation  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
GSD = 0.75
CRS = "EPSG:32632"
ORIGIN = (400_000.0, 5_300_300.0)   # map (x, y) of the raster's top-left corner
TARGET_PX = (250, 100, 270, 124)    # raster pixels (col0, row0, col1, row1) of the red building
STUB_YAW = -60.0                    # degrees; heading = yaw + 90 = 30 clockwise from north


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread: the stub and the tiny network are small, and on a shared CPU extra threads only spin."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _write_tif(path: Path, rgb: np.ndarray, crs=CRS, transform=None) -> Path:
    transform = transform or Affine(GSD, 0, ORIGIN[0], 0, -GSD, ORIGIN[1])
    with rasterio.open(path, "w", driver="GTiff", width=rgb.shape[1], height=rgb.shape[0], count=3, dtype="uint8",
                       crs=crs, transform=transform) as dst:
        dst.write(np.moveaxis(rgb, -1, 0))
    return path


@pytest.fixture(scope="module")
def area_tif(tmp_path_factory) -> Path:
    rng = np.random.default_rng(0)
    rgb = rng.integers(60, 160, size=(300, 400, 3), dtype=np.uint8)
    rgb[..., 0] = np.minimum(rgb[..., 0], 150)           # nothing else is "red"
    c0, r0, c1, r1 = TARGET_PX
    rgb[r0:r1, c0:c1] = (230, 20, 20)
    return _write_tif(tmp_path_factory.mktemp("area") / "ortho.tif", rgb)


@pytest.fixture(scope="module")
def query_png(tmp_path_factory) -> Path:
    import cv2

    path = tmp_path_factory.mktemp("query") / "q.png"
    cv2.imwrite(str(path), np.full((90, 120, 3), 128, np.uint8))
    return path


class RedStub(nn.Module):
    """The GAGeo output contract (contracts §2) from a rule: the object is the red pixels of the window.
    Object query 1 scores by the red fraction (query 0 always low, so the best-query rule is exercised);
    its mask is the red pixels, its box their extent, the camera 10 model pixels south of the box centre,
    and the rotation a level camera with yaw ``STUB_YAW``."""

    image_size = 112

    def __init__(self) -> None:
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(1))

    def encode(self, query_image, reference_image):
        return {"reference_pixels": reference_image.clone(), "query_pixels": query_image.clone()}

    def forward(self, inputs, return_aux=None):
        ref = inputs["encoder_features"]["reference_pixels"]
        b, s = ref.shape[0], ref.shape[-1]
        red = (ref[:, 0] > 0.8) & (ref[:, 1] < 0.2) & (ref[:, 2] < 0.2)
        frac = red.float().mean((1, 2))
        scores = torch.stack([torch.full_like(frac, 0.01), frac.clamp(0, 1)], 1)
        boxes = torch.zeros(b, 2, 4)
        position = torch.full((b, 2), 0.5)
        for i in range(b):
            rows, cols = torch.nonzero(red[i], as_tuple=True)
            if len(rows):
                x0, x1, y0, y1 = cols.min(), cols.max() + 1, rows.min(), rows.max() + 1
                boxes[i, 1] = torch.tensor([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0]) / s
                position[i] = torch.tensor([(x0 + x1) / 2 / s, min(((y0 + y1) / 2 + 10) / s, 1.0)])
        masks = torch.full((b, 2, s, s), -10.0)
        masks[:, 1][red] = 10.0
        rot = torch.tensor(relative_rotation(STUB_YAW, 90.0, 0.0), dtype=torch.float32).expand(b, 3, 3)
        return {"pred_boxes": boxes, "bbox_scores": scores, "class_logits": torch.logit(scores.clamp(1e-4, 1 - 1e-4))[..., None],
                "mask_logits": masks, "position": position, "rotation_matrix": rot,
                "yaw": torch.full((b,), math.radians(STUB_YAW)), "pitch": torch.full((b,), math.pi / 2),
                "roll": torch.zeros(b)}


@pytest.fixture()
def searcher() -> AreaSearcher:
    # RedStub's encoder gives no patch tokens, so no coarse score: ranked by objectness alone (the coarse
    # score's part of the default ranking is tested in test_search_ranking.py)
    return AreaSearcher(RedStub(), SearchSettings(model_gsd_m=GSD, overlap=0.5, batch_size=8, rank_by="objectness"))


def _target_polygon() -> Polygon:
    c0, r0, c1, r1 = TARGET_PX
    t = Affine(GSD, 0, ORIGIN[0], 0, -GSD, ORIGIN[1])
    return Polygon([apply(t, c0, r0), apply(t, c1, r0), apply(t, c1, r1), apply(t, c0, r1)])


# ------------------------------------------------------------------------------------------ transforms
def test_pixel_map_round_trip_is_exact():
    t = Affine(0.5, 0, 400_000.25, 0, -0.5, 5_300_100.0)
    cols = np.array([0.0, 0.5, 17.25, 1023.75, 4096.0])   # dyadic: every step is exact in binary
    rows = np.array([0.0, 3.5, 99.125, 2.0, 8191.5])
    xs, ys = pixel_to_map(t, cols, rows)
    np.testing.assert_array_equal(xs, 400_000.25 + 0.5 * cols)
    np.testing.assert_array_equal(ys, 5_300_100.0 - 0.5 * rows)
    back_c, back_r = map_to_pixel(t, xs, ys)
    np.testing.assert_array_equal(back_c, cols)
    np.testing.assert_array_equal(back_r, rows)
    # pixel centres agree with rasterio's own helper
    x, y = rasterio.transform.xy(t, [3], [17], offset="center")
    np.testing.assert_array_equal(pixel_to_map(t, [17.5], [3.5]), (np.asarray(x), np.asarray(y)))
    rng = np.random.default_rng(1)
    c, r = rng.uniform(0, 5000, 100), rng.uniform(0, 5000, 100)
    t2 = Affine(0.3, 0, 612_345.6, 0, -0.3, 4_123_456.7)
    bc, br = map_to_pixel(t2, *pixel_to_map(t2, c, r))
    assert np.abs(bc - c).max() < 1e-6 and np.abs(br - r).max() < 1e-6


# ------------------------------------------------------------------------------------------ window grid
@pytest.mark.parametrize(("length", "side", "overlap"), [(400, 112, 0.5), (300, 112, 0.25), (336, 112, 0.0),
                                                         (112, 112, 0.5), (1000, 37, 0.6)])
def test_window_grid_covers_with_the_stated_overlap(length, side, overlap):
    offs = axis_offsets(length, side, overlap)
    step = int(math.floor(side * (1 - overlap) + 1e-9))
    assert offs[0] == 0 and offs[-1] == length - side            # flush with both edges, never outside
    assert all(0 <= o <= length - side for o in offs)
    gaps = np.diff(offs)
    assert (gaps[:-1] == step).all() if len(gaps) > 1 else True   # the configured step ...
    assert (gaps <= step).all() and (gaps > 0).all()              # ... the edge window overlaps more
    assert ((side - gaps) >= overlap * side - 1e-9).all()         # neighbours overlap by >= overlap
    covered = np.zeros(length, int)
    for o in offs:
        covered[o:o + side] += 1
    assert (covered >= 1).all()


def test_window_grid_2d_and_transforms(area_tif):
    area = open_area(area_tif)
    wins = window_grid(area, 112, 112, 0.5)
    cover = np.zeros((area.height, area.width), int)
    for w in wins:
        cover[w.row_off:w.row_off + w.size_px, w.col_off:w.col_off + w.size_px] += 1
        # model pixel (0,0) is the window's top-left corner in the map; model pixel S its bottom-right
        assert apply(w.model_transform, 0, 0) == apply(area.transform, w.col_off, w.row_off)
        assert apply(w.model_transform, 112, 112) == apply(area.transform, w.col_off + 112, w.row_off + 112)
    assert (cover >= 1).all()
    assert len(wins) == 7 * 5   # 400 px: columns 0, 56, ..., 280 and 288 flush; 300 px: rows 0 .. 168, 188
    assert [w.col_off for w in wins[:7]] == [0, 56, 112, 168, 224, 280, 288]


# ------------------------------------------------------------------------------------------ search
def test_stub_finds_the_target_at_its_map_position(searcher, area_tif, query_png):
    res = searcher.search(query_png, area_tif, point=(60, 45), top_k=3)
    assert res.windows_total == res.windows_searched == 7 * 5
    top = res.candidates[0]
    target = _target_polygon()
    assert top.footprint.symmetric_difference(target).area < 1e-6       # the exact building, in metres
    assert top.box == pytest.approx(target.bounds, abs=1e-4)      # float32 normalised box
    cx, cy = target.centroid.x, target.centroid.y
    assert top.camera_xy == pytest.approx((cx, cy - 10 * GSD), abs=1e-4)  # 10 model px south
    assert top.heading_deg == pytest.approx(STUB_YAW + 90.0)
    assert top.object_query == 1 and top.score == pytest.approx(20 * 24 / 112 ** 2)
    assert top.merged >= 3                     # every window holding the whole building found it
    assert all(c.score < top.score for c in res.candidates[1:])
    # window features are cached: a second query encodes no window again
    encoded = searcher.encoded_windows
    assert encoded == 35
    searcher.search(query_png, area_tif, box=(10, 10, 50, 40))
    assert searcher.encoded_windows == encoded and searcher.encoded_queries == 1


def test_prior_limits_the_windows(searcher, area_tif, query_png):
    target = _target_polygon()
    near = Prior(target.centroid.x + 20, target.centroid.y, 30.0)
    res = searcher.search(query_png, area_tif, point=(60, 45), prior=near)
    assert res.windows_searched < res.windows_total
    assert res.candidates[0].footprint.symmetric_difference(target).area < 1e-6
    far = Prior(ORIGIN[0] + 20, ORIGIN[1] - 200, 25.0)   # south-west corner, away from the building
    res = searcher.search(query_png, area_tif, point=(60, 45), prior=far)
    assert res.candidates[0].footprint.intersection(target).area == 0
    with pytest.raises(RasterError, match="prior disc"):
        searcher.search(query_png, area_tif, point=(60, 45), prior=Prior(0.0, 0.0, 10.0))
    # a GPS fix in longitude / latitude lands on the same map point
    from rasterio.warp import transform

    lon, lat = transform(CRS, "EPSG:4326", [near.x], [near.y])
    again = Prior.from_lonlat(lon[0], lat[0], 30.0, open_area(area_tif).crs)
    assert (again.x, again.y) == pytest.approx((near.x, near.y), abs=1e-3)


def test_heading_convention_matches_synthcity():
    for yaw in (-170.0, -90.0, 0.0, 45.0, 135.0):
        for pitch in (90.0, 45.0, 100.0):
            assert heading_from_rotation_deg(relative_rotation(yaw, pitch, 0.0)) == pytest.approx((yaw + 90.0) % 360.0)
    assert heading_from_rotation_deg(relative_rotation(30.0, 0.0, 0.0)) is None   # looking straight down


# ------------------------------------------------------------------------------------------ bad rasters
def test_bad_rasters_give_clear_errors(tmp_path, searcher, query_png):
    rgb = np.zeros((200, 200, 3), np.uint8)
    no_crs = tmp_path / "no_crs.tif"
    with rasterio.open(no_crs, "w", driver="GTiff", width=200, height=200, count=3, dtype="uint8",
                       transform=Affine(GSD, 0, 0, 0, -GSD, 0)) as dst:
        dst.write(np.moveaxis(rgb, -1, 0))
    with pytest.raises(RasterError, match=r"no_crs\.tif has no CRS"):
        open_area(no_crs)
    junk = tmp_path / "junk.tif"
    junk.write_bytes(b"II*\x00 this is not a tiff")
    with pytest.raises(RasterError, match=r"junk\.tif: rasterio cannot read it"):
        open_area(junk)
    with pytest.raises(RasterError, match=r"missing\.tif: file not found"):
        open_area(tmp_path / "missing.tif")
    small = _write_tif(tmp_path / "small.tif", rgb[:100, :150])
    with pytest.raises(RasterError, match=r"small\.tif is 150 x 100 px .* smaller than one search window of 84 m"):
        searcher.search(query_png, small, point=(5, 5))
    lonlat = _write_tif(tmp_path / "lonlat.tif", rgb, crs="EPSG:4326", transform=Affine(1e-5, 0, 9.0, 0, -1e-5, 47.0))
    with pytest.raises(RasterError, match=r"lonlat\.tif is in a geographic CRS"):
        open_area(lonlat)
    with pytest.raises(Exception, match="outside the query image"):
        searcher.search(query_png, small, point=(500, 5))


# ------------------------------------------------------------------------------------------ output
def test_geojson_output_parses_and_states_the_crs(searcher, area_tif, query_png, tmp_path):
    res = searcher.search(query_png, area_tif, point=(60, 45))
    files = write_result(res, tmp_path, truth={"footprint": _target_polygon(), "camera_xy": ORIGIN})
    gj = json.loads(Path(files["geojson"]).read_text())
    assert gj["type"] == "FeatureCollection" and gj["map_crs"] == CRS
    assert len(gj["features"]) == len(res.candidates) and gj["features"][0]["properties"]["rank"] == 1
    f = gj["features"][0]
    lon, lat = np.asarray(f["geometry"]["coordinates"][0]).mean(0)
    assert 7.0 < lon < 9.0 and 47.0 < lat < 48.5                      # UTM 32N near 47.8 N
    native = shape(f["properties"]["map_geometry"])
    assert native.symmetric_difference(_target_polygon()).area < 1e-6
    assert f["properties"]["camera_map"] == pytest.approx(list(res.candidates[0].camera_xy), abs=1e-3)
    record = json.loads(Path(files["json"]).read_text())
    assert record["windows_total"] == 35 and record["candidates"][0]["heading_deg"] == pytest.approx(30.0)
    import cv2

    png = cv2.imread(files["overview"])
    assert png is not None and max(png.shape[:2]) >= 800


# ------------------------------------------------------------------------------------------ batch mode
def test_batch_mode_through_trainer_predict(searcher, area_tif, query_png):
    import lightning as L

    queries = [prepare_query(query_png, 112, point=(60, 45), id="a"), prepare_query(query_png, 112, box=(5, 5, 30, 30), id="b")]
    target = _target_polygon()
    priors = [None, Prior(target.centroid.x, target.centroid.y, 20.0)]
    class Count(L.Callback):
        batches = 0

        def on_predict_batch_end(self, *args, **kwargs):
            Count.batches += 1

    trainer = L.Trainer(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, callbacks=[Count()])
    results = search_batch(searcher, queries, area_tif, priors=priors, trainer=trainer)
    assert trainer.state.fn == "predict"
    assert Count.batches == math.ceil(35 / 8) + math.ceil(results[1].windows_searched / 8)  # chunks per query
    single = searcher.search(queries[0], area_tif)
    assert [r.query.id for r in results] == ["a", "b"]
    assert [c.score for c in results[0].candidates] == [c.score for c in single.candidates]
    assert results[0].candidates[0].footprint.equals(single.candidates[0].footprint)
    assert results[1].windows_searched < results[1].windows_total
    assert results[1].candidates[0].footprint.symmetric_difference(target).area < 1e-6


# ------------------------------------------------------------------------------------------ command line
@pytest.fixture(scope="module")
def synth_geo(tmp_path_factory) -> Path:
    from gageo.synthcity import generate

    root = tmp_path_factory.mktemp("synth_geo")
    generate(root, {"cities": 1, "unseen_cities": 1, "city_size_m": 220.0, "ground_pairs_per_city": 4,
                    "drone_pairs_per_city": 4, "unseen_pairs_per_city": 4, "workers": 1, "geotiff": True},
             progress=False)
    return root


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    """An untrained tiny network saved as gageo saves networks (a folder every checkpoint reader takes)."""
    from gageo.models import build_gageo

    torch.manual_seed(0)
    return save_pretrained(build_gageo("tiny", image_size=112), tmp_path_factory.mktemp("tiny_net") / "net")


def test_cli_end_to_end_and_batch(synth_geo, tiny_ckpt, tmp_path):
    import shutil

    rec = json.loads((synth_geo / "json" / "unseen_test.json").read_text())[0]
    query = shutil.copy(synth_geo / "urban" / rec["city"] / "mono" / rec["mono_filename"], tmp_path / "q.jpg")
    area = synth_geo / "geo" / f"{rec['city']}.tif"
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(REPO / "src" / "search.py"), f"ckpt_path={tiny_ckpt}", f"query={query}",
                           f"area={area}", f"prompt.point=[{rec['mono_point'][0]},{rec['mono_point'][1]}]",
                           "search.top_k=3", f"hydra.run.dir={out}"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    gj = json.loads((out / "result.geojson").read_text())
    assert gj["map_crs"] == "EPSG:32632" and 1 <= len(gj["features"]) <= 3
    assert (out / "result_overview.png").is_file()
    left, bottom, right, top = open_area(area).bounds
    for f in gj["features"]:
        x, y = f["properties"]["camera_map"]
        assert left - 84 <= x <= right + 84 and bottom - 84 <= y <= top + 84
    # batch mode from a query list, in process, through the same job
    from gageo.config import compose_config
    from gageo.search.cli import run_search

    (tmp_path / "queries.json").write_text(json.dumps([{"query": "q.jpg", "point": rec["mono_point"]},
                                                       {"id": "boxed", "query": "q.jpg", "box": rec["mono_bbox"]}]))
    cfg = compose_config("search", [f"ckpt_path={tiny_ckpt}", f"queries={tmp_path / 'queries.json'}", f"area={area}",
                                    "overview=false", "progress=false"], output_dir=tmp_path / "batch")
    results = run_search(cfg)
    lines = (tmp_path / "batch" / "results.jsonl").read_text().splitlines()
    assert len(results) == len(lines) == 2 and json.loads(lines[1])["id"] == "boxed"
    # a bad raster ends the command with its name and status 2, before the checkpoint is read
    proc = subprocess.run([sys.executable, str(REPO / "src" / "search.py"), "ckpt_path=/nonexistent", f"query={query}",
                           f"area={tmp_path / 'nope.tif'}", "prompt.point=[5,5]", f"hydra.run.dir={tmp_path / 'bad'}"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "nope.tif: file not found" in proc.stderr


def test_search_eval_experiment_runs_both_precisions(synth_geo, tiny_ckpt, tmp_path):
    """``+experiment=search_eval`` end to end on the unseen cities (one query per city and setup)."""
    from gageo.config import compose_config
    from gageo.search.cli import run_search
    from gageo.utils.precision import cpu_supports_bf16

    precisions = ["fp32", "bf16"] if cpu_supports_bf16() else ["fp32"]
    cfg = compose_config("search", ["+experiment=search_eval", f"ckpt_path={tiny_ckpt}",
                                    f"search_eval.data_root={synth_geo}", "search_eval.max_queries_per_city=1",
                                    f"search_eval.precisions=[{','.join(precisions)}]", "search_eval.overviews=1"],
                         output_dir=tmp_path)
    run_search(cfg)
    summary = json.loads((tmp_path / "search_eval.json").read_text())
    # one run per precision and prior setting (the experiment's default: none and 60 m)
    assert [(r["precision"], r["prior_radius_m"]) for r in summary["runs"]] == [
        (p, prior) for p in precisions for prior in (None, 60.0)]
    queries = summary["queries"]
    assert queries == 2 * len(summary["cities"])  # one per city and setup
    for block in summary["runs"]:
        metrics = block["metrics"]
        assert metrics["all"]["queries"] == queries == metrics["ground"]["queries"] + metrics["drone"]["queries"]
        assert 0.0 <= metrics["all"]["top1_hit"] <= metrics["all"]["top5_hit"] <= metrics["all"]["top10_hit"] <= 100.0
        assert metrics["all"]["centre_dist_m_median"] >= 0.0 and len(block["rows"]) == queries
        assert block["seconds_per_query"] > 0.0
        assert block["false_positive"] == []   # one unseen city: no other orthophoto to search
    table = (tmp_path / "search_eval.md").read_text()
    assert all(f"| none | {p} | all | 1 |" in table for p in precisions)
    assert list((tmp_path / "overviews").glob("*_overview.png"))


@pytest.mark.parametrize("key, value, expected", [
    ("batch_size", -1, r"search\.batch_size=-1: expected a whole number >= 1"),
    ("batch_size", 0, r"search\.batch_size=0: expected a whole number >= 1"),
    ("batch_size", 2.5, r"search\.batch_size=2\.5: expected a whole number"),
    ("top_k", 0, r"search\.top_k=0: expected a whole number >= 1"),
    ("overlap", 1.0, r"search\.overlap=1\.0: expected a number in \[0, 1\)"),
    ("overlap", -0.1, r"search\.overlap=-0\.1"),
    ("nms_iou", 1.5, r"search\.nms_iou=1\.5: expected a number in \[0, 1\]"),
    ("window_m", -5.0, r"search\.window_m=-5\.0: expected null or a number > 0"),
    ("model_gsd_m", 0.0, r"search\.model_gsd_m=0\.0: expected a number > 0"),
    ("resampling", "bicubic", r"search\.resampling='bicubic': expected one of .*bilinear"),
    ("mask_threshold", float("nan"), r"search\.mask_threshold=nan: expected a finite number"),
    ("cache_windows", -1, r"search\.cache_windows=-1: expected a whole number >= 0"),
    ("precision", "fp16", r"search\.precision='fp16': expected fp32 or bf16"),
])
def test_every_search_setting_is_checked_naming_its_key(key, value, expected):
    """batch_size=-1 used to run no window and answer with an empty result; the others searched oddly or
    failed deep inside the search."""
    from gageo.inference.errors import PredictInputError

    with pytest.raises(PredictInputError, match=expected):
        SearchSettings(**{"model_gsd_m": GSD, key: value})
    with pytest.raises(PredictInputError, match=expected):  # AreaSearcher's keyword overrides too
        AreaSearcher(RedStub(), SearchSettings(model_gsd_m=GSD), **{key: value})


def test_search_config_errors_name_the_key_before_the_checkpoint_load(area_tif, query_png, tmp_path):
    from gageo.config import compose_config
    from gageo.inference.errors import PredictInputError
    from gageo.search.cli import run_search

    base = [f"query={query_png}", f"area={area_tif}", "prompt.point=[5,5]", f"ckpt_path={tmp_path / 'never_read.ckpt'}",
            f"output_dir={tmp_path / 'out'}"]
    for extra, expected in ((["search.batch_size=-1"], r"search\.batch_size=-1"),
                            (["+search.stride=3"], r"search\.stride: not a search setting"),
                            (["prior.x=400100", "prior.y=5300200", "prior.radius_m=-5"], r"prior\.radius_m=-5"),
                            (["overview_max_side=0"], r"overview_max_side=0")):
        with pytest.raises(PredictInputError, match=expected):
            run_search(compose_config("search", [*base, *extra]))
    with pytest.raises(PredictInputError, match=r"prior\.radius_m=0"):
        Prior(1.0, 2.0, 0.0)


def _write_values(path: Path, bands: np.ndarray, nodata=None) -> Path:
    """A georeferenced raster of ``bands`` [3,H,W] in their own dtype (float, 16-bit ...)."""
    with rasterio.open(path, "w", driver="GTiff", width=bands.shape[2], height=bands.shape[1], count=3,
                       dtype=str(bands.dtype), crs=CRS, transform=Affine(GSD, 0, ORIGIN[0], 0, -GSD, ORIGIN[1]),
                       nodata=nodata) as dst:
        dst.write(bands)
    return path


def _read_all(area) -> np.ndarray:
    from gageo.search.raster import read_window

    with rasterio.open(area.path) as ds:  # the whole raster at its own size: no resampling in the way
        return read_window(ds, area, 0, 0, area.width, area.height, area.width, "nearest")


def test_raster_values_are_scaled_by_their_range_and_nodata_is_never_image_data(tmp_path):
    """Floats were always taken as [0, 1] (a 0..255 float orthophoto came out white), 16-bit by 65535
    (12-bit imagery came out black), and nodata pixels were scaled like image values."""
    rng = np.random.default_rng(1)
    grey = rng.integers(10, 250, size=(3, 48, 48)).astype(np.float32)  # square: read_window reads squares
    expected = np.moveaxis(grey, 0, -1).astype(np.uint8)
    unit = open_area(_write_values(tmp_path / "unit.tif", grey / 255.0))
    assert unit.value_range == (0.0, 1.0) and np.abs(_read_all(unit).astype(int) - expected).max() <= 1
    byte_float = open_area(_write_values(tmp_path / "f255.tif", grey))
    assert byte_float.value_range == (0.0, 255.0) and np.array_equal(_read_all(byte_float), expected)

    with_nodata = grey.copy()
    with_nodata[:, :10, :10] = -9999.0
    area = open_area(_write_values(tmp_path / "nodata.tif", with_nodata, nodata=-9999.0))
    rgb = _read_all(area)
    assert area.nodata == -9999.0 and area.value_range == (0.0, 255.0)
    assert (rgb[:10, :10] == 0).all() and np.array_equal(rgb[10:, 10:], expected[10:, 10:])

    twelve_bit = (grey * 16).astype(np.uint16)  # values up to ~4000 of a 12-bit sensor
    twelve_bit[:, :5, :5] = 65535
    path = _write_values(tmp_path / "u12.tif", twelve_bit, nodata=65535)
    with pytest.raises(RasterError, match=r"u12\.tif: uint16 values span \[\d+, \d+\], neither \[0, 1\] nor "
                                          r"\[0, 255\].*area_value_range=\[low,high\]"):
        open_area(path)
    scaled = open_area(path, value_range=[0, 4080])
    rgb = _read_all(scaled)
    assert (rgb[:5, :5] == 0).all() and np.abs(rgb[5:, 5:].astype(int) - expected[5:, 5:]).max() <= 1
    with pytest.raises(RasterError, match=r"area_value_range=\[5, 5\]: expected finite low < high"):
        open_area(path, value_range=[5, 5])
