"""Reliability of the data layer (issue 20): the bad-record switch is a declared config key, skipped
records and unknown fields are reported as data (``GeoLocDataModule.data_report``), empty or fully
skipped splits fail at set-up naming the file (``require_validation`` documents the one way to train
without validation), and unknown record fields are counted, warned about with the nearest known name,
or fatal (``unknown_fields=error``)."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest

from gageo.data.cmaloc import CMALOC_FIELDS, CMALocDataset
from gageo.data.datamodule import GeoLocDataModule
from gageo.data.transforms import DataError
from gageo.data.validation import DataValidationError
from helpers.datasets import write_cmaloc_folder, write_triplets

CONF_DATA = Path(__file__).resolve().parents[1] / "conf" / "data"
DATA_CONFIGS = sorted(p.stem for p in CONF_DATA.glob("*.yaml"))


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    return write_cmaloc_folder(
        tmp_path_factory.mktemp("pristine"), records_per_split={"train": 4, "val": 4, "test": 4, "unseen_test": 2},
        seed=5,
    )


@pytest.fixture()
def folder(pristine, tmp_path) -> Path:
    target = tmp_path / "cmaloc"
    shutil.copytree(pristine, target)
    return target


def _records(folder: Path, name: str) -> list:
    return json.loads((folder / "json" / name).read_text())


def _write(folder: Path, name: str, records: list) -> None:
    (folder / "json" / name).write_text(json.dumps(records))


def _dm(folder: Path, **kwargs) -> GeoLocDataModule:
    return GeoLocDataModule(folder, image_size=56, batch_size=2, eval_batch_size=2, **kwargs)


# ---------------------------------------------------------------------- 1. the switch is a declared key
@pytest.mark.parametrize("name", DATA_CONFIGS)
def test_data_configs_declare_the_reliability_keys_with_their_values(name):
    text = (CONF_DATA / f"{name}.yaml").read_text()
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(CONF_DATA / f"{name}.yaml")
    assert (cfg.on_bad_record, cfg.unknown_fields, cfg.require_validation) == ("raise", "warn", True)
    lines = text.splitlines()
    for key, words in (("on_bad_record", ("raise", "skip", "drop")), ("unknown_fields", ("warn", "error")),
                       ("require_validation", ("true", "false", "last weights"))):
        at = next(i for i, line in enumerate(lines) if line.startswith(f"{key}:"))
        comment = " ".join(line for line in lines[max(0, at - 4):at] if line.startswith("#"))
        assert all(w in comment for w in words), (key, comment)


@pytest.mark.parametrize("name", DATA_CONFIGS)
def test_on_bad_record_skip_overrides_without_plus(name, tmp_path):
    from gageo.config import compose_config

    cfg = compose_config("train", [f"data={name}", "data.on_bad_record=skip", "data.unknown_fields=error",
                                   "data.require_validation=false"], output_dir=tmp_path)
    assert (cfg.data.on_bad_record, cfg.data.unknown_fields, cfg.data.require_validation) == ("skip", "error", False)
    from gageo.engine.validation import validate_config

    validate_config(cfg)  # every data key is an argument of GeoLocDataModule


def test_bad_record_error_names_the_command_line_switch(folder):
    records = _records(folder, "val_all.json")
    records[1]["mono_bbox"] = [1.0, 1.0, -3.0, 2.0]
    _write(folder, "val_all.json", records)
    with pytest.raises(DataValidationError) as info:
        CMALocDataset(folder, split="val", image_size=56)
    message = str(info.value)
    assert "data.on_bad_record=skip" in message and "val_all.json: record 1: field 'mono_bbox'" in message


def test_datamodule_rejects_unknown_option_values(folder):
    with pytest.raises(ValueError, match="data.on_bad_record must be one of"):
        _dm(folder, on_bad_record="drop")
    with pytest.raises(ValueError, match="data.unknown_fields must be one of"):
        _dm(folder, unknown_fields="ignore")


# ---------------------------------------------------------------------- 2. data_report
def test_data_report_counts_skips_per_file_and_reason_and_unknown_fields(folder):
    val = _records(folder, "val_all.json")
    val[0]["mono_bbox"] = [10.0, 10.0, -1.0, 5.0]  # non-positive box
    val[2]["mono_point"] = [5.0, 10_000.0]  # point outside image
    val[2]["sate_bbox"] = [1.0, 1.0, 0.0, 1.0]  # and a second problem of the same record
    _write(folder, "val_all.json", val)
    train = _records(folder, "train_all.json")
    train[1]["relative_yaw"] = float("nan")
    _write(folder, "train_all.json", train)
    test = _records(folder, "test_all.json")
    test[3]["relative_r,,oll"] = test[3].pop("relative_yaw")
    test[1]["relative_r,,oll"] = 3.0
    test[0]["my_note"] = "x"
    _write(folder, "test_all.json", test)

    dm = _dm(folder, on_bad_record="skip")
    assert dm.data_report() == {"skipped": {}, "skipped_records": {}, "unknown_fields": {}}
    dm.setup("fit")
    dm.setup("test")
    report = json.loads(json.dumps(dm.data_report()))  # JSON-serialisable, unchanged by a round trip
    assert report == dm.data_report()
    j = folder / "json"
    assert report["skipped"] == {
        str(j / "val_all.json"): {"non-positive box": 2, "point outside image": 1},
        str(j / "train_all.json"): {"non-finite": 1},
    }
    assert report["skipped_records"] == {
        str(j / "val_all.json"): {"skipped": 2, "total": 4},
        str(j / "train_all.json"): {"skipped": 1, "total": 4},
    }
    assert report["unknown_fields"] == {
        str(j / "test_all.json"): {
            "relative_r,,oll": {"count": 2, "nearest": "relative_roll"},
            "my_note": {"count": 1, "nearest": None},
        }
    }


# ---------------------------------------------------------------------- 3. empty / fully skipped splits
def test_empty_validation_split_is_an_error_naming_the_file(folder):
    _write(folder, "val_all.json", [])
    with pytest.raises(DataError) as info:
        _dm(folder).setup("fit")
    message = str(info.value)
    assert str(folder / "json" / "val_all.json") in message and "has no records" in message
    assert "data.require_validation=false" in message


def test_fully_skipped_validation_split_is_an_error_naming_the_file(folder):
    val = _records(folder, "val_all.json")
    for record in val:
        record["mono_point"] = [float("inf"), 0.0]
    _write(folder, "val_all.json", val)
    with pytest.raises(DataError, match=r"all 4 records of .*val_all.json were skipped as invalid .*non-finite: 4"):
        _dm(folder, on_bad_record="skip").setup("fit")


def test_validation_split_without_the_setups_is_an_error(folder):
    val = [r for r in _records(folder, "val_all.json") if "drone" in r["mono_filename"]]
    _write(folder, "val_all.json", val)
    with pytest.raises(DataError, match=r"val_all.json has no records of the setups \['g2s'\]"):
        _dm(folder, setups=["g2s"]).setup("fit")


def test_require_validation_false_turns_validation_off_with_a_warning(folder, caplog):
    _write(folder, "val_all.json", [])
    dm = _dm(folder, require_validation=False)
    with caplog.at_level(logging.WARNING, logger="gageo.data.datamodule"):
        dm.setup("fit")
    assert dm.val_loader_names == [] and dm.val_dataloader() == []
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("val_all.json" in w and "left out" in w for w in warnings), warnings
    assert any("validation is off" in w and "last weights" in w and "no best checkpoint" in w for w in warnings)
    assert len(dm.train_dataset) == 4


def test_no_validation_split_at_all_needs_require_validation_false(folder):
    with pytest.raises(DataError, match="data.val_splits is empty"):
        _dm(folder, val_splits={}).setup("fit")
    dm = _dm(folder, val_splits={}, require_validation=False)
    dm.setup("fit")
    assert dm.val_loader_names == []


def test_empty_training_split_is_an_error_naming_the_file(folder):
    _write(folder, "train_all.json", [])
    with pytest.raises(DataError) as info:
        _dm(folder, train_samples_per_epoch={"d2s": 2, "g2s": 2}).setup("fit")
    message = str(info.value)
    assert str(folder / "json" / "train_all.json") in message and "has no records" in message
    assert "train_samples_per_epoch" not in message


def test_fully_skipped_training_split_is_an_error_naming_the_file(folder):
    train = _records(folder, "train_all.json")
    for record in train:
        del record["city"]
    _write(folder, "train_all.json", train)
    with pytest.raises(DataError, match=r"training split .*all 4 records of .*train_all.json were skipped"):
        _dm(folder, on_bad_record="skip").setup("fit")


@pytest.mark.parametrize("name", ["test_all.json", "unseen_test.json"])
def test_empty_test_split_is_an_error_naming_the_file(folder, name):
    _write(folder, name, [])
    with pytest.raises(DataError) as info:
        _dm(folder).setup("test")
    assert str(folder / "json" / name) in str(info.value) and "has no records" in str(info.value)


def test_empty_triplet_file_is_an_error_naming_the_file(folder, tmp_path):
    path = write_triplets(tmp_path / "uni", count=2)
    path.write_text("[]")
    with pytest.raises(DataError, match=r"triplet split 'unseen': .*verified_triplets.json has no records"):
        _dm(folder, triplets={"unseen": path}, triplet_root=path.parent).setup("test")


# ---------------------------------------------------------------------- 4. unknown record fields
def test_unknown_field_is_warned_once_per_file_with_the_nearest_known_name(folder, caplog):
    val = _records(folder, "val_all.json")
    val[1]["relative_r,,oll"] = 12.0
    val[3]["relative_r,,oll"] = 1.0
    val[3]["mono_bboxx"] = [1, 2, 3, 4]
    _write(folder, "val_all.json", val)
    with caplog.at_level(logging.WARNING, logger="gageo.data.validation"):
        ds = CMALocDataset(folder, split="val", image_size=56)
        CMALocDataset(folder, split="val", image_size=56, style="official_train")  # same file again: no second line
    assert len(ds) == 4  # warn mode: the records are read, the unknown keys ignored
    lines = [r.getMessage() for r in caplog.records if "unknown" in r.getMessage()]
    assert len(lines) == 1, lines
    line = lines[0]
    assert str(folder / "json" / "val_all.json") in line
    assert "'relative_r,,oll' in 2 records (did you mean 'relative_roll'?)" in line
    assert "'mono_bboxx' in 1 record (did you mean 'mono_bbox'?)" in line
    assert ds.unknown_fields_found == {
        "relative_r,,oll": {"count": 2, "nearest": "relative_roll"},
        "mono_bboxx": {"count": 1, "nearest": "mono_bbox"},
    }


def test_unknown_fields_error_names_file_record_and_field(folder):
    val = _records(folder, "val_all.json")
    val[2]["relative_r,,oll"] = 12.0
    _write(folder, "val_all.json", val)
    with pytest.raises(DataValidationError) as info:
        _dm(folder, unknown_fields="error").setup("validate")
    message = str(info.value)
    assert f"{folder / 'json' / 'val_all.json'}: record 2: field 'relative_r,,oll'" in message
    assert "did you mean 'relative_roll'?" in message and "data.unknown_fields=warn" in message
    # the records are otherwise valid: skipping bad records does not hide unknown fields
    with pytest.raises(DataValidationError):
        CMALocDataset(folder, split="val", image_size=56, on_bad_record="skip", unknown_fields="error")


def test_unknown_triplet_fields_are_reported(folder, tmp_path, caplog):
    path = write_triplets(tmp_path / "uni", count=2)
    items = json.loads(path.read_text())
    items[0]["ground_image_pont"] = {"x": 1, "y": 2}
    path.write_text(json.dumps(items))
    dm = _dm(folder, triplets={"unseen": path}, triplet_root=path.parent)
    with caplog.at_level(logging.WARNING, logger="gageo.data.validation"):
        dm.setup("test")
    assert "did you mean 'ground_image_point'?" in caplog.text
    assert dm.data_report()["unknown_fields"] == {str(path): {"ground_image_pont": {"count": 1, "nearest": "ground_image_point"}}}
    with pytest.raises(DataValidationError, match=r"record 0: field 'ground_image_pont'"):
        _dm(folder, triplets={"unseen": path}, triplet_root=path.parent, unknown_fields="error").setup("test")


def test_generated_records_use_only_known_fields(pristine):
    for name in ("train_all.json", "val_all.json", "test_all.json", "unseen_test.json"):
        assert {k for r in _records(pristine, name) for k in r} <= CMALOC_FIELDS


def test_reference_fake_cmaloc_has_no_unknown_fields(vectors_dir, caplog):
    info = json.loads((vectors_dir / "dataset_val.json").read_text())
    with caplog.at_level(logging.WARNING, logger="gageo.data.validation"):
        ds = CMALocDataset(
            vectors_dir / info["json"].split("/json/")[0], split="val", json_file=vectors_dir / info["json"],
            data_root=vectors_dir / info["data_root"], image_size=56, unknown_fields="error",
        )
    assert ds.unknown_fields_found == {} and "unknown" not in caplog.text


def test_data_checker_command_lists_unknown_fields_and_bad_records(tmp_path, capsys):
    """``python -m gageo.data <root>``, as the README documents it: per split, the unknown fields with
    the nearest known name and the bad records with their reasons; status 1 where a record is bad."""
    import shutil

    from gageo.data.__main__ import main as check_data
    from helpers.tiny import tiny_dataset

    root = tmp_path / "data"
    shutil.copytree(tiny_dataset(tmp_path / "clean"), root)
    path = root / "json" / "test_all.json"
    records = json.loads(path.read_text())
    records[0]["relative_r,,oll"] = records[0].pop("relative_roll")
    records[1]["sate_bbox"] = [float("nan"), 0.0, 10.0, 10.0]
    path.write_text(json.dumps(records))
    status = check_data([str(root)])
    out = capsys.readouterr().out
    assert status == 1
    assert "unknown field 'relative_r,,oll' in 1 records" in out and "relative_roll" in out
    assert "record 1" in out and "sate_bbox" in out


# ---------------------------------------------------------------------- 4. records listed twice, paths outside the root
def test_a_record_listed_twice_is_an_error_naming_both_positions(folder):
    """It used to be read twice, so its sample was counted twice in the metrics."""
    records = _records(folder, "val_all.json")
    _write(folder, "val_all.json", [*records, dict(records[1])])
    with pytest.raises(DataValidationError, match=rf"val_all\.json: record {len(records)}: field '<record>': "
                                                  r"repeats record 1 field for field"):
        CMALocDataset(folder, split="val", image_size=56)
    skipped = CMALocDataset(folder, split="val", image_size=56, on_bad_record="skip")  # counted once, reported
    assert len(skipped) == len(records) and [p.reason for p in skipped.skipped] == ["duplicate record"]


@pytest.mark.parametrize("field, value", [("city", "../../outside"), ("city", "/abs/city"),
                                          ("mono_filename", "../../../outside/mono/q.png"),
                                          ("sat_filename", "..\\..\\x.png")])
def test_a_record_path_that_leaves_the_data_root_is_refused_naming_the_record(folder, field, value):
    records = _records(folder, "val_all.json")
    if field == "city":  # a complete city, outside the root: it used to be read as if it were inside
        city = records[2]["city"]
        shutil.copytree(folder / "urban" / city, folder / "urban" / value if not value.startswith("/") else
                        folder / "unused", dirs_exist_ok=True)
    records[2][field] = value
    _write(folder, "val_all.json", records)
    with pytest.raises(DataValidationError, match=rf"val_all\.json: record 2: field '{field}': .*(absolute path|"
                                                  r"'\.\.' part); record paths are relative to the data root"):
        CMALocDataset(folder, split="val", image_size=56)
