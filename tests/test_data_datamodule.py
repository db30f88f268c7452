"""GeoLocDataModule: evaluation loaders per (split, setup), the weighted G->S / D->S mix, per-batch prompt
types (seeded, worker-independent), the resumable training loader, mean training box, SynthCity hook,
CVOGL settings, prompts."""

from __future__ import annotations

from collections import Counter

import pytest
import torch

import gageo.synthcity
from gageo.data.cvogl import CVOGLSettings
from gageo.data.datamodule import GeoLocDataModule
from gageo.data.loaders import EvalLoader
from gageo.data.prompts import TrainingCollate, box_prompt_from_cxcywh, box_prompt_from_xywh, draw_prompt_type
from gageo.data.resumable_loader import ResumableDataLoader, sample_seed
from gageo.data.samplers import EvalShardSampler, MixedSetupSampler
from gageo.data.schema import BATCH_KEYS, META_KEYS, PROMPT_TYPES
from gageo.engine.baseline import mean_target_box
from gageo.synthcity.settings import SynthCitySettings
from helpers.datasets import write_cmaloc_folder, write_triplets


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return write_cmaloc_folder(
        tmp_path_factory.mktemp("dm"), records_per_split={"train": 12, "val": 4, "test": 4, "unseen_test": 2}, seed=11
    )


def _dm(folder, **kwargs) -> GeoLocDataModule:
    defaults = dict(image_size=56, batch_size=2, num_workers=0, crop_size=112, raw_satellite_size=280)
    defaults.update(kwargs)
    return GeoLocDataModule(folder, **defaults)


def test_eval_loaders_and_eval_batches(folder):
    dm = _dm(folder)
    assert dm.eval_loaders("validate") == dm.eval_loaders("fit") == [
        EvalLoader("seen/d2s", "seen", "d2s", PROMPT_TYPES), EvalLoader("seen/g2s", "seen", "g2s", PROMPT_TYPES)]
    assert [(x.split, x.setup) for x in dm.eval_loaders("test")] == [
        ("seen", "d2s"), ("seen", "g2s"), ("unseen", "d2s"), ("unseen", "g2s")]
    assert dm.val_loader_names == ["seen/d2s", "seen/g2s"]
    assert dm.test_loader_names == ["seen/d2s", "seen/g2s", "unseen/d2s", "unseen/g2s"]
    loaders = dm.test_dataloader()
    assert len(loaders) == len(dm.test_loader_names)
    for name, info, loader in zip(dm.test_loader_names, dm.eval_loaders("test"), loaders):
        assert info.name == name
        batch = next(iter(loader))
        assert "prompt_type" not in batch
        assert set(batch["setup"]) == {name.split("/")[1]}
        assert set(batch["meta"]["split"]) == {"test" if name.startswith("seen") else "unseen_test"}
        for key, (_shape, dtype, _) in BATCH_KEYS.items():
            if dtype is not None:
                assert batch[key].dtype == dtype, key
        assert batch["query_image"].shape[1:] == (3, 56, 56) and batch["prompt_mask"].shape[1:] == (1, 56, 56)
        assert set(batch["meta"]) == set(META_KEYS)
        assert info.prompt_types == PROMPT_TYPES
    with pytest.raises(ValueError, match="stage must be one of"):
        dm.eval_loaders("val")


def test_training_mix_weights_drop_last_and_prompt_types(folder):
    dm = _dm(folder, batch_size=3, train_samples_per_epoch={"d2s": 7, "g2s": 3}, prompt_draw="batch")
    dm.setup("fit")
    loader = dm.train_dataloader()
    assert len(loader) == 10 // 3  # drop_last
    setups, types = Counter(), []
    for batch in loader:
        assert batch["query_image"].shape[0] == 3
        assert batch["prompt_type"] in PROMPT_TYPES
        types.append(batch["prompt_type"])
        setups.update(batch["setup"])
    assert sum(setups.values()) == 9
    epoch = list(iter(dm.train_sampler))
    counts = Counter(dm.train_dataset.records[i].setup for i in epoch)
    assert counts == {"d2s": 7, "g2s": 3}


def test_training_order_and_prompt_types_are_seeded_and_worker_independent(folder):
    def run(num_workers, seed):
        dm = _dm(folder, num_workers=num_workers, seed=seed, prompt_draw="batch")
        dm.setup("fit")
        return [(b["prompt_type"], tuple(b["meta"]["index"])) for b in dm.train_dataloader()]

    reference = run(0, seed=4)
    assert run(0, seed=4) == reference
    assert run(2, seed=4) == reference
    assert run(0, seed=5) != reference


def test_sampler_epochs_differ_and_resume(folder):
    sampler = MixedSetupSampler({"d2s": list(range(6)), "g2s": list(range(6, 10))}, {"d2s": 6, "g2s": 8}, seed=1)
    first, second = list(sampler), list(sampler)
    assert first != second and sorted(first) == sorted(second)
    assert Counter(i >= 6 for i in first) == {False: 6, True: 8}  # g2s oversampled (8 from a pool of 4)
    sampler.set_epoch(1)
    assert list(sampler) == second
    dm = _dm(folder)
    dm.setup("fit")
    list(dm.train_sampler)
    state = dm.state_dict()
    resumed = _dm(folder)
    resumed.load_state_dict(state)
    resumed.setup("fit")
    assert list(resumed.train_sampler) == list(dm.train_sampler)


def test_prompt_type_draw_is_uniform():
    counts = Counter(draw_prompt_type(0, [f"g2s/train/{i}", f"d2s/train/{i + 1}"]) for i in range(3000))
    assert set(counts) == set(PROMPT_TYPES)
    assert all(abs(c / 3000 - 1 / 3) < 0.04 for c in counts.values())
    collate = TrainingCollate(fixed_prompt_type="mask")
    sample = {"query_image": torch.zeros(3, 4, 4), "setup": "g2s", "meta": {"index": 0, "split": "train"}}
    assert collate([sample])["prompt_type"] == "mask"
    with pytest.raises(ValueError, match="fixed_prompt_type"):
        TrainingCollate(fixed_prompt_type="scribble")
    # official default: the type is left to the engine's per-step draw (the same on every rank)
    assert "prompt_type" not in TrainingCollate(seed=3)([sample])
    assert TrainingCollate(seed=3, draw="batch")([sample])["prompt_type"] in PROMPT_TYPES
    assert TrainingCollate(seed=3, fixed_prompt_type="box", draw="step")([sample])["prompt_type"] == "box"
    with pytest.raises(ValueError, match="prompt_draw"):
        TrainingCollate(draw="epoch")


def test_box_prompt_clamp_follows_official_rule():
    size = 56
    torch.testing.assert_close(box_prompt_from_xywh([-3.0, 60.0, 0.2, 80.0], size), torch.tensor([0.0, 55.0, 1.0, 56.0]))
    # normalised cxcywh (0.5, 0.5, 0.25, 0.5) -> x = 0.5*56 - 14/2 = 21, y = 28 - 14 = 14
    torch.testing.assert_close(box_prompt_from_cxcywh([0.5, 0.5, 0.25, 0.5], size), torch.tensor([21.0, 14.0, 14.0, 28.0]))


def test_mean_train_box(folder):
    dm = _dm(folder, seed=3)
    mean = mean_target_box(dm.baseline_dataset(), seed=dm.seed)  # read for its geometry only
    assert mean.shape == (4,) and ((mean > 0) & (mean < 1)).all()
    dm.setup("fit")
    generator = torch.Generator().manual_seed(3)
    ds = dm.train_dataset
    expected = torch.stack([ds.target_box(i, generator) for i in range(len(ds))]).mean(0)
    torch.testing.assert_close(mean, expected)
    assert torch.equal(mean_target_box(dm.baseline_dataset(), seed=3), mean)  # the built training dataset
    # box sizes do not depend on the random window: their mean is the mean record size / crop
    widths = torch.tensor([r.sate_bbox[2] / 112 for r in ds.records], dtype=torch.float32)
    assert mean[2].item() == pytest.approx(widths.mean().item(), abs=1e-5)


def test_prepare_data_calls_synthcity(folder, monkeypatch):
    calls = []
    monkeypatch.setattr(gageo.synthcity, "ensure_dataset", lambda root, settings: calls.append((root, settings)), raising=False)
    settings = {"seed": 1, "raw_size": 280}
    dm = _dm(folder, synthcity=settings, raw_satellite_size=None)
    dm.prepare_data()
    assert calls == [(folder, SynthCitySettings.from_any(settings))]  # typed settings handed to the generator
    assert dm.raw_satellite_size == 280
    assert _dm(folder, synthcity=SynthCitySettings.from_any(settings)).synthcity == dm.synthcity
    _dm(folder).prepare_data()  # no settings: nothing generated
    assert len(calls) == 1


def test_loader_options(folder):
    dm = _dm(folder, num_workers=1, prefetch_factor=3)
    dm.setup("fit")
    loader = dm.train_dataloader()
    assert loader.persistent_workers and loader.prefetch_factor == 3 and loader.drop_last
    assert loader.pin_memory == torch.cuda.is_available()
    assert not _dm(folder).val_dataloader()[0].drop_last


def test_triplet_loader(folder, tmp_path):
    path = write_triplets(tmp_path / "uni", count=3)
    dm = _dm(folder, triplets={"unseen": path}, triplet_root=path.parent)
    assert dm.test_loader_names[-1] == "unseen/g2d"
    assert dm.eval_loaders("test")[-1] == EvalLoader("unseen/g2d", "unseen", "g2d", ("point",))
    batch = next(iter(dm.test_dataloader()[-1]))
    assert batch["setup"] == ["g2d"] * 2 and "prompt_type" not in batch


def test_cvogl_loaders_and_no_baseline_without_training_split(tmp_path):
    from helpers.datasets import write_cvogl_folder

    root = write_cvogl_folder(tmp_path / "CVOGL", seg_root=tmp_path / "CVOGL-Seg", drone_records=2)
    dm = GeoLocDataModule(
        root, image_size=48, batch_size=2, test_splits={}, cvogl={"subsets": ["CVOGL_SVI", "CVOGL_DroneAerial"]}
    )
    assert dm.test_loader_names == ["test/g2s", "test/d2s"]
    assert [x.prompt_types for x in dm.eval_loaders("test")] == [("point",), ("point",)]
    assert dm.cvogl == CVOGLSettings(subsets=("CVOGL_SVI", "CVOGL_DroneAerial"))
    batch = next(iter(dm.test_dataloader()[1]))
    assert batch["setup"] == ["d2s", "d2s"] and "prompt_mask" not in batch
    assert dm.test_dataloader()[0].dataset.mask_folder == tmp_path / "CVOGL-Seg" / "CVOGL_SVI" / "mask-satellite"
    assert dm.baseline_dataset() is None and mean_target_box(dm.baseline_dataset()) is None
    with pytest.raises(ValueError, match="unknown cvogl setting"):
        GeoLocDataModule(root, test_splits={}, cvogl={"subset": ["CVOGL_SVI"]}).setup("test")


@pytest.mark.parametrize("name", ["synthcity", "cmaloc"])
def test_hydra_instantiates_the_data_configs(tmp_path, name):
    """The project's ``conf/data/*.yaml`` build a GeoLocDataModule (OmegaConf nodes as arguments)."""
    from pathlib import Path

    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from gageo.config import register_resolvers

    register_resolvers()  # the data configs use ${gageo_synthcity_dir:...}; alone, no other test registers it
    path = Path(__file__).resolve().parents[1] / "conf" / "data" / f"{name}.yaml"
    if not path.is_file():
        pytest.skip(reason=f"{path} not present")
    cfg = OmegaConf.create({"paths": {"data_dir": str(tmp_path)}, "seed": 0, "data": OmegaConf.load(path)})
    dm = instantiate(cfg.data)
    assert isinstance(dm, GeoLocDataModule)
    assert dm.root == tmp_path / name and dm.image_size == cfg.data.image_size
    assert dm.test_splits == dict(cfg.data.test_splits)
    # official recipe: train / val read like CrossViewDataset, the paper test like EvalDataset
    assert (dm.train_style, dm.val_style, dm.style, dm.missing_camera) == ("official_train", "official_train", "official_test", None)
    if name == "synthcity":
        assert dm.crop_size == cfg.data.image_size and dm.synthcity.seed == 0


@pytest.mark.parametrize("length,world", [(13, 2), (12, 2), (7, 3), (2, 4), (0, 2)])
def test_eval_shard_sampler_visits_every_sample_once(length, world):
    """DDP evaluation shards: each index on exactly one rank, no padding repeats, lengths differ by <= 1;
    a DistributedSampler subclass, so Lightning keeps it instead of substituting its padding sampler."""
    from torch.utils.data.distributed import DistributedSampler

    dataset = list(range(length))
    shards = [list(EvalShardSampler(dataset, num_replicas=world, rank=r)) for r in range(world)]
    assert sorted(i for shard in shards for i in shard) == dataset
    assert [len(EvalShardSampler(dataset, num_replicas=world, rank=r)) for r in range(world)] == [len(s) for s in shards]
    assert max(map(len, shards)) - min(map(len, shards)) <= 1
    assert isinstance(EvalShardSampler(dataset, num_replicas=world, rank=0), DistributedSampler)


def test_val_loaders_read_like_the_official_crossview_dataset(folder):
    """val_style: the validation loaders' samples are CMALocDataset(style="official_train", crop="none") samples;
    the test loaders keep ``style`` (eval); prompt types per loader unchanged."""
    from gageo.data.cmaloc import CMALocDataset
    from gageo.data.prompts import evaluation_collate

    dm = _dm(folder, val_style="official_train")
    assert (dm.style, dm.val_style, dm.train_style) == ("official_test", "official_train", "official_test")
    kwargs = dict(image_size=56, crop_size=112, raw_satellite_size=280)
    reference = CMALocDataset(folder, split="val", style="official_train", crop="none", **kwargs)
    assert any(r.camera_position is None for r in reference.records)  # the default-centre case is covered
    names = dm.val_loader_names
    assert names == ["seen/d2s", "seen/g2s"]
    for name, loader in zip(names, dm.val_dataloader()):
        assert loader.dataset.dataset.style == "official_train" and loader.dataset.dataset.crop == "none"
        got = [b for b in loader]
        expected = evaluation_collate([reference[i] for i in loader.dataset.indices])
        assert sum(len(b["setup"]) for b in got) == len(expected["setup"])
        for key, value in expected.items():
            if isinstance(value, torch.Tensor):
                torch.testing.assert_close(torch.cat([b[key] for b in got]), value, rtol=0, atol=0, msg=key)
        assert [s for b in got for s in b["setup"]] == expected["setup"] == [name.split("/")[1]] * len(expected["setup"])
        assert bool(expected["has_pose"].all())  # official: a missing camera is the supervised default centre
    test = dm.test_dataloader()
    assert all(loader.dataset.dataset.style == "official_test" for loader in test)
    assert all(x.prompt_types == PROMPT_TYPES for x in dm.eval_loaders("test"))
    # default (no val_style): validation follows style, as before
    assert _dm(folder).val_dataloader()[0].dataset.dataset.style == "official_test"


@pytest.mark.parametrize("mode,has_pose", [(None, True), ("default_centre", True), ("unsupervised", False)])
def test_missing_camera_is_passed_to_the_datasets(folder, mode, has_pose):
    dm = _dm(folder, val_style="official_train", train_style="official_train", missing_camera=mode)
    dm.setup("fit")
    resolved = mode or "default_centre"
    assert dm.train_dataset.missing_camera == resolved
    datasets = [loader.dataset.dataset for loader in dm.val_dataloader()]
    assert {d.missing_camera for d in datasets} == {resolved}
    missing = [i for i, r in enumerate(datasets[0].records) if r.camera_position is None]
    assert missing and all(bool(datasets[0][i]["has_pose"]) == has_pose for i in missing)
    # test loaders: eval style; None keeps its official "unsupervised"
    assert {loader.dataset.dataset.missing_camera for loader in dm.test_dataloader()} == {mode or "unsupervised"}


def test_train_dataloader_is_the_resumable_loader(folder):
    """``train_dataloader()`` itself: epoch-pinned order, index-level skip of the batches already done,
    per-sample seeds; without a trainer each iterator is the sampler's next epoch."""
    dm = _dm(folder, batch_size=2, prompt_draw="batch")
    loader = dm.train_dataloader()
    assert isinstance(loader, ResumableDataLoader) and loader.progress() is None  # no trainer attached

    def ids(batches):
        return [tuple(b["meta"]["index"]) for b in batches]

    sampler = MixedSetupSampler({s: dm.train_dataset.indices_of_setup(s) for s in dm.setups},
                                {s: len(dm.train_dataset.indices_of_setup(s)) for s in dm.setups}, seed=dm.seed)
    orders = [list(sampler), list(sampler)]  # epochs 0 and 1
    expected = [[tuple(dm.train_dataset.records[i].index for i in o[k:k + 2]) for k in range(0, len(o) - 1, 2)]
                for o in orders]
    first, second = ids(loader), ids(loader)
    assert [first, second] == expected and dm.state_dict() == {"sampler_epoch": 2}
    loader.progress = lambda: (1, 2)  # a trainer restarting epoch 1 after 2 batches
    resumed = list(loader)
    assert ids(resumed) == expected[1][2:] and loader.iterated_at == (1, 2)
    # each sample under its own seed of (seed, epoch, index): the same crop whatever ran before
    torch.manual_seed(123)
    loader.progress = lambda: (1, 0)
    assert torch.equal(list(loader)[2]["reference_image"], resumed[0]["reference_image"])
    assert sample_seed(0, 1, 5) != sample_seed(0, 2, 5)
    plain = _dm(folder, resumable=False).train_dataloader()
    assert type(plain) is torch.utils.data.DataLoader and plain.sampler is not None


def test_cvogl_settings_are_parsed_once():
    assert CVOGLSettings.from_any(None) is None
    settings = CVOGLSettings.from_any({"subsets": ["CVOGL_SVI"], "splits": ["val", "test"], "fov_deg": 60})
    assert settings == CVOGLSettings(subsets=("CVOGL_SVI",), splits=("val", "test"), fov_deg=60.0)
    assert CVOGLSettings.from_any(settings) is settings
    assert CVOGLSettings.from_any({"subsets": []}).subsets == ()  # explicitly none
    with pytest.raises(ValueError, match=r"unknown cvogl setting\(s\) \['subset'\]"):
        CVOGLSettings.from_any({"subset": ["CVOGL_SVI"]})


def test_sample_loading_seeds_only_the_cpu_generators(folder, monkeypatch):
    """A sample is loaded under its own seed on the CPU generators alone: no accelerator generator is
    reseeded (``torch.manual_seed`` would reset the training's CUDA stream with every sample, since
    ``fork_rng(devices=[])`` restores the CPU state only), and the global CPU state is restored."""
    from gageo.data.resumable_loader import SeededDataset

    touched = []
    for backend in ("cuda", "xpu", "mtia", "mps"):
        module = getattr(torch, backend, None)
        if module is not None and hasattr(module, "manual_seed_all"):
            monkeypatch.setattr(module, "manual_seed_all", lambda seed, b=backend: touched.append(b))
    dm = _dm(folder)
    dm.setup("fit")
    seeded = SeededDataset(dm.train_dataset, seed=5)
    torch.manual_seed(77)
    touched.clear()
    before = torch.get_rng_state()
    first = seeded[(1, 3)]
    assert touched == [] and torch.equal(torch.get_rng_state(), before)
    torch.manual_seed(999)  # whatever ran before: the same sample
    again = seeded[(1, 3)]
    assert torch.equal(first["reference_image"], again["reference_image"])
    assert torch.equal(first["query_image"], again["query_image"])
