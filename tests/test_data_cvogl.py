"""CVOGL / CVOGL-Seg reader and the panorama -> pinhole conversion (spherical geometry checks), and the
University-1652-style triplet reader."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from gageo.data.cvogl import (
    PANORAMA_HEADINGS_DEG,
    CVOGLDataset,
    choose_heading,
    direction_to_lonlat,
    panorama_pixel_to_direction,
    panorama_to_pinhole,
    parse_mask_name,
    pinhole_directions,
    project_direction,
)
from gageo.data.schema import collate
from gageo.data.university1652 import TripletDataset
from gageo.data.validation import DataValidationError
from helpers.datasets import write_cvogl_folder, write_triplets

SIZE = 65  # odd, so the optical axis is a pixel centre
SVI_CLICKS = ((40.0, 130.0), (300.0, 120.0), (455.0, 100.0), (200.0, 20.0))  # last: 76° up -> centre fallback


@pytest.fixture(scope="module")
def cvogl(tmp_path_factory):
    base = tmp_path_factory.mktemp("cvogl")
    write_cvogl_folder(base / "CVOGL", seg_root=base / "CVOGL-Seg", svi_clicks=SVI_CLICKS, drone_records=2, seed=5)
    return base


def test_pinhole_ray_geometry_matches_spherical_model():
    heading = 30.0
    directions = pinhole_directions(SIZE, 90.0, heading)
    lon, lat = direction_to_lonlat(directions)
    centre = SIZE // 2
    assert math.degrees(lon[centre, centre]) == pytest.approx(heading, abs=1e-9)
    assert lat[centre, centre] == pytest.approx(0.0, abs=1e-12)
    # the horizontal edges of a 90° view are ±45° of longitude away (pixel-centre convention)
    half_extent = math.degrees(math.atan((SIZE - 1) / SIZE))
    assert math.degrees(lon[centre, -1]) - heading == pytest.approx(half_extent, abs=1e-9)
    assert math.degrees(lon[centre, 0]) - heading == pytest.approx(-half_extent, abs=1e-9)
    assert lat[0, centre] > 0 > lat[-1, centre]  # image rows go downwards
    # angle to the optical axis = atan(r / f) for every pixel
    focal = (SIZE / 2) / math.tan(math.radians(45))
    axis = directions[centre, centre]
    ys, xs = np.mgrid[0:SIZE, 0:SIZE] - (SIZE - 1) / 2
    angles = np.arccos(np.clip(directions @ axis, -1, 1))
    np.testing.assert_allclose(angles, np.arctan(np.hypot(xs, ys) / focal), atol=1e-12)


@pytest.mark.parametrize("uv", [(10.0, 100.0), (133.0, 140.0), (260.0, 128.0), (500.0, 90.0)])
def test_click_reprojection_preserves_direction(uv):
    width, height = 512, 256
    heading, click, how = choose_heading(uv, width, height, SIZE)
    assert how == "fixed" and heading in PANORAMA_HEADINGS_DEG
    assert 0 <= click[0] <= SIZE - 1 and 0 <= click[1] <= SIZE - 1
    # the ray through the re-projected click is the click's panorama direction
    focal = (SIZE / 2) / math.tan(math.radians(45))
    x, y = (click - (SIZE - 1) / 2) / focal
    h = math.radians(heading)
    ray = np.array([x * math.cos(h) + math.sin(h), -y, -x * math.sin(h) + math.cos(h)])
    ray /= np.linalg.norm(ray)
    np.testing.assert_allclose(ray, panorama_pixel_to_direction(uv[0], uv[1], width, height), atol=1e-12)
    # the earlier headings in the official order really did not contain the click
    direction = panorama_pixel_to_direction(uv[0], uv[1], width, height)
    for earlier in PANORAMA_HEADINGS_DEG[: PANORAMA_HEADINGS_DEG.index(heading)]:
        p = project_direction(direction, SIZE, 90.0, earlier)
        assert p is None or not (0 <= p[0] <= SIZE - 1 and 0 <= p[1] <= SIZE - 1)


def test_heading_fallbacks():
    # 60° latitude: no level 90° view contains it, not even at its own longitude -> image centre
    heading, click, how = choose_heading((256.0, 256 * (0.5 - 60 / 180)), 512, 256, SIZE)
    assert how == "centre" and heading == pytest.approx(0.0)
    np.testing.assert_allclose(click, [(SIZE - 1) / 2] * 2)
    # 40° latitude at a fixed heading's edge: fixed views miss it, its own longitude catches it
    u = (0.0 + 180) / 360 * 512
    heading, click, how = choose_heading((u, 256 * (0.5 - 40 / 180)), 512, 256, SIZE)
    assert how == "click_longitude" and heading == pytest.approx(0.0)
    assert click[0] == pytest.approx((SIZE - 1) / 2)


def test_pinhole_image_shows_the_clicked_content():
    rng = np.random.default_rng(0)
    pano = rng.integers(0, 80, size=(256, 512, 3), dtype=np.uint8)
    import cv2

    uv = (300.0, 120.0)
    cv2.circle(pano, (300, 120), 5, (255, 0, 255), -1)
    heading, click, _ = choose_heading(uv, 512, 256, SIZE)
    view = panorama_to_pinhole(pano, heading, SIZE)
    x, y = (int(round(v)) for v in click)
    assert view[y, x].tolist() == [255, 0, 255]
    # content at a pinhole pixel = panorama content along that pixel's ray (nearest pixel check)
    lon, lat = direction_to_lonlat(pinhole_directions(SIZE, 90.0, heading))
    u = ((lon + math.pi) / (2 * math.pi) * 512).round().astype(int) % 512
    v = ((math.pi / 2 - lat) / math.pi * 256).round().astype(int)
    magenta_view = (view == [255, 0, 255]).all(-1)
    assert magenta_view.sum() > 0
    assert (pano[v[magenta_view], u[magenta_view]] == [255, 0, 255]).all(-1).mean() > 0.8


def test_mask_name_parsing():
    stem, box = parse_mask_name("539827_4880079_300_32615--bbox(258,325,592,657).jpg")
    assert stem == "539827_4880079_300_32615" and box.tolist() == [258, 325, 592, 657]
    assert parse_mask_name("nobox.jpg") is None


def test_svi_reader(cvogl):
    ds = CVOGLDataset(cvogl / "CVOGL", subset="CVOGL_SVI", split="test", image_size=SIZE, seg_root=cvogl / "CVOGL-Seg")
    assert len(ds) == len(SVI_CLICKS) and ds.prompt_types == ("point",)
    for i in range(len(SVI_CLICKS)):
        s = ds[i]
        assert s["setup"] == "g2s" and s["query_image"].shape == (3, SIZE, SIZE)
        x, y = s["prompt_point"].tolist()
        assert 0 <= x <= SIZE - 1 and 0 <= y <= SIZE - 1
        if i < 3:  # the disc painted at the click is under the re-projected click (JPEG: roughly magenta)
            r, g, b = (s["query_image"][:, int(round(y)), int(round(x))] * 255).tolist()
            assert r > 180 and b > 180 and g < 90
        else:
            assert (x, y) == ((SIZE - 1) / 2, (SIZE - 1) / 2)
        assert not s["has_pose"] and not s["has_rotation"]
        assert "prompt_box" not in s and "prompt_mask" not in s


def test_target_box_and_cvogl_seg_mask(cvogl):
    ds = CVOGLDataset(cvogl / "CVOGL", subset="CVOGL_DroneAerial", image_size=128, seg_root=cvogl / "CVOGL-Seg")
    records = torch.load(cvogl / "CVOGL" / "CVOGL_DroneAerial" / "CVOGL_DroneAerial_test.pth", weights_only=True)
    for i, s in enumerate(ds):
        bbox = np.array(records[i][5]) * 128 / 1024
        cx, cy, w, h = s["target_box"].tolist()
        np.testing.assert_allclose([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], bbox / 128, atol=1e-6)
        # the chosen mask is the record's (max IoU), not the distractor: its pixels fill the box
        assert f"bbox({int(records[i][5][0])}," in ds.records[i].mask_file.name
        mask = s["target_mask"][0]
        ys, xs = torch.nonzero(mask, as_tuple=True)
        assert abs(xs.min().item() - bbox[0]) <= 1.5 and abs(xs.max().item() + 1 - bbox[2]) <= 1.5
        # drone click scaled from 256 to 128
        assert s["prompt_point"].tolist() == pytest.approx([v * 128 / 256 for v in records[i][4]])
        assert s["setup"] == "d2s" and s["meta"]["size_category"] in ("small", "medium", "large")
    batch = collate([ds[0], ds[1]])
    assert batch["target_mask"].shape == (2, 1, 128, 128)


def test_without_seg_root_the_mask_is_the_filled_box(cvogl):
    ds = CVOGLDataset(cvogl / "CVOGL", subset="CVOGL_DroneAerial", image_size=64)
    s = ds[0]
    cx, cy, w, h = s["target_box"].tolist()
    assert ds.records[0].mask_file is None
    x1, y1, x2, y2 = ((cx - w / 2) * 64, (cy - h / 2) * 64, (cx + w / 2) * 64, (cy + h / 2) * 64)
    centres = np.arange(64) + 0.5
    inside_x = (centres >= x1) & (centres < x2)
    inside_y = (centres >= y1) & (centres < y2)
    np.testing.assert_array_equal(s["target_mask"][0].numpy(), np.outer(inside_y, inside_x).astype(np.float32))


def test_bad_cvogl_record_is_named(cvogl, tmp_path):
    import shutil

    root = tmp_path / "CVOGL"
    shutil.copytree(cvogl / "CVOGL", root)
    path = root / "CVOGL_DroneAerial" / "CVOGL_DroneAerial_test.pth"
    records = torch.load(path, weights_only=True)
    broken = list(records[1])
    broken[4] = (999.0, 5.0)  # click outside the 256² drone query
    records[1] = tuple(broken)
    torch.save(records, path)
    with pytest.raises(DataValidationError, match=r"CVOGL_DroneAerial_test.pth: record 1: field 'click_xy'"):
        CVOGLDataset(root, subset="CVOGL_DroneAerial", image_size=64)
    assert len(CVOGLDataset(root, subset="CVOGL_DroneAerial", image_size=64, on_bad_record="skip")) == 1


def test_triplets(tmp_path):
    path = write_triplets(tmp_path / "University-Release", count=4, seed=2)
    ds = TripletDataset(path, image_size=80)
    items = json.loads(path.read_text())
    assert len(ds) == 4 and ds.prompt_types == ("point",)
    for i, s in enumerate(ds):
        assert s["setup"] == "g2d" and "prompt_box" not in s
        box = items[i]["drone_image_bbox"]
        cx, cy, w, h = s["target_box"].tolist()
        assert w == pytest.approx(box[2] / 160) and cx == pytest.approx((box[0] + box[2] / 2) / 160)
        point = items[i]["ground_image_point"]
        assert s["prompt_point"].tolist() == pytest.approx([point["x"] * 80 / 192, point["y"] * 80 / 144])
        assert s["target_mask"].sum() > 0
    items[0]["drone_image_bbox"] = [0.0, 0.0, -3.0, 4.0]
    path.write_text(json.dumps(items))
    with pytest.raises(DataValidationError, match=r"record 0: field 'drone_image_bbox'"):
        TripletDataset(path, image_size=80)


def test_record_file_with_objects_needs_explicit_trust(cvogl, tmp_path):
    import shutil

    root = tmp_path / "CVOGL"
    shutil.copytree(cvogl / "CVOGL", root)
    path = root / "CVOGL_DroneAerial" / "CVOGL_DroneAerial_test.pth"
    records = torch.load(path, weights_only=True)
    torch.save([tuple(np.asarray(v) if i == 4 else v for i, v in enumerate(r)) for r in records], path)
    from gageo.data.transforms import DataError

    with pytest.raises(DataError, match="trust_pickle=True"):
        CVOGLDataset(root, subset="CVOGL_DroneAerial", image_size=64)
    trusted = CVOGLDataset(root, subset="CVOGL_DroneAerial", image_size=64, trust_pickle=True)
    assert trusted[0]["prompt_point"].tolist() == pytest.approx([v * 64 / 256 for v in records[0][4]])
