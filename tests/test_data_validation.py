"""Bad input is caught at set-up time with a message naming the file, the record and the field;
``on_bad_record="skip"`` drops such records and reports how many and why."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from gageo.data.cmaloc import CMALocDataset
from gageo.data.datamodule import GeoLocDataModule
from gageo.data.fixtures import rle_of, write_cmaloc_folder
from gageo.data.transforms import DataError
from gageo.data.validation import DataValidationError


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    return write_cmaloc_folder(
        tmp_path_factory.mktemp("pristine"), records_per_split={"train": 4, "val": 4, "test": 4}, seed=7
    )


@pytest.fixture()
def folder(pristine, tmp_path) -> Path:
    target = tmp_path / "cmaloc"
    shutil.copytree(pristine, target)
    return target


def _edit(folder: Path, split_file: str, index: int, **changes) -> dict:
    path = folder / "json" / split_file
    records = json.loads(path.read_text())
    for key, value in changes.items():
        if value is _DELETE:
            del records[index][key]
        else:
            records[index][key] = value
    path.write_text(json.dumps(records))  # allow_nan: NaN / Infinity literals, as a careless writer would
    return records[index]


_DELETE = object()


def _expect(folder: Path, index: int, field: str, words: str, split: str = "val") -> DataValidationError:
    with pytest.raises(DataValidationError) as info:
        CMALocDataset(folder, split=split, image_size=56)
    message = str(info.value)
    json_file = str(folder / "json" / ("val_all.json" if split == "val" else "train_all.json"))
    assert f"{json_file}: record {index}: field '{field}'" in message, message
    assert words in message, message
    assert "on_bad_record='skip'" in message
    return info.value


def test_pristine_folder_is_valid(pristine):
    assert len(CMALocDataset(pristine, split="val", image_size=56)) == 4


def test_missing_query_image(folder):
    rec = json.loads((folder / "json" / "val_all.json").read_text())[1]
    (folder / "urban" / rec["city"] / "mono" / rec["mono_filename"]).unlink()
    _expect(folder, 1, "mono_filename", "image file not found")


def test_undecodable_image_garbage_bytes(folder):
    rec = json.loads((folder / "json" / "val_all.json").read_text())[2]
    (folder / "urban" / rec["city"] / "crop_sate" / rec["sat_filename"]).write_bytes(b"not an image at all")
    _expect(folder, 2, "sat_filename", "cannot decode image")


def test_undecodable_image_truncated_pixels(folder):
    rec = json.loads((folder / "json" / "val_all.json").read_text())[0]
    path = folder / "urban" / rec["city"] / "mono" / rec["mono_filename"]
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # header intact, pixel data cut
    _expect(folder, 0, "mono_filename", "cannot decode image")


def test_rle_size_disagrees_with_image(folder):
    _edit(folder, "val_all.json", 3, sate_segmentation=rle_of(np.ones((50, 70), dtype=np.uint8)))
    _expect(folder, 3, "sate_segmentation", "RLE size [H, W] = [50, 70] disagrees with its image")


def test_raw_satellite_rle_checked_against_sate_for_training(folder):
    _edit(folder, "train_all.json", 1, sate_segmentation=rle_of(np.ones((112, 112), dtype=np.uint8)))
    _expect(folder, 1, "sate_segmentation", "disagrees with its image", split="train")


def test_box_with_non_positive_size(folder):
    _edit(folder, "val_all.json", 0, mono_bbox=[10.0, 10.0, 0.0, 5.0])
    _expect(folder, 0, "mono_bbox", "non-positive width or height")


def test_box_outside_image_beyond_tolerance(folder):
    _edit(folder, "val_all.json", 2, sate_bbox=[-40.0, 10.0, 60.0, 20.0])
    _expect(folder, 2, "sate_bbox", "extends outside")


def test_box_slightly_outside_is_tolerated_and_clipped(folder):
    _edit(folder, "val_all.json", 2, sate_bbox=[-4.0, 10.0, 30.0, 20.0])
    sample = CMALocDataset(folder, split="val", image_size=112)[2]
    cx, _, w, _ = sample["target_box"].tolist()
    assert cx - w / 2 == pytest.approx(0.0, abs=1e-7)
    assert w * 112 == pytest.approx(26.0, abs=1e-4)


@pytest.mark.parametrize("field, value", [("mono_point", [float("nan"), 3.0]), ("relative_yaw", float("inf"))])
def test_non_finite_number(folder, field, value):
    _edit(folder, "val_all.json", 1, **{field: value})
    _expect(folder, 1, field, "not finite" if field == "relative_yaw" else "non-finite")


def test_point_outside_image(folder):
    _edit(folder, "val_all.json", 3, mono_point=[5.0, 10_000.0])
    _expect(folder, 3, "mono_point", "outside the")


def test_missing_field_and_wrong_type(folder):
    _edit(folder, "val_all.json", 0, sate_bbox=_DELETE)
    _edit(folder, "val_all.json", 1, mono_bbox=[1.0, 2.0, 3.0])
    error = _expect(folder, 0, "sate_bbox", "required field is missing")
    assert "record 1: field 'mono_bbox': expected a list of 4 numbers" in str(error)


def test_unreadable_json_names_the_file(folder):
    (folder / "json" / "val_all.json").write_text("[{ not json")
    with pytest.raises(DataError, match="val_all.json is not valid JSON"):
        CMALocDataset(folder, split="val", image_size=56)


def test_skip_drops_bad_records_and_reports_why(folder, caplog):
    _edit(folder, "val_all.json", 0, mono_bbox=[10.0, 10.0, -1.0, 5.0])
    _edit(folder, "val_all.json", 2, mono_point=[5.0, 10_000.0])
    with caplog.at_level(logging.WARNING, logger="gageo.data.validation"):
        ds = CMALocDataset(folder, split="val", image_size=56, on_bad_record="skip")
    assert len(ds) == 2
    assert sorted(s["meta"]["index"] for s in (ds[0], ds[1])) == [1, 3]
    assert {p.index for p in ds.skipped} == {0, 2}
    message = caplog.text
    assert "skipping 2 of 4 records" in message
    assert "non-positive box: 1" in message and "point outside image: 1" in message


def test_datamodule_fails_at_setup_in_main_process(folder):
    _edit(folder, "train_all.json", 2, mono_point=[float("nan"), 1.0])
    dm = GeoLocDataModule(folder, image_size=56, batch_size=2, num_workers=0)
    with pytest.raises(DataValidationError, match=r"train_all.json: record 2: field 'mono_point'"):
        dm.setup("fit")


def test_image_changed_after_validation_gives_named_error(folder):
    ds = CMALocDataset(folder, split="val", image_size=56)
    rec = ds.records[1]
    (folder / "urban" / rec.query_file).write_bytes(b"garbage")
    with pytest.raises(DataError, match=r"cannot decode image .*" + Path(rec.query_file).name):
        ds[1]


def test_rotation_defaults_and_legacy_yaw(folder):
    from gageo.data.transforms import rotation_from_degrees

    _edit(folder, "val_all.json", 0, relative_yaw=_DELETE)
    _edit(folder, "val_all.json", 1, relative_yaw=_DELETE, rotation=-35.0, relative_pitch=_DELETE)
    ds = CMALocDataset(folder, split="val", image_size=56)
    first, second = ds[0], ds[1]
    assert not first["has_rotation"] and second["has_rotation"]
    pitch = {"d2s": 45.0, "g2s": 90.0}
    records = json.loads((folder / "json" / "val_all.json").read_text())
    expected = rotation_from_degrees(0.0, records[0].get("relative_pitch", pitch[first["setup"]]), 0.0)
    torch.testing.assert_close(first["rotation"], expected, rtol=0, atol=0)
    torch.testing.assert_close(second["rotation"], rotation_from_degrees(-35.0, pitch[second["setup"]], 0.0), rtol=0, atol=0)


def test_command_line_check(folder, capsys):
    from gageo.data.__main__ import main

    assert main([str(folder), "--image-size", "56"]) == 0
    assert "val: " in capsys.readouterr().out
    _edit(folder, "val_all.json", 2, mono_bbox=[1.0, 1.0, 0.0, 1.0])
    assert main([str(folder), "--splits", "val", "--image-size", "56"]) == 1
    out = capsys.readouterr().out
    assert "4 records, 3 valid" in out and "record 2: field 'mono_bbox'" in out
