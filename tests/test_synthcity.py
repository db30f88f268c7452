"""SynthCity: geometry of the annotations, the official CMA-Loc schema, determinism and dataset reuse.

One small dataset (one seen city, one unseen city, a few dozen pairs per setup, instance-id images on)
is generated once per module; every test reads it back through the files only, the way a reader would.
Rotation, camera and footprint checks recompute the geometry independently of the generator from the
exact cameras stored in ``meta/<split>.json``.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from matplotlib.path import Path as MplPath
from pycocotools import mask as mask_utils

from gageo.synthcity import SPLIT_FILES, SynthCitySettings, ensure_dataset, generate, read_manifest
from gageo.synthcity.camera import PinholeCamera, query_c2w_from_angles, relative_rotation
from gageo.synthcity.render import rasterize

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # pycocotools vs numpy 2

SMALL = dict(cities=1, unseen_cities=1, ground_pairs_per_city=24, drone_pairs_per_city=24,
             unseen_pairs_per_city=12, write_instance_ids=True, workers=1, seed=7,
             val_fraction=0.12, test_fraction=0.2)


def _decode(rle: dict) -> np.ndarray:
    return mask_utils.decode({"size": rle["size"], "counts": rle["counts"].encode()}).astype(bool)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synthcity") / "data"
    generate(root, SynthCitySettings(**SMALL), progress=False)
    return root


def _pairs(root: Path):
    """(split, record, extra) for every record of every split."""
    for split, fname in SPLIT_FILES.items():
        recs = json.loads((root / "json" / fname).read_text())
        extras = json.loads((root / "meta" / fname).read_text())
        assert len(recs) == len(extras), f"meta/{fname} is not aligned with json/{fname}"
        for rec, extra in zip(recs, extras):
            yield split, rec, extra


def _sat_dir(split: str) -> str:
    return "sate" if split == "train" else "crop_sate"


def _rz(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def _ry(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _rx(deg):
    a = math.radians(deg)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


# ------------------------------------------------------------------------------------ layout / schema
def test_layout_and_both_setups_in_every_split(dataset):
    manifest = read_manifest(dataset)
    assert manifest["complete"] and manifest["fingerprint"] == SynthCitySettings(**SMALL).fingerprint()
    for split, fname in SPLIT_FILES.items():
        recs = json.loads((dataset / "json" / fname).read_text())
        tasks = {r["task_type"] for r in recs}
        assert tasks == {"ground", "drone"}, f"{split} has setups {tasks}"
    unseen = {r["city"] for r in json.loads((dataset / "json" / "unseen_test.json").read_text())}
    seen = {r["city"] for r in json.loads((dataset / "json" / "train_all.json").read_text())}
    assert unseen and seen and not unseen & seen


def test_records_follow_the_official_schema(dataset, vectors_dir):
    sample = json.loads((vectors_dir / "fake_cmaloc" / "json" / "val_all.json").read_text())
    # types of every field the official sample uses
    types = {}
    for rec in sample:
        for k, v in rec.items():
            types[k] = type(v)
    for split, rec, _ in _pairs(dataset):
        for key, typ in types.items():
            assert key in rec, f"{split} record lacks {key}"
            assert isinstance(rec[key], typ), f"{split} {key}: {type(rec[key])} instead of {typ}"
        for key in ("mono_point", "sate_point", "camera_position"):
            assert len(rec[key]) == 2 and all(isinstance(v, float) for v in rec[key])
        for key in ("mono_bbox", "sate_bbox"):
            assert len(rec[key]) == 4 and all(isinstance(v, float) for v in rec[key])
        for key in ("mono_segmentation", "sate_segmentation"):
            assert isinstance(rec[key]["counts"], str) and len(rec[key]["size"]) == 2
        assert ("drone" in rec["mono_filename"]) == (rec["task_type"] == "drone")
        assert rec["task_type"] in ("drone", "ground")
        assert rec["size_category"] in ("small", "medium", "large")
        assert rec["shape_category"] in ("regular", "irregular")


def test_images_exist_with_the_configured_sizes(dataset):
    s = SynthCitySettings(**SMALL)
    for split, rec, _ in _pairs(dataset):
        city = dataset / "urban" / rec["city"]
        mono = cv2.imread(str(city / "mono" / rec["mono_filename"]))
        sat = cv2.imread(str(city / _sat_dir(split) / rec["sat_filename"]))
        assert mono is not None and sat is not None, f"{split}: missing image for {rec['mono_filename']}"
        assert mono.shape[:2] == (s.query_size, s.query_size)
        side = s.raw_size if split == "train" else s.crop_size
        assert sat.shape[:2] == (side, side)
        assert rec["mono_segmentation"]["size"] == list(mono.shape[:2])
        assert rec["sate_segmentation"]["size"] == list(sat.shape[:2])


# ------------------------------------------------------------------------------------ geometry
def test_query_and_satellite_masks_come_from_the_same_building(dataset):
    for split, rec, extra in _pairs(dataset):
        ids = dataset / "urban" / rec["city"] / "ids"
        q_ids = cv2.imread(str(ids / (rec["mono_filename"].rsplit(".", 1)[0] + ".png")), cv2.IMREAD_UNCHANGED)
        s_ids = cv2.imread(str(ids / (rec["sat_filename"].rsplit(".", 1)[0] + ".png")), cv2.IMREAD_UNCHANGED)
        q_mask, s_mask = _decode(rec["mono_segmentation"]), _decode(rec["sate_segmentation"])
        assert q_mask.any() and s_mask.any()
        bid = extra["building_id"]
        assert (q_ids[q_mask] == bid).all() and (q_ids == bid).sum() == q_mask.sum(), split
        assert (s_ids[s_mask] == bid).all() and (s_ids == bid).sum() == s_mask.sum(), split


def test_satellite_mask_is_the_projected_footprint(dataset):
    ious = []
    for _, rec, extra in _pairs(dataset):
        sat = extra["satellite_camera"]
        (x0, y_top), gsd, n = sat["origin_world_top_left"], sat["gsd_m"], sat["width"]
        poly = np.asarray(extra["footprint_world"])
        poly_px = np.column_stack([(poly[:, 0] - x0) / gsd, (y_top - poly[:, 1]) / gsd])
        centres = np.stack(np.meshgrid(np.arange(n) + 0.5, np.arange(n) + 0.5), -1).reshape(-1, 2)
        footprint = MplPath(poly_px).contains_points(centres).reshape(n, n)
        mask = _decode(rec["sate_segmentation"])
        ious.append((footprint & mask).sum() / (footprint | mask).sum())
    assert min(ious) >= 0.95, f"worst footprint IoU {min(ious):.3f}"


def test_camera_position_is_the_projected_camera_centre(dataset):
    for split, rec, extra in _pairs(dataset):
        sat = extra["satellite_camera"]
        (x0, y_top), gsd = sat["origin_world_top_left"], sat["gsd_m"]
        cx, cy, _ = extra["query_camera"]["center_world"]
        expected = [(cx - x0) / gsd, (y_top - cy) / gsd]
        assert np.allclose(rec["camera_position"], expected, atol=2e-3), split
        if split != "train":   # crops contain the camera and the target box
            side = sat["width"]
            assert 0 <= rec["camera_position"][0] <= side and 0 <= rec["camera_position"][1] <= side
            x, y, w, h = rec["sate_bbox"]
            assert x >= 0 and y >= 0 and x + w <= side and y + h <= side


def test_stored_angles_rotate_the_satellite_frame_onto_the_query_frame(dataset):
    """R = Rz(yaw) Ry(pitch) Rx(roll) (official) equals the query frame seen from the satellite frame."""
    worst = 0.0
    for _, rec, extra in _pairs(dataset):
        r = _rz(rec["relative_yaw"]) @ _ry(rec["relative_pitch"]) @ _rx(rec["relative_roll"])
        c2w = np.asarray(extra["query_camera"]["c2w_opencv"])     # columns: right, down, forward (world ENU)
        to_sat = np.diag([1.0, -1.0, -1.0])                        # ENU -> satellite frame (east, south, down)
        forward, right, down = to_sat @ c2w[:, 2], to_sat @ c2w[:, 0], to_sat @ c2w[:, 1]
        # query frame of the convention: x image-up, y image-right, z forward
        q_in_sat = np.column_stack([-down, right, forward])
        compass = math.degrees(math.atan2(c2w[0, 2], c2w[1, 2])) % 360   # forward (east, north) from north
        assert abs((extra["heading_deg"] - compass + 180) % 360 - 180) < 1e-3
        cos = (np.trace(r.T @ q_in_sat) - 1) / 2
        worst = max(worst, math.degrees(math.acos(np.clip(cos, -1, 1))))
    assert worst < 0.5, f"worst geodesic error {worst:.3f} deg"


def test_official_default_pitches_describe_level_and_45_degree_cameras():
    level = query_c2w_from_angles(30.0, 90.0, 0.0)
    assert abs(level[2, 2]) < 1e-12                              # forward is horizontal
    drone = query_c2w_from_angles(-60.0, 45.0, 0.0)
    assert drone[2, 2] == pytest.approx(-math.sqrt(0.5))          # forward 45 deg below the horizon
    # yaw is the heading in satellite pixels: forward (east, south) = (cos yaw, sin yaw)
    fwd = query_c2w_from_angles(30.0, 90.0, 0.0)[:, 2]
    assert np.allclose([fwd[0], -fwd[1]], [math.cos(math.radians(30)), math.sin(math.radians(30))])
    assert np.allclose(relative_rotation(10, 20, 30), _rz(10) @ _ry(20) @ _rx(30))


def test_query_mask_lies_inside_the_projected_building(dataset):
    for _, rec, extra in _pairs(dataset):
        qc = extra["query_camera"]
        cam = PinholeCamera(np.asarray(qc["center_world"]), np.asarray(qc["c2w_opencv"]), qc["width"], qc["fov_deg"])
        poly = np.asarray(extra["footprint_world"])
        h = extra["building_height_m"]
        verts = np.concatenate([np.column_stack([poly, np.zeros(len(poly))]), np.column_stack([poly, np.full(len(poly), h)])])
        uv, z = cam.project(verts)
        assert (z > 0).all()
        x, y, w, hh = rec["mono_bbox"]
        lo, hi = uv.min(0), uv.max(0)
        assert x >= lo[0] - 1 and y >= lo[1] - 1 and x + w <= hi[0] + 1 and y + hh <= hi[1] + 1


def test_points_inside_masks_and_boxes_are_tight(dataset):
    for split, rec, _ in _pairs(dataset):
        for prefix, seg, box, point in (("mono", "mono_segmentation", "mono_bbox", "mono_point"),
                                        ("sate", "sate_segmentation", "sate_bbox", "sate_point")):
            mask = _decode(rec[seg])
            col, row = rec[point]
            assert mask[int(row), int(col)], f"{split} {prefix} point outside its mask"
            rows, cols = np.nonzero(mask)
            tight = [cols.min(), rows.min(), cols.max() - cols.min() + 1, rows.max() - rows.min() + 1]
            assert rec[box] == [float(v) for v in tight], f"{split} {prefix} box is not the tight box"
            rle = {"size": rec[seg]["size"], "counts": rec[seg]["counts"].encode()}
            assert np.allclose(mask_utils.toBbox(rle), rec[box])


def test_categories_follow_the_area_rules(dataset):
    crop = SynthCitySettings(**SMALL).crop_size
    for _, rec, _ in _pairs(dataset):
        mask = _decode(rec["sate_segmentation"])
        frac = mask.sum() / crop**2
        assert rec["size_category"] == ("small" if frac < 0.05 else "medium" if frac < 0.2 else "large")
        _, _, w, h = rec["sate_bbox"]
        assert rec["shape_category"] == ("regular" if mask.sum() / (w * h) >= 0.7 else "irregular")


def test_triplets_reference_existing_views_of_one_building(dataset):
    for name in ("seen", "unseen"):
        items = json.loads((dataset / "triplets" / f"{name}_triplets.json").read_text())
        for it in items:
            for key in ("ground_image", "drone_image", "satellite_image"):
                assert (dataset / it[key]).is_file(), it[key]
            drone_mask = _decode(it["drone_segmentation"])
            ground_mask = _decode(it["ground_segmentation"])
            assert ground_mask[int(it["ground_image_point"]["y"]), int(it["ground_image_point"]["x"])]
            rle = {"size": it["drone_segmentation"]["size"], "counts": it["drone_segmentation"]["counts"].encode()}
            assert np.allclose(mask_utils.toBbox(rle), it["drone_image_bbox"])
            ids = dataset / "urban" / it["city"] / "ids"
            g_ids = cv2.imread(str(ids / (Path(it["ground_image"]).stem + ".png")), cv2.IMREAD_UNCHANGED)
            d_ids = cv2.imread(str(ids / (Path(it["drone_image"]).stem + ".png")), cv2.IMREAD_UNCHANGED)
            assert (g_ids[ground_mask] == it["building_id"]).all()
            assert (d_ids[drone_mask] == it["building_id"]).all()


# ------------------------------------------------------------------------------------ rasterizer
def test_zbuffer_keeps_the_nearest_triangle_whatever_the_order():
    s = 16
    near = np.array([[[2.0, 2.0], [14.0, 2.0], [2.0, 14.0]]])
    far = np.array([[[0.0, 0.0], [16.0, 0.0], [0.0, 16.0]]])
    for order in ((near, far), (far, near)):
        qbuf, owner = np.full(s * s, -np.inf), np.full(s * s, -1, np.int64)
        xy = np.concatenate(order)
        q = np.array([[1.0] * 3, [0.5] * 3]) if order[0] is near else np.array([[0.5] * 3, [1.0] * 3])
        rasterize(xy, q, s, qbuf, owner)
        near_idx = 0 if order[0] is near else 1
        inside = MplPath(near[0]).contains_points(
            np.stack(np.meshgrid(np.arange(s) + 0.5, np.arange(s) + 0.5), -1).reshape(-1, 2))
        assert (owner[inside] == near_idx).all() and np.allclose(qbuf[inside], 1.0)


def test_near_plane_clipping_keeps_the_visible_part_of_a_wall():
    """A wall beside the camera extending behind it covers exactly the pixels whose rays hit it."""
    from gageo.synthcity.render import GroundMap, Lighting, Mesh, render_pinhole

    cam = PinholeCamera(np.array([0.0, 0.0, 1.0]), query_c2w_from_angles(-90.0, 90.0), 32, 90.0)  # facing north
    x = 3.0   # wall plane x = 3 (to the right), from y = -20 (behind) to y = 40, z in [0, 10]
    quad = np.array([[x, -20, 0], [x, 40, 0], [x, 40, 10], [x, -20, 10]], float)
    tris = np.stack([quad[[0, 1, 2]], quad[[0, 2, 3]]])
    mesh = Mesh(tris, np.zeros((2, 3, 2)), np.tile([-1.0, 0, 0], (2, 1)), np.ones((2, 3), np.float32),
                np.zeros((2, 4), np.float32), np.array([7, 7], np.int32), np.zeros(2, np.uint8))
    ground = GroundMap(np.zeros((4, 4, 3), np.float32), (-100.0, 100.0), 50.0, np.zeros(3, np.float32))
    view = render_pinhole(cam, mesh, ground, Lighting(np.array([0.0, 0.0, 1.0])))
    rays = cam.pixel_rays()
    t = (x - cam.center[0]) / np.where(rays[..., 0] > 1e-9, rays[..., 0], np.nan)
    hit_y, hit_z = cam.center[1] + t * rays[..., 1], cam.center[2] + t * rays[..., 2]
    expected = (t > 0) & (hit_y > -20) & (hit_y < 40) & (hit_z > 0) & (hit_z < 10)
    assert expected.sum() > 100
    assert ((view.instance == 7) == expected).mean() > 0.99


# ------------------------------------------------------------------------------------ determinism / reuse
def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".synthcity.lock"}


TINY = dict(cities=1, unseen_cities=1, ground_pairs_per_city=6, drone_pairs_per_city=6, unseen_pairs_per_city=4,
            city_size_m=260.0, tile_extent_m=160.0, raw_size=214)


def test_same_seed_gives_identical_bytes_whatever_the_process_count(tmp_path):
    a = generate(tmp_path / "a", SynthCitySettings(**TINY, seed=1, workers=1), progress=False)
    b = generate(tmp_path / "b", SynthCitySettings(**TINY, seed=1, workers=2), progress=False)
    c = generate(tmp_path / "c", SynthCitySettings(**TINY, seed=2, workers=1), progress=False)
    da, db, dc = _tree_digest(a), _tree_digest(b), _tree_digest(c)
    assert da == db
    assert da != dc


def test_ensure_dataset_reuses_and_regenerates_by_fingerprint(tmp_path):
    root = tmp_path / "d"
    ensure_dataset(root, dict(TINY, seed=3), progress=False)
    manifest = root / "synthcity.json"
    stamp = manifest.stat().st_mtime_ns
    ensure_dataset(root, SynthCitySettings(**TINY, seed=3, workers=2), progress=False)   # workers: same data
    assert manifest.stat().st_mtime_ns == stamp
    ensure_dataset(root, dict(TINY, seed=4), progress=False)
    assert read_manifest(root)["settings"]["seed"] == 4
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("user data")
    with pytest.raises(FileExistsError):
        ensure_dataset(foreign, dict(TINY), progress=False)
    assert (foreign / "notes.txt").read_text() == "user data"


def _all_bytes(root: Path) -> dict[str, str]:
    """Every file but the generator's lock (which ensure_dataset takes first)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".synthcity.lock"}


@pytest.mark.parametrize("stray", ["old_manifest", "copied_manifest"])
def test_a_stray_manifest_in_a_cmaloc_folder_deletes_nothing(tmp_path, stray):
    """json/ + urban/ is real CMA-Loc's layout: a synthcity.json standing in such a folder (an older
    manifest without a file list, or one copied from a real SynthCity output) must not make a generation
    remove the user's files."""
    root = tmp_path / "CMA-Loc"
    (root / "json").mkdir(parents=True)
    (root / "json" / "test_all.json").write_text('[{"real": "annotations"}]')
    (root / "urban" / "city" / "mono").mkdir(parents=True)
    (root / "urban" / "city" / "mono" / "photo.png").write_bytes(b"a user's photo")
    if stray == "old_manifest":
        manifest = {"generator": "synthcity-6", "fingerprint": "0" * 16, "settings": {}, "complete": True}
    else:
        other = generate(tmp_path / "other", dict(TINY, seed=5), progress=False)
        manifest = read_manifest(other)
    (root / "synthcity.json").write_text(json.dumps(manifest))
    before = _all_bytes(root)
    with pytest.raises(FileExistsError) as err:
        ensure_dataset(root, dict(TINY, seed=6), progress=False)
    assert str(root) in str(err.value)
    if stray == "old_manifest":
        assert "delete the folder by hand" in str(err.value)
    else:
        assert "json/test_all.json" in str(err.value)  # the first file it did not write
    assert _all_bytes(root) == before


def test_regeneration_removes_only_its_own_unchanged_files(tmp_path):
    root = generate(tmp_path / "d", dict(TINY, seed=3), progress=False)
    listed = read_manifest(root)["files"]
    assert "json/test_all.json" in listed and any(k.startswith("urban/") for k in listed)
    assert set(listed) == {str(p.relative_to(root)) for p in root.rglob("*")
                           if p.is_file() and p.name not in ("synthcity.json", ".synthcity.lock")}
    (root / "preview_test.png").write_bytes(b"beside the layout folders: kept")
    added = root / "urban" / "notes.txt"
    added.write_text("mine")
    with pytest.raises(FileExistsError, match=r"urban/notes.txt is not a file SynthCity generated"):
        ensure_dataset(root, dict(TINY, seed=4), progress=False)
    added.unlink()
    changed = root / "json" / "val_all.json"
    changed.write_text(changed.read_text() + " ")
    before = _all_bytes(root)
    with pytest.raises(FileExistsError, match=rf"{root}: json/val_all.json changed since SynthCity generated it"):
        ensure_dataset(root, dict(TINY, seed=4), progress=False)
    assert _all_bytes(root) == before  # checked before anything was removed
    changed.write_text(changed.read_text()[:-1])
    ensure_dataset(root, dict(TINY, seed=4), progress=False)
    assert read_manifest(root)["settings"]["seed"] == 4
    assert (root / "preview_test.png").read_bytes() == b"beside the layout folders: kept"


def test_an_interrupted_generation_is_refused_with_what_to_do(tmp_path):
    root = tmp_path / "d"
    (root / "urban" / "city").mkdir(parents=True)
    (root / "urban" / "city" / "half_written.png").write_bytes(b"x")
    (root / "synthcity.json").write_text(json.dumps({"fingerprint": "0", "settings": {}, "complete": False,
                                                     "files": {}}))
    with pytest.raises(FileExistsError, match="interrupted generation.*delete the folder by hand"):
        ensure_dataset(root, dict(TINY), progress=False)
    assert (root / "urban" / "city" / "half_written.png").is_file()


def test_settings_fingerprint_and_validation():
    base = SynthCitySettings()
    assert base.fingerprint() == SynthCitySettings(workers=5).fingerprint()
    assert base.fingerprint() != SynthCitySettings(seed=1).fingerprint()
    assert SynthCitySettings.from_any({"cities": "3", "drone_altitude_m": "30,45"}).drone_altitude_m == (30.0, 45.0)
    with pytest.raises(ValueError, match="unknown SynthCity setting"):
        SynthCitySettings.from_any({"citys": 3})
    with pytest.raises(ValueError, match="crop_size"):
        SynthCitySettings(crop_size=300, raw_size=280).validate()
    paper = SynthCitySettings.paper_like()
    assert (paper.query_size, paper.crop_size, paper.raw_size) == (518, 518, 1280)


def test_cli_and_contact_sheet(dataset, tmp_path):
    from gageo.synthcity.__main__ import main

    png = tmp_path / "sheet.png"
    assert main(["preview", f"out={dataset}", "split=test", "n=4", f"file={png}"]) == 0
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 400
    with pytest.raises(SystemExit, match="key=value"):
        main(["generate", "out"])


def test_raw_tile_follows_the_crop_unless_given():
    assert SynthCitySettings().raw_size == 280
    assert SynthCitySettings(crop_size=200).raw_size == 500
    assert SynthCitySettings(crop_size=200, raw_size=420).raw_size == 420
    assert SynthCitySettings().fingerprint() == SynthCitySettings(raw_size=280).fingerprint()


def test_paper_like_sizes_generate_consistent_records(tmp_path):
    """518 px queries and crops from 1280 px raw tiles (small city so the test stays quick)."""
    settings = SynthCitySettings.paper_like(cities=1, unseen_cities=0, ground_pairs_per_city=3,
                                            drone_pairs_per_city=3, city_size_m=220.0, tile_extent_m=180.0,
                                            val_fraction=0.0, test_fraction=0.0, workers=1)
    root = generate(tmp_path / "paper", settings, progress=False)
    recs = json.loads((root / "json" / "train_all.json").read_text())
    assert {r["task_type"] for r in recs} == {"ground", "drone"}
    for rec in recs:
        assert rec["mono_segmentation"]["size"] == [518, 518] and rec["sate_segmentation"]["size"] == [1280, 1280]
        mono = cv2.imread(str(root / "urban" / rec["city"] / "mono" / rec["mono_filename"]))
        assert mono.shape[:2] == (518, 518)
        x, y, w, h = rec["sate_bbox"]
        assert 12 * 518 / 112 <= max(w, h) <= 1280    # buildings keep their ground size at the finer GSD


def test_cvogl_export_reads_back_through_the_cvogl_reader(dataset, tmp_path):
    from gageo.synthcity.cvogl_export import export_cvogl

    dest = export_cvogl(dataset, tmp_path / "cv", splits=("test",))
    cvogl = pytest.importorskip("gageo.data.cvogl")
    for subset, hw in (("CVOGL_DroneAerial", (256, 256)), ("CVOGL_SVI", (256, 512))):
        items = torch_load(dest / "CVOGL" / subset / f"{subset}_test.pth")
        assert items, subset
        for item in items:
            assert len(item) == 8 and item[7] == "building"
            query = cv2.imread(str(dest / "CVOGL" / subset / "query" / item[1]))
            sat = cv2.imread(str(dest / "CVOGL" / subset / "satellite" / item[2]))
            assert query.shape[:2] == hw and sat.shape[:2] == (1024, 1024)
            x1, y1, x2, y2 = item[5]
            mask = cv2.imread(str(dest / "CVOGL-Seg" / subset / "mask-satellite" /
                                  f"{Path(item[2]).stem}--bbox({int(round(x1))},{int(round(y1))},"
                                  f"{int(round(x2))},{int(round(y2))}).jpg"), cv2.IMREAD_GRAYSCALE) > 127
            rows, cols = np.nonzero(mask)
            assert abs(cols.min() - x1) <= 1 and abs(cols.max() + 1 - x2) <= 1 and abs(rows.min() - y1) <= 1
        ds = cvogl.CVOGLDataset(dest / "CVOGL", subset=subset, split="test", image_size=112,
                                seg_root=dest / "CVOGL-Seg")
        assert len(ds) == len(items)
        sample = ds[0]
        assert sample["target_mask"].sum() > 0


def torch_load(path):
    import torch

    return torch.load(path, weights_only=True)
