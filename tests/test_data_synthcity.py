"""The data layer reads SynthCity output (written in the CMA-Loc layout) through the GeoLocDataModule:
every record validates, the training crops keep target and camera, triplets load as ``g2d``."""

from __future__ import annotations

import pytest
import torch

from gageo.data.datamodule import GeoLocDataModule

SETTINGS = {
    "cities": 1,
    "unseen_cities": 1,
    "ground_pairs_per_city": 30,
    "drone_pairs_per_city": 30,
    "unseen_pairs_per_city": 10,
    "city_size_m": 250.0,
    "tile_extent_m": 150.0,
    "workers": 1,
}


@pytest.fixture(scope="module")
def datamodule(tmp_path_factory):
    torch.set_num_threads(1)
    dm = GeoLocDataModule(
        tmp_path_factory.mktemp("synthcity") / "data",
        image_size=112,
        batch_size=4,
        synthcity=SETTINGS,
        val_splits={"seen": "test"},
        triplets={"seen": "triplets/seen_triplets.json", "unseen": "triplets/unseen_triplets.json"},
    )
    dm.prepare_data()
    dm.setup("fit")
    return dm


def test_all_records_validate_and_both_setups_train(datamodule):
    ds = datamodule.train_dataset
    assert not ds.skipped and len(ds) == ds.num_records_in_file
    assert ds.reference_folder == "sate" and ds.crop == "random"
    counts = ds.counts_by_setup()
    assert counts["d2s"] > 0 and counts["g2s"] > 0
    batch = next(iter(datamodule.train_dataloader()))
    assert "prompt_type" not in batch  # drawn per step by the engine (data.prompt_draw=step, official)
    assert {"prompt_point", "prompt_box", "prompt_mask"} <= set(batch)
    assert batch["reference_image"].shape == (4, 3, 112, 112)


def test_training_crops_keep_target_and_camera(datamodule):
    ds = datamodule.train_dataset
    torch.manual_seed(0)
    for i in range(len(ds)):
        rec = ds.records[i]
        box = ds.target_box(i)
        cx, cy, w, h = box.tolist()
        assert cx - w / 2 >= 0 and cy - h / 2 >= 0 and cx + w / 2 <= 1 + 1e-6 and cy + h / 2 <= 1 + 1e-6
        width, height = ds.reference_size(rec)
        full_w = min(rec.sate_bbox[0] + rec.sate_bbox[2], width) - max(rec.sate_bbox[0], 0)
        assert w * ds.crop_size == pytest.approx(full_w, abs=1e-3)  # never cut by the window
    sample = ds[0]
    assert sample["has_pose"] and ((sample["camera_position"] >= 0) & (sample["camera_position"] <= 1)).all()


def test_eval_loaders_and_triplets(datamodule):
    names = datamodule.test_loader_names
    assert {"seen/d2s", "seen/g2s", "unseen/d2s", "unseen/g2s"} <= set(names)
    assert "seen/g2d" in names
    loader = datamodule.test_dataloader()[names.index("seen/g2d")]
    batch = next(iter(loader))
    assert set(batch["setup"]) == {"g2d"} and "prompt_box" not in batch
    assert batch["target_mask"].sum() > 0


def test_sample_ids_are_unique(datamodule):
    """One SynthCity query view can carry several targets: ids must still be unique per sample."""
    ids = [i for loader in datamodule.test_dataloader() for batch in loader for i in batch["meta"]["id"]]
    assert len(ids) == len(set(ids))
    files = [f for loader in datamodule.test_dataloader() for b in loader for f in b["meta"]["query_file"]]
    assert len(files) >= len(set(files))


def test_synthcity_records_and_triplets_have_no_unknown_fields(datamodule, caplog):
    """Every key SynthCity writes (records and triplets) is a known field: nothing to warn about or report."""
    import logging

    with caplog.at_level(logging.WARNING, logger="gageo.data.validation"):
        assert datamodule.test_loader_names  # builds the test and triplet datasets
    assert "unknown" not in caplog.text
    report = datamodule.data_report()
    assert report == {"skipped": {}, "skipped_records": {}, "unknown_fields": {}}
    assert len(datamodule.builder.datasets) >= 5  # train, seen / unseen test, two triplet files
