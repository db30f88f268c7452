"""Bad input is caught at set-up time with a message naming the file, the record and the field;
``on_bad_record="skip"`` drops such records and reports how many and why."""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from gageo.data.cmaloc import CMALocDataset
from gageo.data.datamodule import GeoLocDataModule
from gageo.data.transforms import DataError
from gageo.data.validation import DataValidationError
from helpers.datasets import rle_of, write_cmaloc_folder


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
    # the training defaults (CrossViewDataset); the eval style's own rules: test_data_cmaloc.py
    ds = CMALocDataset(folder, split="val", image_size=56, style="official_train")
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


# ---------------------------------------------------------------------- image checks and their cache
def _val_images(folder: Path, split_file: str = "val_all.json", reference: str = "crop_sate") -> list[Path]:
    records = json.loads((folder / "json" / split_file).read_text())
    paths = []
    for r in records:
        paths += [folder / "urban" / r["city"] / "mono" / r["mono_filename"], folder / "urban" / r["city"] / reference / r["sat_filename"]]
    return list(dict.fromkeys(paths))


@pytest.fixture()
def fresh(folder) -> Path:
    """``folder`` without the image-check cache the pristine copy may carry."""
    shutil.rmtree(folder / ".gageo_cache", ignore_errors=True)
    return folder


def _no_image_opened(monkeypatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError(f"an image was opened: {args[:1]}")

    monkeypatch.setattr("gageo.data.validation.images.Image.open", refuse)


def test_header_check_catches_a_cut_file_decode_catches_inner_damage(fresh):
    jpg = write_cmaloc_folder(fresh.parent / "jpg", records_per_split={"val": 2}, image_format="jpg", seed=3)
    mono = _val_images(jpg)[0]
    data = mono.read_bytes()
    mono.write_bytes(data[: len(data) * 2 // 3])  # an interrupted copy: header intact, end marker gone
    with pytest.raises(DataValidationError, match=r"JPEG file looks truncated"):
        CMALocDataset(jpg, split="val", image_size=56, image_check="header")

    png = _val_images(fresh)[1]
    data = bytearray(png.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 200] = bytes(200)  # damage inside a complete file
    png.write_bytes(bytes(data))
    assert len(CMALocDataset(fresh, split="val", image_size=56, image_check="header")) == 4  # passes the header
    with pytest.raises(DataValidationError, match=r"cannot decode image .*" + png.name):
        CMALocDataset(fresh, split="val", image_size=56, image_check="decode")


@pytest.mark.parametrize("style", ["official_train", "official_test"])
def test_damaged_png_met_at_load_time_is_a_named_error(fresh, style):
    ds = CMALocDataset(fresh, split="val", image_size=56, image_check="header", style=style)
    png = _val_images(fresh)[1]
    data = png.read_bytes()
    png.write_bytes(data[: len(data) // 2] + data[-12:])  # cut, IEND re-appended: passes a header check
    with pytest.raises(DataError, match=r"cannot decode image .*" + png.name):
        ds[0]


@pytest.mark.parametrize("style", ["official_train", "official_test"])
def test_cut_jpeg_met_at_load_time_is_a_named_error(fresh, style):
    """OpenCV (eval style) decodes a JPEG cut short with a grey fill and a printed warning only; the reader
    must refuse it as PIL (crossview style) does."""
    jpg = write_cmaloc_folder(fresh.parent / f"jpg_{style}", records_per_split={"val": 2}, image_format="jpg", seed=4)
    ds = CMALocDataset(jpg, split="val", image_size=56, image_check="none", style=style)
    mono = _val_images(jpg)[0]
    data = mono.read_bytes()
    mono.write_bytes(data[: len(data) * 2 // 3])
    index = next(i for i, r in enumerate(ds.records) if Path(r.query_file).name == mono.name)
    with pytest.raises(DataError, match=r"cannot decode image .*" + mono.name):
        ds[index]


def test_cache_hit_on_a_second_construction_opens_no_image(fresh, monkeypatch):
    first = CMALocDataset(fresh, split="val", image_size=56, image_check="header")
    cache_file = fresh / ".gageo_cache" / "image_check.json"
    assert cache_file.is_file()
    n_images = len(_val_images(fresh))
    assert (first.image_cache.opened, first.image_cache.from_cache) == (n_images, 0)
    _no_image_opened(monkeypatch)
    second = CMALocDataset(fresh, split="val", image_size=56, image_check="header")
    assert (second.image_cache.opened, second.image_cache.from_cache) == (0, n_images)
    assert [r.query_size for r in second.records] == [r.query_size for r in first.records]
    assert [r.reference_size for r in second.records] == [r.reference_size for r in first.records]


def test_cache_entry_invalidated_by_size_or_mtime(fresh):
    CMALocDataset(fresh, split="val", image_size=56, image_check="header")
    images = _val_images(fresh)
    st = images[0].stat()
    os.utime(images[0], ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))  # touched, same bytes
    images[3].write_bytes(images[3].read_bytes() + b"\0")  # one byte longer, same mtime
    os.utime(images[3], ns=(images[3].stat().st_atime_ns, images[3].stat().st_mtime_ns))
    again = CMALocDataset(fresh, split="val", image_size=56, image_check="header")
    assert (again.image_cache.opened, again.image_cache.from_cache) == (2, len(images) - 2)


def test_decode_result_serves_header_but_not_the_reverse(fresh, monkeypatch):
    n_images = len(_val_images(fresh))
    CMALocDataset(fresh, split="val", image_size=56, image_check="header")
    decoded = CMALocDataset(fresh, split="val", image_size=56, image_check="decode")
    assert (decoded.image_cache.opened, decoded.image_cache.from_cache) == (n_images, 0)
    _no_image_opened(monkeypatch)
    for mode in ("decode", "header"):
        ds = CMALocDataset(fresh, split="val", image_size=56, image_check=mode)
        assert (ds.image_cache.opened, ds.image_cache.from_cache) == (0, n_images)


def test_failures_are_not_cached_and_still_named(fresh):
    CMALocDataset(fresh, split="val", image_size=56, image_check="header")
    rec = json.loads((fresh / "json" / "val_all.json").read_text())[2]
    (fresh / "urban" / rec["city"] / "mono" / rec["mono_filename"]).write_bytes(b"not an image")
    for _ in range(2):  # every time, not just the first
        with pytest.raises(DataValidationError, match=r"record 2: field 'mono_filename': cannot decode image"):
            CMALocDataset(fresh, split="val", image_size=56, image_check="header")


def test_cache_off_and_cache_in_a_chosen_folder(fresh, tmp_path):
    CMALocDataset(fresh, split="val", image_size=56, image_check_cache=False)
    assert not (fresh / ".gageo_cache").exists()
    chosen = tmp_path / "my_cache"
    CMALocDataset(fresh, split="val", image_size=56, image_check_cache=str(chosen))
    assert not (fresh / ".gageo_cache").exists()
    (written,) = chosen.glob("image_check-cmaloc-*.json")
    assert json.loads(written.read_text())["format"] == 1


def test_read_only_root_falls_back_to_the_user_cache_and_says_so(fresh, tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    (fresh / ".gageo_cache").write_text("a file where the cache folder would go")  # cannot be created
    with caplog.at_level(logging.WARNING, logger="gageo.data.validation"):
        CMALocDataset(fresh, split="val", image_size=56)
    (written,) = (tmp_path / "xdg" / "gageo" / "image_check").glob("image_check-cmaloc-*.json")
    assert "cannot write under the dataset root" in caplog.text and str(written) in caplog.text
    _no_image_opened(monkeypatch)
    assert CMALocDataset(fresh, split="val", image_size=56).image_cache.from_cache == len(_val_images(fresh))


def test_cache_write_is_atomic_and_merges(fresh, monkeypatch):
    from gageo.data import validation

    CMALocDataset(fresh, split="val", image_size=56, image_check="header")
    cache_file = fresh / ".gageo_cache" / "image_check.json"
    before = cache_file.read_bytes()

    def crash(payload, handle, **kwargs):
        handle.write(json.dumps(payload)[:50])  # a writer dying half-way
        raise OSError("disk full")

    monkeypatch.setattr(validation.store.json, "dump", crash)
    store = validation.ImageCheckStore(fresh)
    store.record("urban/x.png", 1, 2, "decode", (3, 4))
    assert store.save() is None or store.path != cache_file  # not written under the root
    assert cache_file.read_bytes() == before  # the old file is intact, never torn
    assert not list(cache_file.parent.glob("*.tmp"))  # and no temporary file is left behind
    monkeypatch.undo()

    one, two = validation.ImageCheckStore(fresh), validation.ImageCheckStore(fresh)  # two processes' views
    one.record("urban/a.png", 1, 2, "header", (5, 6))
    two.record("urban/b.png", 7, 8, "decode", (9, 10))
    one.save(), two.save()
    merged = validation.ImageCheckStore(fresh)
    assert merged.lookup("urban/a.png", 1, 2, "header") == (5, 6)
    assert merged.lookup("urban/b.png", 7, 8, "decode") == (9, 10)
    assert merged.lookup("urban/a.png", 1, 2, "decode") is None  # a header result does not serve decode


def test_threaded_check_matches_serial_and_reports_progress(fresh, monkeypatch, caplog):
    from gageo.data import validation

    rec = json.loads((fresh / "json" / "val_all.json").read_text())[1]
    (fresh / "urban" / rec["city"] / "crop_sate" / rec["sat_filename"]).unlink()
    paths = _val_images(fresh)
    monkeypatch.setattr(validation.images, "_BATCH", 1)
    monkeypatch.setattr(validation.images, "PROGRESS_EVERY_S", 0.0)
    results = []
    for threads in (1, 3):
        cache = validation.ImageInfoCache("header", threads=threads)
        with caplog.at_level(logging.INFO, logger="gageo.data.validation"):
            cache.check_all(paths, desc="val images")
        results.append([cache.size(p) for p in paths])
        assert (cache.opened, cache.bad) == (len(paths) - 1, 1)
    assert results[0] == results[1]
    assert "val images: checking 8 images (header check" in caplog.text
    assert re.search(r"val images: \d / 8 images \(\d+%\), \d+ images/s, about \d+ s left", caplog.text)
    assert "val images: 8 images in" in caplog.text and "0 from the cache, 7 opened (header check), 1 bad" in caplog.text


def test_other_ranks_log_no_progress(fresh, monkeypatch, caplog):
    monkeypatch.setenv("RANK", "1")
    with caplog.at_level(logging.INFO, logger="gageo.data.validation"):
        CMALocDataset(fresh, split="val", image_size=56)
    assert "images" not in caplog.text


def test_prepare_data_fills_the_cache_that_every_rank_setup_reads(fresh, monkeypatch):
    from types import SimpleNamespace

    from lightning.pytorch.trainer.states import TrainerFn

    dm = GeoLocDataModule(fresh, image_size=56, batch_size=2, image_check="header")
    dm.trainer = SimpleNamespace(state=SimpleNamespace(fn=TrainerFn.FITTING))
    assert dm._image_check_splits(dm._trainer_stage()) == [("train", "header"), ("val", "header")]
    # a test run also header-checks the training split, for the mean-box baseline (baseline_dataset())
    decode = GeoLocDataModule(fresh, image_size=56, batch_size=2, image_check="decode")
    assert decode._image_check_splits("test") == [("test", "decode"), ("unseen_test", "decode"), ("train", "header")]
    dm.prepare_data()  # local rank 0, before setup on every rank
    keys = set(json.loads((fresh / ".gageo_cache" / "image_check.json").read_text())["folders"])
    assert any(k.endswith("/sate") for k in keys) and any(k.endswith("/crop_sate") for k in keys)

    _no_image_opened(monkeypatch)  # another rank: reads the cache, opens nothing
    other = GeoLocDataModule(fresh, image_size=56, batch_size=2, image_check="header")
    other.setup("fit")
    assert other.train_dataset.image_cache.opened == 0 and other.train_dataset.image_cache.from_cache > 0
    monkeypatch.undo()
    from gageo.data.validation import ImageCheckStore

    entries = ImageCheckStore(fresh).entries
    fit_images = set(_val_images(fresh)) | set(_val_images(fresh, "train_all.json", "sate"))
    assert {fresh / k for k in entries} == fit_images  # a fit run checks no test image


def test_prepare_data_without_trainer_checks_every_split_and_none_mode_nothing(fresh, monkeypatch):
    GeoLocDataModule(fresh, image_size=56, image_check="decode").prepare_data()
    _no_image_opened(monkeypatch)
    dm = GeoLocDataModule(fresh, image_size=56, batch_size=2, image_check="decode", test_splits={"seen": "test"})
    dm.setup("fit"), dm.setup("test")  # (unseen_test.json is absent here: prepare_data skipped it)
    shutil.rmtree(fresh / ".gageo_cache")
    GeoLocDataModule(fresh, image_size=56, image_check="none").prepare_data()
    GeoLocDataModule(fresh, image_size=56, image_check_cache=False).prepare_data()
    assert not (fresh / ".gageo_cache").exists()


def test_malformed_rle_counts_are_caught_without_decoding(folder):
    bad = {"size": [112, 112], "counts": "05"}  # pycocotools decodes this to an undefined mask, silently
    _edit(folder, "val_all.json", 0, mono_segmentation=bad)
    _expect(folder, 0, "mono_segmentation", "malformed RLE counts: run lengths sum to 5, not H x W = 12544")


def test_rle_run_lengths_match_the_masks():
    from gageo.data.validation.records import _string_runs, rle_problem

    rng = np.random.default_rng(0)
    for t in range(60):
        height, width = (int(v) for v in rng.integers(1, 90, size=2))
        mask = (rng.random((height, width)) < (0.0, 1.0, 0.02, 0.5)[t % 4]).astype(np.uint8)
        flat = mask.flatten(order="F")
        edges = np.flatnonzero(np.diff(flat.astype(np.int8))) + 1
        runs = np.diff(np.concatenate(([0], edges, [flat.size]))).tolist()
        runs = [0, *runs] if flat[0] else runs
        counts = rle_of(mask)["counts"]
        assert _string_runs(counts).tolist() == runs
        assert rle_problem(counts, height, width) is None and rle_problem(runs, height, width) is None
        assert rle_problem(counts, height + 1, width) is not None
    assert "alphabet" in rle_problem("zz", 2, 2) and "negative" in rle_problem([5, -1, 0], 2, 2)
