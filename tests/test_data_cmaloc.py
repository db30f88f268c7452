"""CMA-Loc reader against the official dataset classes (``reference/vectors/dataset_val.*``) and the
training-crop rule (window contains target and camera) as a property over many seeds."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from gageo.data.cmaloc import CMALocDataset, CMALocRecord
from gageo.data.fixtures import write_cmaloc_folder
from gageo.data.prompts import box_prompt_from_cxcywh, box_prompt_from_xywh
from gageo.data.transforms import xyxy_to_cxcywh_normalised


@pytest.fixture(scope="module")
def official(vectors_dir):
    info = json.loads((vectors_dir / "dataset_val.json").read_text())
    tensors = load_file(str(vectors_dir / "dataset_val.safetensors"))
    return info, tensors


def _u8(image: torch.Tensor) -> np.ndarray:
    return (image * 255).round().to(torch.uint8).numpy()


def _bits(tensors, key: str, width: int) -> np.ndarray:
    return np.unpackbits(tensors[key], axis=-1, count=width).astype(np.float32)


def _dataset(vectors_dir, info, style: str, view_subset: str = "all") -> CMALocDataset:
    kwargs = info["CrossViewDataset_kwargs"]
    size = kwargs["mono_size"] if style == "crossview" else info["EvalDataset_kwargs"]["img_size"]
    return CMALocDataset(
        vectors_dir / info["json"].split("/json/")[0],
        split="val",
        json_file=vectors_dir / info["json"],
        data_root=vectors_dir / info["data_root"],
        image_size=size,
        style=style,
        raw_satellite_size=kwargs["sat_size"],
        view_subset=view_subset,
    )


def test_crossview_style_matches_official_crossview_dataset(vectors_dir, official):
    info, t = official
    ds = _dataset(vectors_dir, info, "crossview")
    assert len(ds) == len(info["samples"])
    for i, expected in enumerate(info["samples"]):
        s = ds[i]
        p = f"crossview.{i}."
        size = s["query_image"].shape[-1]
        assert s["meta"]["city"] == expected["city"]
        assert s["meta"]["query_file"].endswith("/" + expected["mono_filename"])
        assert s["meta"]["reference_file"].endswith("/" + expected["sat_filename"])
        np.testing.assert_array_equal(_u8(s["query_image"]), t[p + "front_view_u8"])
        np.testing.assert_array_equal(_u8(s["reference_image"]), t[p + "satellite_view_u8"])
        # official keeps float64 when the query was resized; our batch is float32 by contract
        np.testing.assert_array_equal(s["prompt_point"].numpy(), t[p + "mono_point"].astype(np.float32))
        assert s["prompt_point"].dtype == torch.float32
        torch.testing.assert_close(s["prompt_box"], box_prompt_from_cxcywh(t[p + "mono_bbox"], size), rtol=0, atol=0)
        np.testing.assert_array_equal(s["target_box"].numpy(), t[p + "sat_bbox"])
        np.testing.assert_array_equal(s["camera_position"].numpy(), t[p + "camera_position"])
        np.testing.assert_array_equal(s["rotation"].numpy(), t[p + "rotation_matrix"])
        np.testing.assert_array_equal(s["prompt_mask"].numpy(), _bits(t, p + "mono_mask_bits", size))
        np.testing.assert_array_equal(s["target_mask"].numpy(), _bits(t, p + "sat_mask_bits", size))


def test_eval_style_matches_official_eval_dataset(vectors_dir, official):
    info, t = official
    ds = _dataset(vectors_dir, info, "eval")
    for i, expected in enumerate(info["EvalDataset_samples"]):
        s = ds[i]
        p = f"evalds.{i}."
        size = s["query_image"].shape[-1]
        front = t[p + "front_view_u8"] if p + "front_view_u8" in t else t[expected["front_view"]["same_as"]]
        sat = t[p + "sat_view_u8"] if p + "sat_view_u8" in t else t[expected["sat_view"]["same_as"]]
        np.testing.assert_array_equal(_u8(s["query_image"]), front)
        np.testing.assert_array_equal(_u8(s["reference_image"]), sat)
        np.testing.assert_array_equal(s["prompt_point"].numpy(), t[p + "mono_point"])
        torch.testing.assert_close(s["prompt_box"], box_prompt_from_xywh(t[p + "mono_bbox"], size), rtol=0, atol=0)
        expected_box = xyxy_to_cxcywh_normalised(t[p + "gt_bbox_xyxy"], size, clip=True)
        np.testing.assert_array_equal(s["target_box"].numpy(), expected_box)
        np.testing.assert_array_equal(s["camera_position"].numpy(), t[p + "gt_position"])
        np.testing.assert_array_equal(s["rotation"].numpy(), t[p + "gt_rotation_matrix"])
        np.testing.assert_array_equal(s["prompt_mask"].numpy(), _bits(t, f"crossview.{i}.mono_mask_bits", size))
        np.testing.assert_array_equal(s["target_mask"].numpy(), _bits(t, f"crossview.{i}.sat_mask_bits", size))
        assert bool(s["has_pose"]) == expected["has_pose"]
        assert bool(s["has_rotation"]) == expected["has_rotation"]
        for key in ("task_type", "size_category", "shape_category", "index"):
            assert s["meta"][key] == expected[key]
        assert s["setup"] == ("d2s" if expected["task_type"] == "drone" else "g2s")


def test_eval_and_crossview_differ_only_where_official_loaders_do(vectors_dir, official):
    info, t = official
    crossview, evaluation = _dataset(vectors_dir, info, "crossview"), _dataset(vectors_dir, info, "eval")
    for i, expected in enumerate(info["EvalDataset_samples"]):
        a, b = crossview[i], evaluation[i]
        if not expected["has_pose"]:  # crossview: unclipped default centre; eval: zeros
            assert (a["camera_position"] > 1).all() and (b["camera_position"] == 0).all()
        resized = "same_as" not in expected["front_view"]
        assert torch.equal(a["query_image"], b["query_image"]) != resized


@pytest.mark.parametrize("subset", ["all", "d2s", "g2s", "drone_to_satellite", "ground_to_satellite"])
def test_view_subset_counts(vectors_dir, official, subset):
    info, _ = official
    ds = _dataset(vectors_dir, info, "eval", view_subset=subset)
    short = {"drone_to_satellite": "d2s", "ground_to_satellite": "g2s"}.get(subset, subset)
    assert len(ds) == info["view_subset_counts"][short]
    if short != "all":
        assert all(ds[i]["setup"] == short for i in range(len(ds)))


@pytest.fixture(scope="module")
def cmaloc_folder(tmp_path_factory):
    return write_cmaloc_folder(tmp_path_factory.mktemp("cmaloc"), records_per_split={"train": 10}, seed=3)


def _raw_geometry(ds: CMALocDataset, rec):
    box = rec.sate_bbox
    camera = ds._camera_px(rec) if rec.camera_position is not None else None
    return box, camera


@pytest.mark.parametrize("style", ["eval", "crossview"])
def test_training_crop_contains_target_and_camera(cmaloc_folder, style):
    ds = CMALocDataset(cmaloc_folder, split="train", image_size=56, crop_size=112, raw_satellite_size=280, style=style)
    assert ds.crop == "random" and ds.reference_folder == "sate"
    size = ds.image_size
    generator = torch.Generator().manual_seed(0)
    for index, rec in enumerate(ds.records):
        width, height = ds.reference_size(rec)
        box, camera = _raw_geometry(ds, rec)
        if style == "crossview" and camera is None:
            camera = ds._camera_px(rec)
        offsets = set()
        for _ in range(40):
            x0, y0 = ds.crop_window(rec, generator)
            offsets.add((x0, y0))
            assert 0 <= x0 <= width - ds.crop_size and 0 <= y0 <= height - ds.crop_size
            assert x0 <= box[0] and box[0] + box[2] <= x0 + ds.crop_size
            assert y0 <= box[1] and box[1] + box[3] <= y0 + ds.crop_size
            if camera is not None:
                assert x0 <= camera[0] <= x0 + ds.crop_size and y0 <= camera[1] <= y0 + ds.crop_size
        assert len(offsets) > 1  # the window really is random
        # the sample built from a window: target inside [0, 1], mask inside the box, camera in [0, 1]
        torch.manual_seed(index)
        s = ds[index]
        cx, cy, w, h = s["target_box"].tolist()
        assert 0 <= cx - w / 2 and cx + w / 2 <= 1 and 0 <= cy - h / 2 and cy + h / 2 <= 1
        # the box is the full un-clipped target (no part was cut by the window)
        assert w * ds.crop_size == pytest.approx(box[2], abs=1e-3) and h * ds.crop_size == pytest.approx(box[3], abs=1e-3)
        ys, xs = torch.nonzero(s["target_mask"][0], as_tuple=True)
        assert xs.min() >= np.floor((cx - w / 2) * size) - 1 and xs.max() <= np.ceil((cx + w / 2) * size) + 1
        if camera is not None:
            assert ((s["camera_position"] >= 0) & (s["camera_position"] <= 1)).all()


def test_training_crop_falls_back_to_union_centre(cmaloc_folder):
    ds = CMALocDataset(cmaloc_folder, split="train", image_size=56, crop_size=60, raw_satellite_size=280)
    rec = ds.records[0]
    rec.camera_position = np.array([1.0, 1.0])  # far from the box: no 60-px window holds both
    box = rec.sate_bbox
    union = (1.0, 1.0, box[0] + box[2], box[1] + box[3])
    x0, y0 = ds.crop_window(rec, torch.Generator().manual_seed(0))
    assert x0 == min(max(round((union[0] + union[2]) / 2 - 30), 0), 280 - 60)
    assert y0 == min(max(round((union[1] + union[3]) / 2 - 30), 0), 280 - 60)


def test_crop_window_property_over_random_geometry(cmaloc_folder):
    """Random raw sizes, boxes (partly outside too) and cameras: whenever some whole-pixel window can hold
    the (image-clipped) box and the camera, the drawn window does; otherwise it is the clamped union centre."""
    ds = CMALocDataset(cmaloc_folder, split="train", image_size=56, crop_size=112, raw_satellite_size=280)
    template = ds.records[0]
    rng = np.random.default_rng(0)
    generator = torch.Generator().manual_seed(1)
    contained = fallback = 0
    for _ in range(2000):
        size = int(rng.integers(20, 130))
        width, height = int(rng.integers(size, 300)), int(rng.integers(size, 300))
        x, y = rng.uniform(-10, width), rng.uniform(-10, height)
        box = np.array([x, y, rng.uniform(1, 0.9 * size), rng.uniform(1, 0.9 * size)])
        camera = np.array([rng.uniform(0, width), rng.uniform(0, height)])
        rec = CMALocRecord(**{**template.__dict__, "sate_bbox": box, "camera_position": camera,
                              "reference_size": (width, height)})
        ds.crop_size = size
        x0, y0 = ds.crop_window(rec, generator)
        assert 0 <= x0 <= width - size and 0 <= y0 <= height - size
        x1, y1 = max(box[0], 0), max(box[1], 0)
        x2, y2 = min(box[0] + box[2], width), min(box[1] + box[3], height)
        ux1, uy1, ux2, uy2 = min(x1, camera[0]), min(y1, camera[1]), max(x2, camera[0]), max(y2, camera[1])
        # windows are whole-pixel crops (no resampling): an integer offset must fit on each axis
        fits_x = max(0, np.ceil(ux2 - size)) <= min(width - size, np.floor(ux1))
        fits_y = max(0, np.ceil(uy2 - size)) <= min(height - size, np.floor(uy1))
        if fits_x and fits_y:
            contained += 1
            assert x0 <= ux1 and ux2 <= x0 + size and y0 <= uy1 and uy2 <= y0 + size
        elif not fits_x and not fits_y:
            fallback += 1
            assert x0 == min(max(round((ux1 + ux2) / 2 - size / 2), 0), width - size)
            assert y0 == min(max(round((uy1 + uy2) / 2 - size / 2), 0), height - size)
    assert contained > 500 and fallback > 50
