"""CMA-Loc reader against the official dataset classes (``reference/vectors/dataset_val.*``) and the
training-crop rule (window contains target and camera) as a property over many seeds."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from gageo.data.cmaloc import CMALocDataset, CMALocRecord
from gageo.data.prompts import box_prompt_from_cxcywh, box_prompt_from_xywh
from gageo.data.transforms import xyxy_to_cxcywh_normalised
from helpers.datasets import write_cmaloc_folder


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
    size = kwargs["mono_size"] if style == "official_train" else info["EvalDataset_kwargs"]["img_size"]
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
    ds = _dataset(vectors_dir, info, "official_train")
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
    ds = _dataset(vectors_dir, info, "official_test")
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
    crossview, evaluation = _dataset(vectors_dir, info, "official_train"), _dataset(vectors_dir, info, "official_test")
    for i, expected in enumerate(info["EvalDataset_samples"]):
        a, b = crossview[i], evaluation[i]
        if not expected["has_pose"]:  # crossview: unclipped default centre; eval: zeros
            assert (a["camera_position"] > 1).all() and (b["camera_position"] == 0).all()
        resized = "same_as" not in expected["front_view"]
        assert torch.equal(a["query_image"], b["query_image"]) != resized


@pytest.mark.parametrize("subset", ["all", "d2s", "g2s", "drone_to_satellite", "ground_to_satellite"])
def test_view_subset_counts(vectors_dir, official, subset):
    info, _ = official
    ds = _dataset(vectors_dir, info, "official_test", view_subset=subset)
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


@pytest.mark.parametrize("style", ["official_test", "official_train"])
def test_training_crop_contains_target_and_camera(cmaloc_folder, style):
    ds = CMALocDataset(cmaloc_folder, split="train", image_size=56, crop_size=112, raw_satellite_size=280, style=style)
    assert ds.crop == "random" and ds.reference_folder == "sate"
    size = ds.image_size
    generator = torch.Generator().manual_seed(0)
    for index, rec in enumerate(ds.records):
        width, height = ds.reference_size(rec)
        box, camera = _raw_geometry(ds, rec)
        if style == "official_train" and camera is None:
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
    # the eval style's rule (clipped union, rounded); crossview: test_crossview_crop_fallback_follows_official_arithmetic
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
    the (image-clipped) box and the camera, the drawn window does; otherwise it is the clamped union centre
    (the eval style's rule; the crossview style follows the official arithmetic, tested below)."""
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


# --------------------------------------------------------------------------- official-loader details (issue 14)
def _record(template: CMALocRecord, **fields) -> CMALocRecord:
    return CMALocRecord(**{**template.__dict__, **fields})


@pytest.fixture(scope="module")
def val_folder(tmp_path_factory):
    # every 5th record (by running counter) has no camera_position and no relative_pitch
    return write_cmaloc_folder(tmp_path_factory.mktemp("cmaloc_val"), records_per_split={"val": 10, "train": 10}, seed=5)


def _edited_folder(tmp_path, source, split_file: str, edits: dict[int, dict]):
    """A copy of ``source`` whose ``json/<split_file>`` records get ``edits`` (None value = delete the key)."""
    import shutil

    target = tmp_path / "edited"
    shutil.copytree(source, target)
    path = target / "json" / split_file
    records = json.loads(path.read_text())
    for index, change in edits.items():
        for key, value in change.items():
            if value is None:
                records[index].pop(key, None)
            else:
                records[index][key] = value
    path.write_text(json.dumps(records))
    return target, records


def test_crossview_style_supervises_the_default_camera(vectors_dir, official):
    """Official CrossViewDataset: no notion of "no pose"; a missing camera is the (unclipped) default centre."""
    info, t = official
    ds = _dataset(vectors_dir, info, "official_train")
    assert ds.missing_camera == "default_centre"
    for i in range(len(info["EvalDataset_samples"])):
        s = ds[i]
        assert bool(s["has_pose"])  # every record supervised, the defaulted ones included
        np.testing.assert_array_equal(s["camera_position"].numpy(), t[f"crossview.{i}.camera_position"])
    assert not all(e["has_pose"] for e in info["EvalDataset_samples"])  # the data really has a missing camera


@pytest.mark.parametrize("style", ["official_train", "official_test"])
@pytest.mark.parametrize("mode", [None, "default_centre", "unsupervised"])
def test_missing_camera_modes(val_folder, style, mode):
    ds = CMALocDataset(val_folder, split="val", image_size=56, style=style, raw_satellite_size=280, missing_camera=mode)
    resolved = mode or {"official_train": "default_centre", "official_test": "unsupervised"}[style]
    assert ds.missing_camera == resolved
    missing = [i for i, r in enumerate(ds.records) if r.camera_position is None]
    assert missing and len(missing) < len(ds)
    for i in missing:
        s = ds[i]
        width, height = ds.reference_size(ds.records[i])
        if resolved == "default_centre":
            assert bool(s["has_pose"])
            # raw centre 140 px, scaled like a real camera by float32 S / W_crop, then / S in float32
            expected = np.float32(140.0) * np.array([56 / width, 56 / height], dtype=np.float32) / np.float32(56)
            if style == "official_test":
                expected = np.clip(expected, 0, 1)
            np.testing.assert_array_equal(s["camera_position"].numpy(), expected.astype(np.float32))
            if style == "official_train":
                assert (s["camera_position"] > 1).all()  # 140 px of a 112-px crop: official, not clipped
        else:
            assert not bool(s["has_pose"]) and (s["camera_position"] == 0).all()
    for i in set(range(len(ds))) - set(missing):
        assert bool(ds[i]["has_pose"])
    with pytest.raises(ValueError, match="missing_camera"):
        CMALocDataset(val_folder, split="val", image_size=56, missing_camera="centre")


@pytest.mark.parametrize("mode", ["default_centre", "unsupervised"])
def test_training_window_holds_the_default_camera_only_when_it_is_supervised(val_folder, mode):
    ds = CMALocDataset(val_folder, split="train", image_size=56, crop_size=112, raw_satellite_size=280,
                       style="official_train", missing_camera=mode)
    rec = next(r for r in ds.records if r.camera_position is None)
    generator = torch.Generator().manual_seed(0)
    windows = {ds.crop_window(rec, generator) for _ in range(200)}
    holds_centre = {0 <= 140 - x0 <= 112 and 0 <= 140 - y0 <= 112 for x0, y0 in windows}
    if mode == "default_centre":  # official: the window must hold the (default) camera
        assert holds_centre == {True}
        box, position, offset = ds._reference_geometry(rec, generator)
        expected = (np.float32(140.0) - np.array(offset, dtype=np.float32)) * np.float32(0.5) / np.float32(56)
        np.testing.assert_array_equal(position, expected)
    else:
        assert False in holds_centre and ds._reference_geometry(rec, generator)[1].tolist() == [0.0, 0.0]


def test_legacy_rotation_per_style(val_folder, tmp_path):
    """eval (build_gt_rotation_matrix): relative_yaw first; else legacy ``rotation`` -> Rz(float32 radians),
    pitch = roll = 0 (relative_pitch ignored); else the identity. crossview: the legacy yaw with the
    training defaults / relative_pitch."""
    root, records = _edited_folder(tmp_path, val_folder, "val_all.json", {
        0: {"relative_yaw": None, "rotation": -35.0, "relative_pitch": 20.0},
        1: {"relative_yaw": None, "rotation": 123.4, "relative_pitch": None, "relative_roll": None},
        2: {"relative_yaw": None},
        3: {"rotation": 77.0},  # relative_yaw wins
        4: {"relative_yaw": None, "rotation": None},  # null = absent, not an invalid record
    })
    evaluation = CMALocDataset(root, split="val", image_size=56, style="official_test")
    crossview = CMALocDataset(root, split="val", image_size=56, style="official_train")

    def rz(yaw: float) -> np.ndarray:
        c, s = np.cos(yaw), np.sin(yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)

    def zyx(yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> np.ndarray:
        (cz, sz), (cy, sy), (cx, sx) = ((np.cos(a), np.sin(a)) for a in np.deg2rad([yaw_deg, pitch_deg, roll_deg]))
        rz_, ry = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]), np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        return (rz_ @ ry @ np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])).astype(np.float32)

    default_pitch = {"d2s": 45.0, "g2s": 90.0}
    for i in (0, 1):
        e, c = evaluation[i], crossview[i]
        yaw32 = float(np.float32(np.deg2rad(records[i]["rotation"])))  # the official float32 rounding
        np.testing.assert_array_equal(e["rotation"].numpy(), rz(yaw32))
        pitch = records[i].get("relative_pitch", default_pitch[c["setup"]])
        np.testing.assert_allclose(c["rotation"].numpy(), zyx(records[i]["rotation"], pitch), rtol=0, atol=1e-7)
        assert bool(e["has_rotation"]) and bool(c["has_rotation"])
    for i in (2, 4):  # no yaw at all
        e, c = evaluation[i], crossview[i]
        np.testing.assert_array_equal(e["rotation"].numpy(), np.eye(3, dtype=np.float32))
        assert not bool(e["has_rotation"]) and not bool(c["has_rotation"])
        pitch = records[i].get("relative_pitch", default_pitch[c["setup"]])
        np.testing.assert_allclose(c["rotation"].numpy(), zyx(0.0, pitch), rtol=0, atol=1e-7)
    for ds in (evaluation, crossview):  # relative_yaw takes precedence over the legacy field
        s = ds[3]
        pitch = records[3].get("relative_pitch", default_pitch[s["setup"]])
        np.testing.assert_allclose(s["rotation"].numpy(), zyx(records[3]["relative_yaw"], pitch), rtol=0, atol=1e-7)


def test_eval_style_default_pitch_tests_drone_case_blind(val_folder):
    """build_gt_rotation_matrix lower-cases the file name; CrossViewDataset's pitch default does not."""
    records = json.loads((val_folder / "json" / "val_all.json").read_text())
    index = next(i for i, r in enumerate(records) if "relative_pitch" not in r and "drone" not in r["mono_filename"])
    raw = dict(records[index], mono_filename="Drone_" + records[index]["mono_filename"])
    for style, pitch in (("official_test", 45.0), ("official_train", 90.0)):
        ds = CMALocDataset(val_folder, split="val", image_size=56, style=style, image_check="none")
        assert ds._parse(index, records[index])[0].pitch_deg == 90.0
        entry, problems = ds._parse(index, raw)
        assert not problems and entry.pitch_deg == pitch and entry.setup == "g2s"


def test_crossview_crop_fallback_follows_official_arithmetic(cmaloc_folder):
    """CrossViewDataset._crop_satellite: float32 union of the *unclipped* box and camera; a fallback axis
    takes int() (towards zero) of (lo + hi) / 2 - crop / 2, clamped to [0, W - crop]."""
    ds = CMALocDataset(cmaloc_folder, split="train", image_size=60, crop_size=60, raw_satellite_size=280,
                       style="official_train")
    template = ds.records[0]
    generator = torch.Generator().manual_seed(0)

    def window(box, camera):
        return ds.crop_window(_record(template, sate_bbox=np.array(box), camera_position=np.array(camera),
                                      reference_size=(280, 280)), generator)

    # x: union [41, 170.8] -> 105.9 - 30 = 75.9 -> int 75 (round would give 76);
    # y: union [-40.6, 120] (box starts above the image, not clipped) -> 39.7 - 30 = 9.7 -> 9
    #    (clipped to [0, 120] it would be 30)
    assert window([150.8, -40.6, 20.0, 50.0], [41.0, 120.0]) == (75, 9)
    # a union that fits once clipped still falls back when the box pokes out of the image:
    # x: [-3.5, 30] -> floor(-3.5) < 0 -> fallback (-3.5 + 30) / 2 - 30 = -16.75 -> int -16 -> clamp 0
    # y: box [250.25, 285.25] past the bottom edge -> ceil(285.25) - 60 = 226 > 220 -> fallback
    #    (250 + 285.25) / 2 - 30 = 237.625 -> 237 -> clamp 220
    assert window([-3.5, 250.25, 20.0, 35.0], [30.0, 250.0]) == (0, 220)
    # float32 box: 10 + 50.000001 is 60.0 in float32 (61 after ceil in float64), so offset 0 is allowed
    assert 0 in {window([10.0, 10.0, 50.000001, 10.0], [30.0, 15.0])[0] for _ in range(200)}
    # the eval style keeps the clipped, rounded rule
    ds.style = "official_test"
    assert window([150.8, -40.6, 20.0, 50.0], [41.0, 120.0]) == (76, 30)


def test_crossview_fallback_window_missing_the_box_gives_the_official_1px_box(cmaloc_folder):
    ds = CMALocDataset(cmaloc_folder, split="train", image_size=60, crop_size=60, raw_satellite_size=280,
                       style="official_train")
    # box [0.25, 10.25] and camera 270 on x: the fallback window [105, 165] holds neither;
    # the shifted box [-104.75, -94.75] clips to nothing -> centre clamp(-99.75, 0, 59) = 0 -> [0, 0.5]
    rec = _record(ds.records[0], sate_bbox=np.array([0.25, 100.0, 10.0, 20.0]),
                  camera_position=np.array([270.0, 110.0]), reference_size=(280, 280))
    box, position, offset = ds._reference_geometry(rec, torch.Generator().manual_seed(0))
    assert offset[0] == 105  # int((0.25 + 270) / 2 - 30) = int(105.125)
    np.testing.assert_array_equal(box[[0, 2]], np.array([0.25 / 60, 0.5 / 60], dtype=np.float32))
    assert position[0] == np.float32(165.0) / np.float32(60)  # not clipped


def _official_order_cxcywh(boxes32: np.ndarray, size: int) -> np.ndarray:
    """Independent vectorised transcription of CrossViewDataset's clip + normalisation order."""
    x, y, w, h = (boxes32[:, k] for k in range(4))
    out = []
    for start, extent in ((x, w), (y, h)):
        lo = np.clip(start, np.float32(0), np.float32(size)).astype(np.float64)
        hi = np.clip(start + extent, np.float32(0), np.float32(size)).astype(np.float64)  # float32 sum
        empty = hi <= lo
        centre = np.clip(start + np.float32(0.5) * extent, np.float32(0), np.float32(size - 1)).astype(np.float64)
        lo = np.where(empty, np.maximum(0.0, centre - 0.5), lo)
        hi = np.where(empty, np.minimum(float(size), centre + 0.5), hi)
        out.append((lo.astype(np.float32), (hi - lo).astype(np.float32)))  # float64 width, stored float32
    (x1, bw), (y1, bh) = out
    s = np.float32(size)
    return np.stack([(x1 + bw / np.float32(2)) / s, (y1 + bh / np.float32(2)) / s, bw / s, bh / s], axis=1)


def test_target_box_and_camera_follow_official_operation_order(cmaloc_folder):
    """Bit-for-bit over many random boxes (non-integer, partly or wholly outside): pre-cropped references
    scale by float32 factors; training windows shift / scale the box in float64 and the camera in float32;
    then the official clip + normalisation. Orders that look equivalent (float64 scaling, (x1 + x2) / 2)
    do differ somewhere, so this pins the order."""
    rng = np.random.default_rng(14)
    n = 3000
    template = CMALocDataset(cmaloc_folder, split="train", image_size=56, crop_size=112).records[0]
    for crop in ("none", "random"):
        size = 112 if crop == "random" else 56
        ds = CMALocDataset(cmaloc_folder, split="train", image_size=size, style="official_train", crop_size=112,
                           raw_satellite_size=280)
        ds.crop = crop
        widths, heights = rng.integers(40, 300, n), rng.integers(40, 300, n)
        boxes = np.stack([rng.uniform(-30, widths + 10), rng.uniform(-30, heights + 10),
                          rng.uniform(0.01, 0.6 * widths), rng.uniform(0.01, 0.6 * heights)], axis=1)
        cameras = np.stack([rng.uniform(-20, widths + 20), rng.uniform(-20, heights + 20)], axis=1)
        offsets = np.stack([rng.integers(0, 120, n), rng.integers(0, 120, n)], axis=1)
        got_box, got_pos = np.empty((n, 4), np.float32), np.empty((n, 2), np.float32)
        for k in range(n):
            rec = _record(template, sate_bbox=boxes[k], camera_position=cameras[k],
                          reference_size=(int(widths[k]), int(heights[k])))
            ds.crop_window = lambda rec, generator, o=offsets[k]: (int(o[0]), int(o[1]))
            got_box[k], got_pos[k], _ = ds._reference_geometry(rec, None)
        boxes32, cameras32 = boxes.astype(np.float32), cameras.astype(np.float32)
        if crop == "none":
            factors = np.stack([size / widths, size / heights], axis=1).astype(np.float32)
            scaled = boxes32 * np.concatenate([factors, factors], axis=1)
            camera_px = cameras32 * factors
            alternative = (boxes32 * np.concatenate([size / widths, size / heights] * 2).reshape(4, n).T).astype(np.float32)
        else:
            scale = size / 112
            shifted = boxes32.astype(np.float64) - np.concatenate([offsets, np.zeros((n, 2))], axis=1)
            scaled = (shifted * scale).astype(np.float32)
            camera_px = (cameras32 - offsets.astype(np.float32)) * np.float32(scale)
            alternative = None
        expected = _official_order_cxcywh(scaled, size)
        assert np.array_equal(got_box, expected)
        assert np.array_equal(got_pos, camera_px / np.float32(size))
        # sensitivity: the midpoint order and (pre-cropped) float64 scaling give other float32 values
        x1 = np.clip(scaled[:, 0], 0, size).astype(np.float64)
        x2 = np.clip(scaled[:, 0] + scaled[:, 2], 0, size).astype(np.float64)
        midpoint = ((x1 + x2) / 2 / size).astype(np.float32)
        keep = x2 > x1
        assert not np.array_equal(midpoint[keep], expected[keep, 0])
        if alternative is not None:
            assert not np.array_equal(_official_order_cxcywh(alternative, size), expected)
